//! What the stitch adds to the tiles' lattice — repair values, repaired cells, edges refined at
//! the stitch and edges waiting for it — kept per owner tile in a cache bounded in bytes that
//! spills the least recently used tiles' additions to files in the work directory and reads
//! them back on demand.
//!
//! These grow with the scan (at 10M points 327k repair values, 174k cells, 177k edges; five
//! times that at 50M), and were the only part of the stitch held whole for the run. The stitch
//! visits owners in strip order, so the additions in use at once are a few strips' worth.

use std::collections::BTreeSet;
use std::path::PathBuf;

use rustc_hash::{FxHashMap, FxHashSet};

use super::plan::{Plan, TileId};
use crate::error::{Error, ReadError, WriteError};
use crate::mesh::grid::{CellSet, SparseField};
use crate::mesh::grow::EdgeKey;

/// One owner tile's additions: lattice points, cells and edge lower ends it owns. Values and
/// cells in the lattice's 8³ blocks (repairs fill surface-like sheets: at 10M, with every tile's
/// additions in memory, hash maps of them peaked 28 MB higher, 264.5 vs 236.4 MB).
#[derive(Default)]
struct Added {
    values: SparseField,
    cells: CellSet,
    /// Edge parameters refined at the stitch.
    edges: FxHashMap<EdgeKey, f64>,
    /// Sign-changing edges no owner refined yet (duplicates allowed).
    todo: Vec<EdgeKey>,
}

/// Heap bytes of a hash table of `cap` entries of `T` (hashbrown: a control byte per bucket,
/// buckets an eighth over the capacity).
fn table_bytes<T>(cap: usize) -> u64 {
    (cap as u64 * (std::mem::size_of::<T>() as u64 + 1)) * 8 / 7
}

impl Added {
    fn bytes(&self) -> u64 {
        self.values.bytes()
            + self.cells.bytes()
            + table_bytes::<(EdgeKey, f64)>(self.edges.capacity())
            + (self.todo.capacity() * std::mem::size_of::<EdgeKey>()) as u64
    }

    fn is_empty(&self) -> bool {
        self.values.is_empty() && self.cells.is_empty() && self.edges.is_empty() && self.todo.is_empty()
    }

    /// Little-endian: four counts, then values (point, f32), cells, edges (point, axis, f64) and
    /// the todo edges, each sorted (the file's bytes depend only on the contents).
    fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(16 + self.values.len() * 28 + self.cells.len() * 24 + self.edges.len() * 33);
        for n in [self.values.len(), self.cells.len(), self.edges.len(), self.todo.len()] {
            b.extend_from_slice(&(n as u32).to_le_bytes());
        }
        let point = |b: &mut Vec<u8>, p: &[i64; 3]| p.iter().for_each(|v| b.extend_from_slice(&v.to_le_bytes()));
        let mut values: Vec<_> = self.values.iter().collect();
        values.sort_unstable_by_key(|e| e.0);
        for (p, v) in values {
            point(&mut b, &p);
            b.extend_from_slice(&v.to_le_bytes());
        }
        for c in self.cells.sorted() {
            point(&mut b, &c);
        }
        let mut edges: Vec<_> = self.edges.iter().collect();
        edges.sort_unstable_by_key(|e| *e.0);
        for (k, t) in edges {
            point(&mut b, &k.0);
            b.push(k.1);
            b.extend_from_slice(&t.to_le_bytes());
        }
        for k in &self.todo {
            point(&mut b, &k.0);
            b.push(k.1);
        }
        b
    }

    fn from_bytes(b: &[u8]) -> Option<Added> {
        let mut at = 0usize;
        let mut take = |n: usize| -> Option<&[u8]> {
            let s = b.get(at..at + n)?;
            at += n;
            Some(s)
        };
        let mut count = || -> Option<usize> { Some(u32::from_le_bytes(take(4)?.try_into().ok()?) as usize) };
        let n = [count()?, count()?, count()?, count()?];
        let need = 16 + n[0] * 28 + n[1] * 24 + n[2] * 33 + n[3] * 25;
        if b.len() != need {
            return None;
        }
        let i64_at = |o: usize| i64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"));
        let point = |o: usize| [i64_at(o), i64_at(o + 8), i64_at(o + 16)];
        let mut o = 16;
        let mut a = Added::default();
        for _ in 0..n[0] {
            a.values.set(point(o), f32::from_le_bytes(b[o + 24..o + 28].try_into().expect("4 bytes")));
            o += 28;
        }
        for _ in 0..n[1] {
            a.cells.insert(point(o));
            o += 24;
        }
        a.edges.reserve(n[2]);
        for _ in 0..n[2] {
            a.edges.insert((point(o), b[o + 24]), f64::from_le_bytes(b[o + 25..o + 33].try_into().expect("8 bytes")));
            o += 33;
        }
        a.todo.reserve_exact(n[3]);
        for _ in 0..n[3] {
            a.todo.push((point(o), b[o + 24]));
            o += 25;
        }
        Some(a)
    }
}

/// The additions that one tile's mesh window reads, copied out of the store.
#[derive(Default)]
pub(crate) struct WindowAdded {
    /// Repair values of points in the window's point box.
    pub values: FxHashMap<[i64; 3], f32>,
    /// Repaired cells in the window's cell box, sorted.
    pub cells: Vec<[i64; 3]>,
    /// Edges refined at the stitch with their lower end in the point box.
    pub edges: FxHashMap<EdgeKey, f64>,
}

/// Counters of the store (the run summary's stitch section).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct AddedCounts {
    /// Distinct repair values stored.
    pub values: u64,
    /// Distinct repaired cells.
    pub cells: u64,
    /// Tiles' additions written to their files (evicted).
    pub spilled: u64,
    /// Tiles' additions read back.
    pub reloaded: u64,
}

/// The additions of every owner tile: recent ones in memory within `capacity` bytes, the rest
/// in files under `dir` (created on the first spill, removed when the store is dropped).
pub(crate) struct AddedStore {
    dir: PathBuf,
    capacity: u64,
    mem: FxHashMap<TileId, (Added, u64)>,
    on_disk: FxHashSet<TileId>,
    clock: u64,
    /// Tiles with repaired cells (their owners mesh them) and with edges to refine.
    cell_tiles: BTreeSet<TileId>,
    todo_tiles: BTreeSet<TileId>,
    /// Counters.
    pub counts: AddedCounts,
}

impl Drop for AddedStore {
    fn drop(&mut self) {
        if !self.on_disk.is_empty() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

impl AddedStore {
    /// An empty store spilling under `dir` beyond `capacity` bytes.
    pub fn new(dir: PathBuf, capacity: u64) -> AddedStore {
        AddedStore {
            dir,
            capacity,
            mem: FxHashMap::default(),
            on_disk: FxHashSet::default(),
            clock: 0,
            cell_tiles: BTreeSet::new(),
            todo_tiles: BTreeSet::new(),
            counts: AddedCounts::default(),
        }
    }

    fn path(&self, t: TileId) -> PathBuf {
        self.dir.join(format!("added_{}_{}_{}.bin", t[0], t[1], t[2]))
    }

    /// Tile `t`'s additions, read back if they were spilled.
    fn entry(&mut self, t: TileId) -> Result<&mut Added, Error> {
        self.clock += 1;
        let now = self.clock;
        if !self.mem.contains_key(&t) {
            let a = if self.on_disk.remove(&t) { self.read(t)? } else { Added::default() };
            self.mem.insert(t, (a, now));
            self.trim_except(Some(t))?;
        }
        let e = self.mem.get_mut(&t).expect("inserted");
        e.1 = now;
        Ok(&mut e.0)
    }

    /// Tile `t`'s additions for a lookup: none (and no entry made, nothing evicted) when it has
    /// none, in memory or spilled. Most lookups ask about tiles without additions.
    fn lookup(&mut self, t: TileId) -> Result<Option<&Added>, Error> {
        if !self.mem.contains_key(&t) && !self.on_disk.contains(&t) {
            return Ok(None);
        }
        self.entry(t).map(|a| Some(&*a))
    }

    fn read(&mut self, t: TileId) -> Result<Added, Error> {
        let path = self.path(t);
        let b = std::fs::read(&path).map_err(|e| ReadError::Io { path: path.clone(), source: e })?;
        self.counts.reloaded += 1;
        Added::from_bytes(&b).ok_or_else(|| ReadError::BadData { path, what: "stitch additions file is corrupt".into() }.into())
    }

    /// Spills the least recently used tiles (never `keep`) until the rest fit the capacity.
    fn trim_except(&mut self, keep: Option<TileId>) -> Result<(), Error> {
        let mut total: u64 = self.mem.values().map(|e| e.0.bytes()).sum();
        if total <= self.capacity {
            return Ok(());
        }
        // Oldest first (ties by id: the same files whatever the hash order).
        let mut by_age: Vec<(u64, TileId)> = self.mem.iter().filter(|e| Some(*e.0) != keep).map(|(t, e)| (e.1, *t)).collect();
        by_age.sort_unstable();
        for (_, oldest) in by_age {
            if total <= self.capacity {
                break;
            }
            let (a, _) = self.mem.remove(&oldest).expect("present");
            total -= a.bytes();
            if !a.is_empty() {
                std::fs::create_dir_all(&self.dir).map_err(|e| WriteError::Create { path: self.dir.clone(), source: e })?;
                let path = self.path(oldest);
                std::fs::write(&path, a.to_bytes()).map_err(|e| WriteError::Io { path, source: e })?;
                self.on_disk.insert(oldest);
                self.counts.spilled += 1;
            }
        }
        Ok(())
    }

    /// Spills until the additions in memory fit the capacity.
    pub fn trim(&mut self) -> Result<(), Error> {
        self.trim_except(None)
    }

    /// The repair value of `p` (owned by `t`).
    pub fn value(&mut self, t: TileId, p: [i64; 3]) -> Result<Option<f32>, Error> {
        Ok(self.lookup(t)?.and_then(|a| a.values.get(p)))
    }

    /// Stores a repair value (NaN as +1, outside: [`SparseField::set`]).
    pub fn set_value(&mut self, t: TileId, p: [i64; 3], v: f32) -> Result<(), Error> {
        let values = &mut self.entry(t)?.values;
        let new = values.get(p).is_none();
        values.set(p, v);
        self.counts.values += u64::from(new);
        Ok(())
    }

    /// Whether the stitch added cell `c` (owned by `t`).
    pub fn has_cell(&mut self, t: TileId, c: [i64; 3]) -> Result<bool, Error> {
        Ok(self.lookup(t)?.is_some_and(|a| a.cells.contains(c)))
    }

    /// Adds cell `c`; true if it was not there.
    pub fn insert_cell(&mut self, t: TileId, c: [i64; 3]) -> Result<bool, Error> {
        let new = self.entry(t)?.cells.insert(c);
        if new {
            self.counts.cells += 1;
            self.cell_tiles.insert(t);
        }
        Ok(new)
    }

    /// The parameter of edge `k` refined at the stitch (lower end owned by `t`).
    pub fn edge(&mut self, t: TileId, k: &EdgeKey) -> Result<Option<f64>, Error> {
        Ok(self.lookup(t)?.and_then(|a| a.edges.get(k).copied()))
    }

    /// Stores a refined edge.
    pub fn set_edge(&mut self, t: TileId, k: EdgeKey, tp: f64) -> Result<(), Error> {
        self.entry(t)?.edges.insert(k, tp);
        Ok(())
    }

    /// Notes an edge for `t` to refine.
    pub fn push_todo(&mut self, t: TileId, k: EdgeKey) -> Result<(), Error> {
        self.entry(t)?.todo.push(k);
        self.todo_tiles.insert(t);
        Ok(())
    }

    /// The tiles with edges to refine, in id order.
    pub fn todo_tiles(&self) -> Vec<TileId> {
        self.todo_tiles.iter().copied().collect()
    }

    /// Takes tile `t`'s edges to refine, sorted, each once.
    pub fn take_todo(&mut self, t: TileId) -> Result<Vec<EdgeKey>, Error> {
        let mut keys = std::mem::take(&mut self.entry(t)?.todo);
        self.todo_tiles.remove(&t);
        keys.sort_unstable();
        keys.dedup();
        Ok(keys)
    }

    /// The tiles owning repaired cells.
    pub fn cell_tiles(&self) -> impl Iterator<Item = TileId> + '_ {
        self.cell_tiles.iter().copied()
    }

    /// What a window reads: values and edges with points in `lo ..= hi + 1`, cells in
    /// `lo ..= hi` (inclusive boxes of lattice points and cells).
    pub fn window(&mut self, plan: &Plan, lo: [i64; 3], hi: [i64; 3], nb: &mut Vec<TileId>) -> Result<WindowAdded, Error> {
        let top = hi.map(|v| v + 1);
        let inside = |p: &[i64; 3], h: [i64; 3]| (0..3).all(|a| p[a] >= lo[a] && p[a] <= h[a]);
        plan.tiles_in_box(lo, top, nb);
        let mut w = WindowAdded::default();
        for &t in nb.iter() {
            if !self.mem.contains_key(&t) && !self.on_disk.contains(&t) {
                continue;
            }
            let a = self.entry(t)?;
            w.values.extend(a.values.iter().filter(|e| inside(&e.0, top)));
            w.cells.extend(a.cells.in_box(lo, hi));
            w.edges.extend(a.edges.iter().filter(|e| inside(&e.0.0, top)).map(|(k, v)| (*k, *v)));
        }
        w.cells.sort_unstable();
        Ok(w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn filled(a: &mut AddedStore, t: TileId, n: i64) {
        for i in 0..n {
            let p = [t[0] * 100 + i, t[1], t[2]];
            a.set_value(t, p, i as f32 - 0.5).unwrap();
            a.insert_cell(t, p).unwrap();
            a.set_edge(t, (p, (i % 3) as u8), 0.25).unwrap();
            a.push_todo(t, (p, 2)).unwrap();
            a.push_todo(t, (p, 2)).unwrap();
        }
    }

    #[test]
    fn additions_spill_beyond_the_capacity_and_read_back_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let spill_dir = dir.path().join("stitch");
        // Room for one tile's additions and a half.
        let one: u64 = {
            let mut a = AddedStore::new(spill_dir.clone(), u64::MAX);
            filled(&mut a, [0, 0, 0], 200);
            a.mem.values().map(|e| e.0.bytes()).sum()
        };
        let cap = one * 3 / 2;
        let mut a = AddedStore::new(spill_dir.clone(), cap);
        for x in 0..6 {
            filled(&mut a, [x, 0, 0], 200);
        }
        a.trim().unwrap();
        assert!(a.counts.spilled >= 4, "spilled {}", a.counts.spilled);
        let held: u64 = a.mem.values().map(|e| e.0.bytes()).sum();
        assert!(held <= cap, "held {held} of {cap}");
        assert!(a.dir.is_dir());
        // Every tile answers as if nothing had been spilled.
        for x in 0..6 {
            let t = [x, 0, 0];
            for i in [0, 77, 199] {
                let p = [x * 100 + i, 0, 0];
                assert_eq!(a.value(t, p).unwrap(), Some(i as f32 - 0.5));
                assert!(a.has_cell(t, p).unwrap());
                assert_eq!(a.edge(t, &(p, (i % 3) as u8)).unwrap(), Some(0.25));
                assert_eq!(a.edge(t, &(p, ((i + 1) % 3) as u8)).unwrap(), None);
            }
            assert_eq!(a.value(t, [x * 100 + 200, 0, 0]).unwrap(), None);
        }
        assert!(a.counts.reloaded >= 4);
        assert_eq!((a.counts.values, a.counts.cells), (1200, 1200));
        assert_eq!(a.todo_tiles().len(), 6);
        let keys = a.take_todo([3, 0, 0]).unwrap();
        assert_eq!(keys.len(), 200);
        assert!(keys.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(a.todo_tiles().len(), 5);
        assert_eq!(a.cell_tiles().count(), 6);
        drop(a);
        assert!(!spill_dir.exists(), "spill files are removed with the store");
    }

    #[test]
    fn the_file_format_round_trips_and_rejects_short_or_long_files() {
        let mut a = Added::default();
        a.values.set([1, -2, 3], f32::MIN_POSITIVE);
        a.cells.insert([-5, 6, 7]);
        a.edges.insert(([8, 9, -10], 1), 0.125);
        a.todo.extend([([1, 1, 1], 0), ([1, 1, 1], 0)]);
        let b = a.to_bytes();
        let r = Added::from_bytes(&b).unwrap();
        assert_eq!(r.values.iter().collect::<Vec<_>>(), vec![([1, -2, 3], f32::MIN_POSITIVE)]);
        assert_eq!(r.cells.sorted(), vec![[-5, 6, 7]]);
        assert_eq!((r.edges, r.todo), (a.edges.clone(), a.todo.clone()));
        assert!(Added::from_bytes(&b[..b.len() - 1]).is_none());
        let mut long = b.clone();
        long.push(0);
        assert!(Added::from_bytes(&long).is_none());
        assert!(Added::from_bytes(&b[..10]).is_none());
    }
}
