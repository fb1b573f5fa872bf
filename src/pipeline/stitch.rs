//! Stitch: merge the tiles' owned values, grown cells and refined edges on the global lattice,
//! restore the closure invariant where a surface left a tile's reach (repair waves: the missing
//! lattice points are evaluated by their owners, at most `max_repair_waves` waves, the rest
//! capped as outside, counted and warned about), refine the edges no owner refined yet (again by the owner of
//! the edge's lower end), then marching cubes with vertices keyed by global lattice edge — a
//! seam is an exact key match, never a geometric weld.
//!
//! The stitch is windowed, so its memory does not grow with the scan: nothing of the field is
//! held globally. A `View` answers "value of lattice point p", "is cell c grown", "parameter of
//! edge k" from a tile's *core* (the values, cells and refined edges of its own lattice points
//! and of a rim around them, the neighbours' margin values where no owner evaluated), built on
//! demand from the tile files (the neighbours' through their cached *shells*) and kept in caches
//! bounded in bytes. What the stitch itself adds (repair values and cells, the edges refined at
//! the stitch: a few percent of the lattice, but growing with the scan) is kept per owner tile in
//! a bounded cache that spills to the work directory (`super::added`). The mesh
//! is written tile by tile (cells in sorted order within each tile, tiles in strips, see
//! `strip_order`): each tile meshes a window of its core plus a rim of `min_component_faces` cells,
//! so that small components are recognised exactly (one that reaches the rim has more faces than
//! the threshold), and validates its core faces against that window; a vertex is written at its
//! first use and forgotten once every cell around its edge has been written.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use rayon::prelude::*;
use rustc_hash::FxHashMap;
use serde::Serialize;

use super::added::{AddedStore, WindowAdded};
use super::field::TileField;
use super::plan::{Plan, TileId};
use super::spill::Spill;
use super::tile::{LoadedTile, TileResult, TileStats, load};
use crate::error::{Error, MeshError};
use crate::mesh::grid::{CellSet, SparseField};
use crate::mesh::grow::{
    EDGE_EPS, EdgeKey, EdgeVertex, GrowConfig, GrowStats, GrownField, OUTSIDE, add, cells_around_edge, lerp, loop_centroid, polygonise,
    refine, triangulate,
};
use crate::mesh::tables::{EDGE_CORNERS, corner_offset, edge_axis};
use crate::mesh::validate::Report;
use crate::mesh::{Occupancy, TriMesh};

/// Counters of the stitch.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StitchStats {
    /// Lattice points no owner evaluated, taken from a neighbour's margin.
    pub margin_filled: u64,
    /// Seam samples: lattice points evaluated both by their owner and by a neighbour's margin
    /// (a neighbour stores only the margin values whose neighbourhood its gather box holds).
    pub seam_samples: u64,
    /// Of those, where the two disagree on inside/outside.
    pub seam_disagreements: u64,
    /// Largest disagreement fraction of one tile pair.
    pub worst_seam_disagreement: f64,
    /// Tile pairs disagreeing on more than 1 % of at least 20 samples.
    pub seams_failed: u64,
    /// Lattice points evaluated by repair waves (each by its owner).
    pub repair_evaluations: u64,
    /// Deepest repair wave that evaluated something (a cell's wave: the repair steps along the
    /// path that first found it).
    pub repair_waves: u64,
    /// Lattice points capped as outside after the last repair wave.
    pub capped_after_repair: u64,
    /// Lattice points owned by failed tiles, set outside (`--allow-partial`: the holes).
    pub failed_tile_points: u64,
    /// Edge vertices refined at the stitch (no owner had refined them).
    pub refined_at_stitch: u64,
    /// Edge vertices placed by linear interpolation (the owner's own signs disagreed).
    pub linear_vertices: u64,
    /// Tile loads for repairs and refinement.
    pub tile_loads: u64,
    /// Tile files read (a file is read again when the bounded cache dropped it).
    pub tile_file_reads: u64,
    /// Tile cores built from the tile files (again when the bounded cache dropped one).
    pub core_builds: u64,
    /// Owner tiles' stitch additions (repair values, cells, refined edges) written to the work
    /// directory when their bounded cache dropped them, and read back.
    pub added_spills: u64,
    /// See `added_spills`.
    pub added_reloads: u64,
    /// Lattice points in the final field.
    pub lattice_points: u64,
    /// Complete cells.
    pub cells: u64,
    /// Small components removed.
    pub removed_components: u64,
    /// Thread-seconds of it spent validating windows (windows run in parallel).
    pub validate_secs: f64,
    /// Seconds.
    pub secs: f64,
}

/// Where the stitch sends the mesh, in its final order.
pub trait MeshSink {
    /// Appends a vertex; returns its index.
    fn vertex(&mut self, p: [f64; 3], rgb: Option<[u8; 3]>) -> Result<u32, Error>;
    /// Appends a triangle.
    fn face(&mut self, f: [u32; 3]) -> Result<(), Error>;
}

impl MeshSink for crate::io::ply_writer::PlyMeshWriter {
    fn vertex(&mut self, p: [f64; 3], rgb: Option<[u8; 3]>) -> Result<u32, Error> {
        Ok(self.push_vertex(p, rgb)?)
    }

    fn face(&mut self, f: [u32; 3]) -> Result<(), Error> {
        Ok(self.push_face(f)?)
    }
}

/// Loads owner tiles on demand, keeping the most recent few (their fields can be large).
struct Owners<'a> {
    plan: &'a Plan,
    spill: &'a Spill,
    field: &'a dyn TileField,
    cache: Vec<(TileId, LoadedTile<'a>)>,
    capacity: usize,
    loads: u64,
    state_of: &'a dyn Fn(TileId) -> Option<std::path::PathBuf>,
}

impl<'a> Owners<'a> {
    /// Whether `t` is loaded now.
    fn holds(&self, t: TileId) -> bool {
        self.cache.iter().any(|(id, _)| *id == t)
    }

    /// From now on keeps at most `n` tiles loaded.
    fn keep_at_most(&mut self, n: usize) {
        self.capacity = n;
        let extra = self.cache.len().saturating_sub(n.max(1));
        self.cache.drain(..extra);
    }

    fn get(&mut self, t: TileId) -> Result<&mut LoadedTile<'a>, Error> {
        if let Some(i) = self.cache.iter().position(|(id, _)| *id == t) {
            let e = self.cache.remove(i);
            self.cache.push(e);
        } else {
            // The oldest goes before the new one is loaded.
            if self.cache.len() >= self.capacity.max(1) {
                self.cache.remove(0);
            }
            let state = (self.state_of)(t);
            let lt = load(self.plan, self.spill, self.field, t, state.as_deref())?;
            self.loads += 1;
            self.cache.push((t, lt));
        }
        Ok(&mut self.cache.last_mut().expect("just pushed").1)
    }
}

/// Stitch settings.
#[derive(Debug, Clone)]
pub struct StitchConfig {
    /// Growth settings (refinement, batch, cap, small components).
    pub grow: GrowConfig,
    /// Repair waves before the remaining missing points are capped as outside.
    pub max_repair_waves: u64,
    /// Owner tiles kept loaded.
    pub cached_tiles: usize,
    /// Bytes of decoded tile shells (three quarters) and tile cores (a quarter) kept in memory.
    pub cache_bytes: u64,
    /// Bytes of the stitch's own additions kept in memory ([`super::added`]); the rest go to
    /// files under `added_dir`.
    pub added_bytes: u64,
    /// Where additions beyond `added_bytes` are spilled (removed after the stitch).
    pub added_dir: std::path::PathBuf,
    /// Tiles that failed (`--allow-partial`): their lattice points are outside, unevaluated.
    pub failed: BTreeSet<TileId>,
    /// Vertex colours from the nearest input point: the spill's largest colour value (8-bit
    /// colours stay, 16-bit ones keep their high byte); `None` = no colours.
    pub colors: Option<u16>,
}

/// A small map cache bounded in bytes, dropping the least recently used entry.
struct Lru<V> {
    map: FxHashMap<TileId, (Arc<V>, u64, u64)>,
    bytes: u64,
    capacity: u64,
    clock: u64,
}

impl<V> Lru<V> {
    fn new(capacity: u64) -> Lru<V> {
        Lru { map: FxHashMap::default(), bytes: 0, capacity, clock: 0 }
    }

    fn get(&mut self, t: TileId) -> Option<Arc<V>> {
        self.clock += 1;
        let now = self.clock;
        self.map.get_mut(&t).map(|e| {
            e.1 = now;
            e.0.clone()
        })
    }

    /// Whether `t` is cached (its recency unchanged).
    fn contains(&self, t: TileId) -> bool {
        self.map.contains_key(&t)
    }

    fn insert(&mut self, t: TileId, v: Arc<V>, bytes: u64) {
        self.clock += 1;
        self.bytes += bytes;
        if let Some(old) = self.map.insert(t, (v, self.clock, bytes)) {
            self.bytes -= old.2;
        }
        while self.bytes > self.capacity && self.map.len() > 1 {
            let (&oldest, _) = self.map.iter().filter(|e| *e.0 != t).min_by_key(|e| (e.1.1, *e.0)).expect("more than one entry");
            let e = self.map.remove(&oldest).expect("present");
            self.bytes -= e.2;
        }
    }
}

/// What the stitch knows of the lattice around one tile: its core plus `ext` cells on every
/// side (the window a tile meshes), so that a pass over one tile's cells needs no other core.
#[derive(Default)]
struct Core {
    /// Inclusive box of lattice points (and lower corners of cells and edges) held.
    lo: [i64; 3],
    hi: [i64; 3],
    /// Owners' values, then margin values where the owner has none.
    field: SparseField,
    /// Grown cells (by lower corner).
    cells: CellSet,
    /// Refined edges, by lower end (NaN: no crossing seen by the owner).
    edges: FxHashMap<EdgeKey, f64>,
    /// Points of the tile's own core filled from a neighbour's margin.
    filled: u64,
    /// Points of the tile's own core with a value.
    points: u64,
}

impl Core {
    fn bytes(&self) -> u64 {
        self.field.bytes() + self.cells.bytes() + self.edges.len() as u64 * 48
    }

    fn holds(&self, p: [i64; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.lo[a] && p[a] <= self.hi[a])
    }
}

/// What neighbours read of a tile's result: its entries within `width` cells of its core's
/// faces, and all its margin values (they lie outside its core).
fn shell_of(r: &TileResult, core: ([i64; 3], [i64; 3]), width: i64) -> TileResult {
    let deep = |p: &[i64; 3]| (0..3).all(|a| p[a] >= core.0[a] + width && p[a] <= core.1[a] - width);
    // Exact capacities: a filtered `collect` keeps up to twice the length, and the cache
    // counts what is held.
    fn kept<T: Copy>(v: &[T], keep: impl Fn(&T) -> bool) -> Vec<T> {
        let mut out: Vec<T> = v.iter().copied().filter(|e| keep(e)).collect();
        out.shrink_to_fit();
        out
    }
    TileResult {
        id: r.id,
        key: r.key,
        values: kept(&r.values, |e| !deep(&e.0)),
        margin_values: r.margin_values.clone(),
        cells: kept(&r.cells, |c| !deep(c)),
        edges: kept(&r.edges, |e| !deep(&e.0.0)),
        stats: r.stats.clone(),
    }
}

/// Heap bytes of a result (its vectors' capacities).
fn result_bytes(r: &TileResult) -> u64 {
    fn heap<T>(v: &Vec<T>) -> usize {
        v.capacity() * std::mem::size_of::<T>()
    }
    (heap(&r.values) + heap(&r.margin_values) + heap(&r.cells) + heap(&r.edges)) as u64
}

/// The range of a sorted slice whose keys lie in the inclusive box (by x, then filtered).
fn in_box<'v, T: Copy>(v: &'v [T], key: impl Fn(&T) -> [i64; 3] + 'v, lo: [i64; 3], hi: [i64; 3]) -> impl Iterator<Item = T> + 'v {
    let a = v.partition_point(|e| key(e)[0] < lo[0]);
    let b = v.partition_point(|e| key(e)[0] <= hi[0]);
    v[a..b.max(a)].iter().copied().filter(move |e| {
        let p = key(e);
        (1..3).all(|k| p[k] >= lo[k] && p[k] <= hi[k])
    })
}

/// A tile read by [`View::read_tiles`]: its id, its shell and, when asked for, its whole result.
type Read = (TileId, Arc<TileResult>, Option<TileResult>);

/// Random access to the stitched field through bounded caches of tile files and tile cores,
/// plus what the stitch added (repairs, refined edges).
struct View<'a> {
    plan: &'a Plan,
    load: &'a (dyn Fn(TileId) -> Result<TileResult, Error> + Sync),
    done: &'a BTreeSet<TileId>,
    /// Cells a core holds beyond the tile's own on every side.
    ext: i64,
    /// Width of the shells kept of neighbours' results.
    shell_width: i64,
    shells: Lru<TileResult>,
    cores: Lru<Core>,
    last: Option<(TileId, Arc<Core>)>,
    /// Repair values and cells, edges refined at the stitch, by owner.
    added: AddedStore,
    file_reads: u64,
    core_builds: u64,
}

impl<'a> View<'a> {
    /// Reads the files of the done tiles `reads` in parallel, caching each shell that is not
    /// cached; returns each tile's shell and, for the tiles in `whole`, its whole result. The
    /// other results are dropped for their shells as they are decoded, so a thread holds one
    /// whole result at a time besides those.
    fn read_tiles(&mut self, reads: &[TileId], whole: &[TileId]) -> Result<Vec<Read>, Error> {
        let (plan, width, load) = (self.plan, self.shell_width, self.load);
        let loaded: Vec<Result<(Option<TileResult>, TileResult), Error>> = reads
            .par_iter()
            .map(|&u| {
                let r = load(u)?;
                let s = shell_of(&r, plan.core(u), width);
                Ok((whole.contains(&u).then_some(r), s))
            })
            .collect();
        let mut out = Vec::with_capacity(reads.len());
        for (&u, l) in reads.iter().zip(loaded) {
            let (r, s) = l?;
            self.file_reads += 1;
            let s = Arc::new(s);
            if !self.shells.contains(u) {
                let n = result_bytes(&s);
                self.shells.insert(u, s.clone(), n);
            }
            out.push((u, s, r));
        }
        Ok(out)
    }

    /// The shell of a tile's result (cached).
    fn shell(&mut self, t: TileId) -> Result<Option<Arc<TileResult>>, Error> {
        if !self.done.contains(&t) {
            return Ok(None);
        }
        if let Some(r) = self.shells.get(t) {
            return Ok(Some(r));
        }
        Ok(self.read_tiles(&[t], &[])?.pop().map(|e| e.1))
    }

    fn core(&mut self, t: TileId) -> Result<Arc<Core>, Error> {
        if let Some((id, c)) = &self.last
            && *id == t
        {
            return Ok(c.clone());
        }
        let c = match self.cores.get(t) {
            Some(c) => c,
            None => {
                let c = Arc::new(self.build_core(t)?);
                self.core_builds += 1;
                self.cores.insert(t, c.clone(), c.bytes());
                c
            }
        };
        self.last = Some((t, c.clone()));
        Ok(c)
    }

    /// The box of lattice points tile `t`'s core holds, and the tiles whose entries or margin
    /// values reach into it (sorted).
    fn core_box(&self, t: TileId) -> ([i64; 3], [i64; 3], Vec<TileId>) {
        let (clo, chi) = self.plan.core(t);
        let (lo, hi) = (clo.map(|v| v - self.ext), chi.map(|v| v + self.ext));
        let m = self.plan.margin_cells + 1;
        let mut nb = Vec::new();
        self.plan.tiles_in_box(lo.map(|v| v - m), hi.map(|v| v + m), &mut nb);
        nb.sort_unstable();
        (lo, hi, nb)
    }

    /// Tile `t`'s core, its files read one at a time: the repairs' cores come and go in no
    /// order, and building them through [`View::build_cores`] (all missing shells decoded at
    /// once) took the 10M stitch's peak from 184 to 223 MB.
    fn build_core(&mut self, t: TileId) -> Result<Core, Error> {
        let (lo, hi, nb) = self.core_box(t);
        let own = if self.done.contains(&t) { self.read_tiles(&[t], &[t])?.pop().and_then(|e| e.2).map(Arc::new) } else { None };
        let mut parts = Vec::with_capacity(nb.len());
        for &u in &nb {
            let r = if u == t { own.clone() } else { self.shell(u)? };
            parts.extend(r);
        }
        Ok(core_from(self.plan, t, lo, hi, own.as_deref(), &parts))
    }

    /// The cores of `ts`, those not cached built in parallel: the tile files they need are
    /// read and decoded in parallel, then the cores filled in parallel (the same cores as
    /// [`View::build_core`] builds; the 10M block's stitch built 651 cores from 4,142 file
    /// reads one after another while the other thread waited).
    fn cores(&mut self, ts: &[TileId]) -> Result<Vec<Arc<Core>>, Error> {
        let mut build: Vec<TileId> = Vec::new();
        for &t in ts {
            let last = self.last.as_ref().is_some_and(|l| l.0 == t);
            if !last && !self.cores.contains(t) && !build.contains(&t) {
                build.push(t);
            }
        }
        // One per thread at a time: each holds its whole own result while it builds.
        let mut fresh: FxHashMap<TileId, Arc<Core>> = FxHashMap::default();
        for build in build.chunks(rayon::current_num_threads().max(1)) {
            for (t, c) in self.build_cores(build)? {
                fresh.insert(t, c);
            }
        }
        // The cache may not hold the whole batch: the new cores are handed out directly.
        ts.iter().map(|&t| fresh.get(&t).cloned().map_or_else(|| self.core(t), Ok)).collect()
    }

    /// Reads the shells of `ts` that are not cached, in parallel.
    fn prefetch_shells(&mut self, ts: &[TileId]) -> Result<(), Error> {
        let mut missing: Vec<TileId> = ts.iter().copied().filter(|&u| self.done.contains(&u) && !self.shells.contains(u)).collect();
        missing.sort_unstable();
        missing.dedup();
        self.read_tiles(&missing, &[])?;
        Ok(())
    }

    /// Builds the cores of `build` (none cached), in parallel.
    fn build_cores(&mut self, build: &[TileId]) -> Result<Vec<(TileId, Arc<Core>)>, Error> {
        let boxes: Vec<([i64; 3], [i64; 3], Vec<TileId>)> = build.iter().map(|&t| self.core_box(t)).collect();
        // Files to read: the own results of the cores to build and the shells not cached.
        let mut reads: BTreeSet<TileId> = build.iter().copied().filter(|t| self.done.contains(t)).collect();
        let mut shells: FxHashMap<TileId, Arc<TileResult>> = FxHashMap::default();
        for (t, (_, _, nb)) in build.iter().zip(&boxes) {
            for &u in nb {
                if u == *t || !self.done.contains(&u) || shells.contains_key(&u) {
                    continue;
                }
                match self.shells.get(u) {
                    Some(s) => {
                        shells.insert(u, s);
                    }
                    None => {
                        reads.insert(u);
                    }
                }
            }
        }
        let reads: Vec<TileId> = reads.into_iter().collect();
        let mut own: FxHashMap<TileId, Arc<TileResult>> = FxHashMap::default();
        for (u, s, r) in self.read_tiles(&reads, build)? {
            shells.insert(u, s);
            if let Some(r) = r {
                own.insert(u, Arc::new(r));
            }
        }
        let plan = self.plan;
        let built: Vec<Core> = build
            .par_iter()
            .zip(&boxes)
            .map(|(&t, (lo, hi, nb))| {
                let parts: Vec<Arc<TileResult>> =
                    nb.iter().filter_map(|&u| if u == t { own.get(&u) } else { shells.get(&u) }.cloned()).collect();
                core_from(plan, t, *lo, *hi, own.get(&t).map(|r| &**r), &parts)
            })
            .collect();
        let mut out = Vec::with_capacity(build.len());
        for (&t, c) in build.iter().zip(built) {
            let c = Arc::new(c);
            self.core_builds += 1;
            self.cores.insert(t, c.clone(), c.bytes());
            out.push((t, c));
        }
        Ok(out)
    }

    /// Makes `core` (tile `t`'s) the current one.
    fn set_current(&mut self, t: TileId, core: Arc<Core>) {
        self.last = Some((t, core));
    }

    /// The core owning lattice point `p`, made the current one (no reference count traffic
    /// while lookups stay in one core).
    fn current(&mut self, p: [i64; 3]) -> Result<&Core, Error> {
        if self.last.as_ref().is_none_or(|l| !l.1.holds(p)) {
            self.core(self.plan.owner(p))?;
        }
        Ok(&self.last.as_ref().expect("set by core").1)
    }

    fn value(&mut self, p: [i64; 3]) -> Result<Option<f32>, Error> {
        match self.current(p)?.field.get(p) {
            Some(v) => Ok(Some(v)),
            None => self.added.value(self.plan.owner(p), p),
        }
    }

    fn is_cell(&mut self, c: [i64; 3]) -> Result<bool, Error> {
        if self.current(c)?.cells.contains(c) {
            return Ok(true);
        }
        self.added.has_cell(self.plan.owner(c), c)
    }

    fn edge(&mut self, k: &EdgeKey) -> Result<Option<f64>, Error> {
        match self.current(k.0)?.edges.get(k) {
            Some(&e) => Ok(Some(e)),
            None => self.added.edge(self.plan.owner(k.0), k),
        }
    }

    fn corners(&mut self, c: [i64; 3]) -> Result<[Option<f32>; 8], Error> {
        let mut v = [None; 8];
        for (k, slot) in v.iter_mut().enumerate() {
            *slot = self.value(add(c, corner_offset(k as u8)))?;
        }
        Ok(v)
    }
}

/// Tile `t`'s core over the box `[lo, hi]` from `parts`: its own result and its neighbours'
/// shells, in tile order (what any cache supplied them from, the same core).
fn core_from(plan: &Plan, t: TileId, lo: [i64; 3], hi: [i64; 3], own: Option<&TileResult>, parts: &[Arc<TileResult>]) -> Core {
    let (clo, chi) = plan.core(t);
    let mut core = Core { lo, hi, ..Default::default() };
    // Margin values fill what no owner evaluated, the first tile in id order winning (the
    // order tiles finished in must not matter).
    let mut fill = Vec::new();
    for r in parts {
        for (p, v) in in_box(&r.values, |e| e.0, lo, hi) {
            core.field.set(p, v);
        }
        for c in in_box(&r.cells, |c| *c, lo, hi) {
            core.cells.insert(c);
        }
        core.edges.extend(in_box(&r.edges, |e| e.0.0, lo, hi));
        fill.extend(in_box(&r.margin_values, |e| e.0, lo, hi));
    }
    let in_core = |p: &[i64; 3]| (0..3).all(|a| p[a] >= clo[a] && p[a] <= chi[a]);
    core.points = own.map_or(0, |r| r.values.len() as u64);
    for (p, v) in fill {
        if core.field.get(p).is_none() {
            core.field.set(p, v);
            if in_core(&p) {
                core.filled += 1;
                core.points += 1;
            }
        }
    }
    core
}

/// A grown cell the first repair wave asks the view about.
enum Open {
    /// A cell with a corner the core has no value for: the whole cell goes to the view.
    Corners([i64; 3]),
    /// A cell with all corners: the neighbours around its sign-changing edges the core does
    /// not hold as grown, then its sign-changing edges the core does not hold as refined, in
    /// the order [`grow_edges`] and [`unrefined`] visit them.
    Asks { cells: Vec<[i64; 3]>, edges: Vec<EdgeKey> },
}

/// What the first repair wave must still ask the view about grown `cells` after checking them
/// against a core holding them (read only, so pieces run in parallel): the core's answers are
/// the view's for every point it holds (any core holding a point has the same value, cell and
/// edge there), and only the rest is left to ask, in cell order.
fn scan_cells(core: &Core, cells: &[[i64; 3]]) -> Vec<Open> {
    let mut open = Vec::new();
    for &c in cells {
        let v: [Option<f32>; 8] = std::array::from_fn(|k| core.field.get(add(c, corner_offset(k as u8))));
        if v.iter().any(Option::is_none) {
            open.push(Open::Corners(c));
            continue;
        }
        let cells: Vec<[i64; 3]> = crossings(c, &v)
            .flat_map(|(p, axis)| cells_around_edge(p, axis))
            .filter(|&n| !(core.holds(n) && core.cells.contains(n)))
            .collect();
        let edges: Vec<EdgeKey> =
            crossings(c, &v).map(|(p, axis)| (p, axis as u8)).filter(|key| !(core.holds(key.0) && core.edges.contains_key(key))).collect();
        if !cells.is_empty() || !edges.is_empty() {
            open.push(Open::Asks { cells, edges });
        }
    }
    open
}

/// The sign-changing edges of cell `c` with corner values `v`, in [`EDGE_CORNERS`] order, as
/// (lower end, axis); edges with an unknown end are skipped.
fn crossings(c: [i64; 3], v: &[Option<f32>; 8]) -> impl Iterator<Item = ([i64; 3], usize)> + '_ {
    EDGE_CORNERS.iter().enumerate().filter_map(move |(e, &(a, b))| match (v[a as usize], v[b as usize]) {
        (Some(x), Some(y)) if (x < 0.0) != (y < 0.0) => Some((add(c, corner_offset(a)), edge_axis(e))),
        _ => None,
    })
}

/// Adds the four cells around every sign-changing edge of cell `c` that are not grown yet.
fn grow_edges(view: &mut View<'_>, c: [i64; 3], v: &[Option<f32>; 8], next: &mut Vec<[i64; 3]>) -> Result<(), Error> {
    for (p, axis) in crossings(c, v) {
        for n in cells_around_edge(p, axis) {
            if !view.is_cell(n)? && view.added.insert_cell(view.plan.owner(n), n)? {
                next.push(n);
            }
        }
    }
    Ok(())
}

/// Lists the sign-changing edges of cell `c` (all corners known) that no owner refined, by the
/// owner of their lower end (failed owners' edges stay linear).
fn unrefined(view: &mut View<'_>, c: [i64; 3], v: &[Option<f32>; 8], failed: &BTreeSet<TileId>) -> Result<(), Error> {
    if v.iter().any(Option::is_none) {
        return Err(MeshError::Occupancy(format!("closure violated: a corner of grown cell {c:?} was never evaluated")).into());
    }
    for (p, axis) in crossings(c, v) {
        let key = (p, axis as u8);
        let o = view.plan.owner(key.0);
        if view.edge(&key)?.is_none() && !failed.contains(&o) {
            view.added.push_todo(o, key)?;
        }
    }
    Ok(())
}

/// Cells waiting for repair, by owner in strip order: the owner and its cells with their waves.
type Front = BTreeMap<(i64, i64, i64, i64), (TileId, Vec<([i64; 3], u64)>)>;

/// Repair waves: each evaluates, by their owners, the points its cells miss.
struct Repairs<'a, 'b> {
    owners: &'b mut Owners<'a>,
    plan: &'a Plan,
    cfg: &'b StitchConfig,
    /// Deepest wave evaluated.
    waves: u64,
    /// Owner visits of the waves after the first.
    visits: u64,
    evaluations: u64,
    capped: u64,
    failed_points: u64,
}

impl Repairs<'_, '_> {
    /// Evaluates the points of wave `wave` by their owners, or caps them as outside past the
    /// last wave.
    fn eval(&mut self, pts: &mut Vec<[i64; 3]>, view: &mut View<'_>, wave: u64) -> Result<(), Error> {
        pts.sort_unstable();
        pts.dedup();
        if pts.is_empty() {
            return Ok(());
        }
        let mut out = vec![OUTSIDE; pts.len()];
        if wave > self.cfg.max_repair_waves {
            self.capped += pts.len() as u64;
        } else {
            self.waves = self.waves.max(wave);
            self.evaluations += pts.len() as u64;
            let mut by_owner: BTreeMap<TileId, Vec<usize>> = BTreeMap::new();
            for (i, &p) in pts.iter().enumerate() {
                let t = self.plan.owner(p);
                if self.cfg.failed.contains(&t) {
                    self.failed_points += 1;
                } else {
                    by_owner.entry(t).or_default().push(i);
                }
            }
            tracing::debug!(wave, points = pts.len(), owners = by_owner.len(), "stitch repair step");
            let lattice = self.plan.lattice;
            let mut vals = Vec::new();
            // Owners still loaded first: the first wave visits many owners, and in a fixed
            // order a cache smaller than the wave would reload each of them.
            let mut by_owner: Vec<(TileId, Vec<usize>)> = by_owner.into_iter().collect();
            by_owner.sort_by_key(|(t, _)| !self.owners.holds(*t));
            for (t, idx) in by_owner {
                let world: Vec<[f64; 3]> = idx.iter().map(|&i| lattice.world(pts[i])).collect();
                let lt = self.owners.get(t).map_err(|e| MeshError::Occupancy(format!("loading owner tile {t:?}: {e}")))?;
                lt.occ.eval_batch(&world, &mut vals)?;
                for (k, &i) in idx.iter().enumerate() {
                    out[i] = vals[k];
                }
            }
        }
        for (p, v) in pts.iter().zip(out) {
            view.added.set_value(self.plan.owner(*p), *p, v)?;
        }
        view.added.trim()
    }
}

/// Sums of the windows' validation, and the whole mesh's signed volume.
#[derive(Default)]
struct Checks {
    report: Report,
    first_failure: Option<String>,
    volume: f64,
}

impl Checks {
    fn add(&mut self, t: TileId, r: &Report) {
        let rep = &mut self.report;
        rep.num_boundary_edges += r.num_boundary_edges;
        for (all, part) in [
            (&mut rep.non_manifold_edges, &r.non_manifold_edges),
            (&mut rep.misoriented_edges, &r.misoriented_edges),
            (&mut rep.duplicate_vertices, &r.duplicate_vertices),
            (&mut rep.self_intersections, &r.self_intersections),
            (&mut rep.boundary_edges, &r.boundary_edges),
        ] {
            all.extend(part.iter().take(20usize.saturating_sub(all.len())));
        }
        for (all, part) in [
            (&mut rep.non_manifold_vertices, &r.non_manifold_vertices),
            (&mut rep.degenerate_faces, &r.degenerate_faces),
            (&mut rep.duplicate_faces, &r.duplicate_faces),
            (&mut rep.bad_indices, &r.bad_indices),
        ] {
            all.extend(part.iter().take(20usize.saturating_sub(all.len())));
        }
        if !r.is_valid() && self.first_failure.is_none() {
            self.first_failure = Some(format!("tile {t:?} (ids within its window): {}", r.failures()));
        }
    }

    fn finish(mut self, vertices: u64, faces: u64) -> (Report, Option<String>) {
        let r = &mut self.report;
        r.vertices = vertices as usize;
        r.faces = faces as usize;
        r.closed = r.num_boundary_edges == 0;
        r.edge_manifold = r.non_manifold_edges.is_empty();
        r.vertex_manifold = r.non_manifold_vertices.is_empty();
        r.oriented = r.misoriented_edges.is_empty();
        // Shell nesting needs the whole mesh; the total signed volume is the validator's own
        // rule for meshes of many shells.
        r.volume = self.volume;
        r.outward = self.volume > 0.0 || faces == 0;
        if r.closed {
            r.euler_characteristic = vertices as i64 - (3 * faces / 2) as i64 + faces as i64;
        }
        if !r.outward && self.first_failure.is_none() {
            self.first_failure = Some(format!("not outward oriented (signed volume {:.6e})", self.volume));
        }
        (self.report, self.first_failure)
    }
}

/// Merges the tiles' results and writes the mesh to `sink`, validating it window by window.
/// Returns the stitch counters, the sum of the tiles' own counters, the validation report of the
/// whole mesh (ids in its lists are window-local) and the first failure, if any.
#[allow(clippy::too_many_arguments)]
pub fn stitch(
    plan: &Plan,
    spill: &Spill,
    field: &dyn TileField,
    ids: &[TileId],
    load_result: &(dyn Fn(TileId) -> Result<TileResult, Error> + Sync),
    cfg: &StitchConfig,
    state_of: &dyn Fn(TileId) -> Option<std::path::PathBuf>,
    sink: &mut dyn MeshSink,
) -> Result<(StitchStats, TileStats, Report, Option<String>), Error> {
    let t0 = std::time::Instant::now();
    let lattice = plan.lattice;
    let done: BTreeSet<TileId> = ids.iter().copied().collect();
    // Cells around a tile's core that its window meshes (a small component reaching them has
    // more faces than the threshold).
    let rim = i64::from(cfg.grow.min_component_faces.max(1));
    let mut view = View {
        plan,
        load: load_result,
        done: &done,
        ext: rim + 1,
        shell_width: rim + plan.margin_cells + 3,
        // Shells serve every core build of a neighbourhood; a pass works on one core at a time.
        shells: Lru::new(cfg.cache_bytes / 4 * 3),
        cores: Lru::new(cfg.cache_bytes / 4),
        last: None,
        added: AddedStore::new(cfg.added_dir.clone(), cfg.added_bytes),
        file_reads: 0,
        core_builds: 0,
    };
    let mut st = StitchStats::default();
    let mut totals = TileStats::default();
    // Seam sign agreement (DESIGN §3): where a tile's margin overlaps its neighbour's own points,
    // both evaluated the same lattice points; compare their inside/outside per tile pair (the
    // owners' values only). The neighbour kept only values it saw the whole neighbourhood of, so
    // a disagreement is two fields differing, not a halo too short for a sparse spot (counted
    // per tile as `margin_cut` / `core_cut`). The same pass sums the tiles' counters and finds
    // the tiles that own grown cells.
    let mut seams: BTreeMap<(TileId, TileId), (u64, u64)> = BTreeMap::new();
    let mut sweep: BTreeSet<TileId> = BTreeSet::new();
    // Tiles holding values: every tile that ran, and the owners of margin values.
    let mut holders: BTreeSet<TileId> = done.clone();
    let threads = rayon::current_num_threads().max(1);
    let tiles = strip_order(plan, done.iter().copied());
    for (i, &t) in tiles.iter().enumerate() {
        if i % threads == 0 {
            // The next tiles' shells, read in parallel (the pass below asks for them one by one).
            view.prefetch_shells(&tiles[i..(i + threads).min(tiles.len())])?;
        }
        // The shell holds every margin value and the counters.
        let r = view.shell(t)?.expect("done tile");
        let s = &r.stats;
        totals.points_seen += s.points_seen;
        totals.points_used += s.points_used;
        totals.lattice_evaluations += s.lattice_evaluations;
        totals.margin_evaluations += s.margin_evaluations;
        totals.margin_cut += s.margin_cut;
        totals.core_cut += s.core_cut;
        totals.halo_short = totals.halo_short.max(s.halo_short);
        totals.capped += s.capped;
        totals.refine_evaluations += s.refine_evaluations;
        totals.cells += s.cells;
        totals.secs += s.secs;
        let mut last_owner: Option<(TileId, Option<Arc<TileResult>>)> = None;
        for &(p, v) in &r.margin_values {
            let o = plan.owner(p);
            if last_owner.as_ref().is_none_or(|l| l.0 != o) {
                // The owner's values near its faces are in its shell.
                last_owner = Some((o, view.shell(o)?));
                holders.insert(o);
            }
            let Some((_, Some(or))) = &last_owner else { continue };
            if let Ok(i) = or.values.binary_search_by_key(&p, |e| e.0) {
                let e = seams.entry((t, o)).or_default();
                e.0 += 1;
                e.1 += u64::from((v < 0.0) != (or.values[i].1 < 0.0));
            }
        }
        let mut prev = None;
        for &c in &r.cells {
            let o = plan.owner(c);
            if prev != Some(o) {
                sweep.insert(o);
                prev = Some(o);
            }
        }
    }
    for (&(a, b), &(n, bad)) in &seams {
        st.seam_samples += n;
        st.seam_disagreements += bad;
        let frac = bad as f64 / n as f64;
        st.worst_seam_disagreement = st.worst_seam_disagreement.max(frac);
        if frac > 0.01 && n >= 20 {
            st.seams_failed += 1;
            tracing::warn!(tile = ?a, neighbour = ?b, samples = n, disagreeing = bad, "tiles disagree on inside/outside at a seam (> 1 %)");
        }
    }
    tracing::debug!(
        peak_rss_mb = super::peak_rss_bytes() >> 20,
        file_reads = view.file_reads,
        core_builds = view.core_builds,
        "stitch: seams compared"
    );
    let mut owners = Owners { plan, spill, field, cache: Vec::new(), capacity: cfg.cached_tiles, loads: 0, state_of };
    let mut gs = GrowStats::default();
    // Repairs. The first wave is every grown cell: its missing corners are evaluated, then every
    // sign change adds the cells around it that no tile grew; later waves are those cells,
    // taken owner by owner (below).
    // Edges no owner refined (their crossing appeared only at the stitch), collected as each
    // cell's corners become known: refined below by the owner of their lower end.
    let (waves, repair, capped, failed_points) = {
        let mut rp = Repairs { owners: &mut owners, plan, cfg, waves: 0, visits: 0, evaluations: 0, capped: 0, failed_points: 0 };
        let (mut pending, mut deferred, mut next) = (Vec::new(), Vec::new(), Vec::new());
        holders.extend(sweep.iter().copied());
        let tiles = strip_order(plan, holders.iter().copied());
        for &t in &tiles {
            crate::signal::check()?;
            // One core at a time (a core is the stitch's largest buffer); its files are read in
            // parallel, and its cells are checked against it in parallel: what the core does not
            // settle is asked of the view below, in the order the cells come.
            let core = view.cores(&[t])?.pop().expect("one core");
            let (lo, hi) = plan.core(t);
            let own = core.cells.in_box(lo, hi);
            let piece = (own.len() / (4 * rayon::current_num_threads().max(1))).max(1024);
            let open: Vec<Vec<Open>> = own.par_chunks(piece).map(|cells| scan_cells(&core, cells)).collect();
            // Counted per owner (the repairs below are the points no tile stored).
            st.margin_filled += core.filled;
            st.lattice_points += core.points;
            st.cells += own.len() as u64;
            view.set_current(t, core);
            for item in open.into_iter().flatten() {
                match item {
                    Open::Corners(c) => {
                        let v = view.corners(c)?;
                        if v.iter().all(Option::is_some) {
                            grow_edges(&mut view, c, &v, &mut next)?;
                            unrefined(&mut view, c, &v, &cfg.failed)?;
                        } else {
                            for (k, x) in v.iter().enumerate() {
                                if x.is_none() {
                                    pending.push(add(c, corner_offset(k as u8)));
                                }
                            }
                            deferred.push(c);
                        }
                    }
                    Open::Asks { cells, edges } => {
                        for n in cells {
                            if !view.is_cell(n)? && view.added.insert_cell(plan.owner(n), n)? {
                                next.push(n);
                            }
                        }
                        for key in edges {
                            let o = plan.owner(key.0);
                            if view.edge(&key)?.is_none() && !cfg.failed.contains(&o) {
                                view.added.push_todo(o, key)?;
                            }
                        }
                    }
                }
            }
        }
        rp.eval(&mut pending, &mut view, 1)?;
        for c in deferred {
            let v = view.corners(c)?;
            grow_edges(&mut view, c, &v, &mut next)?;
            unrefined(&mut view, c, &v, &cfg.failed)?;
        }
        // Later waves owner by owner: the cells a repair adds go to the owner of their lower
        // corner, and an owner's cells are repaired until its own frontier is empty before the
        // next owner (in strip order) is taken, so that an owner's core and tile are built once
        // per visit instead of once per wave (10M block: 44 waves over the same 22 owners).
        // A cell's depth is the wave that found it along the path that found it first; without
        // the wave cap the grown cells and their values are those of global waves (the closure
        // of the sign-change rule, each point evaluated by its owner).
        let mut front = Front::new();
        let route = |front: &mut Front, next: &mut Vec<[i64; 3]>, depth: u64| {
            for n in next.drain(..) {
                let o = plan.owner(n);
                front.entry(strip_key(plan, o)).or_insert_with(|| (o, Vec::new())).1.push((n, depth));
            }
        };
        route(&mut front, &mut next, 1);
        while let Some((_, (t, cells))) = front.pop_first() {
            crate::signal::check()?;
            rp.visits += 1;
            let mut by_depth: BTreeMap<u64, Vec<[i64; 3]>> = BTreeMap::new();
            for (c, d) in cells {
                by_depth.entry(d).or_default().push(c);
            }
            while let Some((depth, mut batch)) = by_depth.pop_first() {
                batch.sort_unstable();
                pending.clear();
                for &c in &batch {
                    for (k, x) in view.corners(c)?.iter().enumerate() {
                        if x.is_none() {
                            pending.push(add(c, corner_offset(k as u8)));
                        }
                    }
                }
                rp.eval(&mut pending, &mut view, depth + 1)?;
                for &c in &batch {
                    let v = view.corners(c)?;
                    grow_edges(&mut view, c, &v, &mut next)?;
                    unrefined(&mut view, c, &v, &cfg.failed)?;
                }
                // Cells of this owner stay in this visit; the others wait for their owner's.
                let (mine, theirs): (Vec<[i64; 3]>, Vec<[i64; 3]>) = next.drain(..).partition(|n| plan.owner(*n) == t);
                if !mine.is_empty() {
                    by_depth.entry(depth + 1).or_default().extend(mine);
                }
                next = theirs;
                route(&mut front, &mut next, depth + 1);
            }
        }
        if rp.evaluations > 0 {
            tracing::info!(
                points = rp.evaluations,
                deepest_wave = rp.waves,
                owner_visits = rp.visits,
                capped = rp.capped,
                "stitch repairs (owners evaluated points their growth did not reach)"
            );
        }
        if rp.capped > 0 {
            // The capped points are mostly inside: outside values next to the inside points
            // behind the surface open a second, inner surface that the closure rule then
            // follows along the whole solid (a sphere of radius 40 h capped at 64 waves: twice
            // the faces, 96 components; tests/pipeline.rs).
            tracing::warn!(
                capped = rp.capped,
                max_repair_waves = cfg.max_repair_waves,
                "stitch repairs stopped at the wave cap: lattice points capped as outside; the mesh is closed but hollow behind the surfaces they stopped (raise pipeline.max_repair_waves)"
            );
        }
        (rp.waves, rp.evaluations, rp.capped, rp.failed_points)
    };
    st.repair_waves = waves;
    st.repair_evaluations = repair;
    st.capped_after_repair = capped;
    st.failed_tile_points = failed_points;
    st.cells += view.added.counts.cells;
    sweep.extend(view.added.cell_tiles());
    tracing::debug!(
        peak_rss_mb = super::peak_rss_bytes() >> 20,
        repaired_cells = view.added.counts.cells,
        file_reads = view.file_reads,
        core_builds = view.core_builds,
        owner_loads = owners.loads,
        "stitch: repairs done"
    );
    // One owner load per owner: the previous one need not stay loaded (at 10M the peak of the
    // stitch was here, with two owner tiles held).
    owners.keep_at_most(1);
    for t in view.added.todo_tiles() {
        let keys = view.added.take_todo(t)?;
        let mut verts = Vec::with_capacity(keys.len());
        for k in &keys {
            let mut hi = k.0;
            hi[k.1 as usize] += 1;
            let (fa, fb) = (view.value(k.0)?.unwrap_or(0.0), view.value(hi)?.unwrap_or(0.0));
            verts.push(EdgeVertex { a: lattice.world(k.0), b: lattice.world(hi), fa, fb });
        }
        let lt = owners.get(t)?;
        let r = refine(&verts, cfg.grow.refine_iterations, &mut lt.occ, cfg.grow.batch_queries, &mut gs)?;
        st.refined_at_stitch += keys.len() as u64;
        for (k, tp) in keys.into_iter().zip(r) {
            view.added.set_edge(t, k, tp)?;
        }
        view.added.trim()?;
    }
    st.tile_loads = owners.loads;
    drop(owners);
    tracing::debug!(
        peak_rss_mb = super::peak_rss_bytes() >> 20,
        file_reads = view.file_reads,
        core_builds = view.core_builds,
        "stitch: edges refined"
    );
    // Meshing, tile by tile: windows from their cores alone, a few in parallel, then written in
    // tile order (vertices at first use, forgotten once every cell around their edge is out).
    let frozen = Frozen { plan, spill, cfg, rim };
    // Meshing builds each core once, for its window: the cores cached for the repairs go (up to
    // a quarter of the stitch's cache), and the cache keeps only the latest from here on, which
    // leaves room for the cores built at once below (one per thread).
    view.cores = Lru::new(0);
    view.last = None;
    let mut nb = Vec::new();
    let mut frontier: FxHashMap<EdgeKey, u32> = FxHashMap::default();
    let order = strip_order(plan, sweep.iter().copied());
    let rank: FxHashMap<TileId, usize> = order.iter().enumerate().map(|(i, &t)| (t, i)).collect();
    // Vertices to forget after the tile of each rank is written.
    let mut forget: BTreeMap<usize, Vec<EdgeKey>> = BTreeMap::new();
    let mut checks = Checks::default();
    let (mut vertices, mut faces) = (0u64, 0u64);
    let mut clock = [0f64; 4];
    // Windows one per thread at a time: their cores are built in parallel too, so each holds
    // its whole own result while it builds (a chunk of 2 per thread was no faster at 10M and
    // peaked 21 MB higher).
    let mut build = |chunk: &[TileId]| -> Result<Vec<Result<Window, Error>>, Error> {
        let cores = view.cores(chunk)?;
        let added = chunk
            .iter()
            .map(|&t| {
                let (lo, hi) = plan.core(t);
                view.added.window(plan, lo.map(|v| v - rim), hi.map(|v| v + rim), &mut nb)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(chunk.par_iter().zip(&cores).zip(&added).map(|((&t, c), a)| mesh_window(&frozen, t, c, a)).collect())
    };
    let mut write = |windows: Vec<Result<Window, Error>>| -> Result<(), Error> {
        for w in windows {
            let w = w?;
            let t = w.tile;
            st.removed_components += w.removed;
            for (c, x) in clock.iter_mut().zip(w.secs) {
                *c += x;
            }
            if let Some(r) = &w.report {
                checks.add(t, r);
            }
            let mut centres: FxHashMap<u32, u32> = FxHashMap::default();
            for f in &w.faces {
                let mut g = [0u32; 3];
                for (slot, &v) in g.iter_mut().zip(f) {
                    let p = w.positions[v as usize];
                    let rgb = w.colours.as_ref().map(|c| c[v as usize]);
                    *slot = if (v as usize) < w.keys.len() {
                        let key = w.keys[v as usize];
                        match frontier.get(&key) {
                            Some(&id) => id,
                            None => {
                                let id = sink.vertex(p, rgb)?;
                                vertices += 1;
                                st.linear_vertices += u64::from(w.linear[v as usize]);
                                frontier.insert(key, id);
                                // Forgotten after the last tile owning a cell around the edge
                                // (tiles outside the sweep own no cell).
                                let last = cells_around_edge(key.0, key.1 as usize)
                                    .iter()
                                    .filter_map(|n| rank.get(&plan.owner(*n)).copied())
                                    .fold(rank[&t], usize::max);
                                forget.entry(last).or_default().push(key);
                                id
                            }
                        }
                    } else {
                        match centres.get(&v) {
                            Some(&id) => id,
                            None => {
                                let id = sink.vertex(p, rgb)?;
                                vertices += 1;
                                centres.insert(v, id);
                                id
                            }
                        }
                    };
                }
                sink.face(g)?;
                faces += 1;
                checks.volume += crate::mesh::tet_volume(f.map(|v| w.positions[v as usize]), lattice.origin);
            }
            while let Some(e) = forget.first_entry() {
                if *e.key() > rank[&t] {
                    break;
                }
                for k in e.remove() {
                    frontier.remove(&k);
                }
            }
        }
        Ok(())
    };
    // Each chunk's windows are built while the previous chunk's are written (one thread, in
    // tile order: the same bytes), which left the other core idle; only the finished windows'
    // faces, positions and keys are held meanwhile. The stitch alone on the 1M block (its tiles
    // reused): 149-152 % CPU before, 155-157 % with this, wall within the noise.
    let mut pending: Vec<Result<Window, Error>> = Vec::new();
    for chunk in order.chunks(rayon::current_num_threads().max(1)) {
        // SIGTERM / Ctrl-C stop a long stitch between windows (nothing is at the output yet).
        crate::signal::check()?;
        let mut next = None;
        let written = rayon::in_place_scope(|s| {
            s.spawn(|_| next = Some(build(chunk)));
            write(std::mem::take(&mut pending))
        });
        written?;
        pending = next.expect("the chunk's windows were built")?;
    }
    write(pending)?;
    st.lattice_points += view.added.counts.values;
    st.added_spills = view.added.counts.spilled;
    st.added_reloads = view.added.counts.reloaded;
    st.tile_file_reads = view.file_reads;
    st.core_builds = view.core_builds;
    tracing::debug!(
        peak_rss_mb = super::peak_rss_bytes() >> 20,
        vertices,
        faces,
        ?clock,
        "stitch: meshed (thread seconds: windows, polygons, components, validation)"
    );
    st.validate_secs = clock[3];
    let (report, failure) = checks.finish(vertices, faces);
    st.secs = t0.elapsed().as_secs_f64();
    Ok((st, totals, report, failure))
}

/// The order the stitch visits tiles in: strips of two grid tiles along x, each walked along y,
/// then x, then z. A tile's pass reads its neighbours' shells, so the tiles in use at once are a
/// few strip widths (4 × 3 × the tiles along z), whatever the scan's extent; in plain id order
/// they would be two whole columns of the tile grid, which grow with the scan.
fn strip_order(plan: &Plan, tiles: impl Iterator<Item = TileId>) -> Vec<TileId> {
    let mut v: Vec<TileId> = tiles.collect();
    v.sort_unstable_by_key(|&t| strip_key(plan, t));
    v
}

/// The sort key of [`strip_order`] (the tile stage runs its tiles in this order too, so that
/// consecutive tiles share their encoder blocks).
pub(crate) fn strip_key(plan: &Plan, t: TileId) -> (i64, i64, i64, i64) {
    (t[0].div_euclid(2 * plan.split_scale), t[1], t[0], t[2])
}

/// What every window's meshing reads.
struct Frozen<'a> {
    plan: &'a Plan,
    spill: &'a Spill,
    cfg: &'a StitchConfig,
    rim: i64,
}

/// One tile's share of the mesh: the faces of the cells it owns, with window-local vertices.
struct Window {
    tile: TileId,
    /// Faces of the tile's own cells (small components removed).
    faces: Vec<[u32; 3]>,
    positions: Vec<[f64; 3]>,
    /// The lattice edge of each vertex below `keys.len()` (the rest are loop centres).
    keys: Vec<EdgeKey>,
    /// Vertices placed by linear interpolation.
    linear: Vec<bool>,
    /// Vertex colours, when the run has them.
    colours: Option<Vec<[u8; 3]>>,
    report: Option<Report>,
    /// Small components removed (counted by the tile owning their lowest cell).
    removed: u64,
    /// Seconds: window, polygons, components, validation.
    secs: [f64; 4],
}

/// Meshes tile `t`'s window (its core plus `rim` cells) from its core and the stitch's additions
/// in the window.
fn mesh_window(fz: &Frozen<'_>, t: TileId, core: &Core, added: &WindowAdded) -> Result<Window, Error> {
    let (plan, rim, lattice) = (fz.plan, fz.rim, fz.plan.lattice);
    let mut secs = [0f64; 4];
    let mut tk = std::time::Instant::now();
    let mut lap = |i: usize| {
        secs[i] += tk.elapsed().as_secs_f64();
        tk = std::time::Instant::now();
    };
    let (lo, hi) = plan.core(t);
    let (wlo, whi) = (lo.map(|v| v - rim), hi.map(|v| v + rim));
    let mut w = GrownField::new(lattice, None);
    for c in core.cells.in_box(wlo, whi) {
        w.cells.insert(c);
    }
    for &c in &added.cells {
        w.cells.insert(c);
    }
    for c in w.cells.sorted() {
        for k in 0..8u8 {
            let p = add(c, corner_offset(k));
            if w.field.get(p).is_none() {
                let v = core.field.get(p).or_else(|| added.values.get(&p).copied()).ok_or_else(|| {
                    MeshError::Occupancy(format!("closure violated: lattice point {p:?} of grown cell {c:?} was never evaluated"))
                })?;
                w.field.set(p, v);
            }
        }
    }
    lap(0);
    let polys = polygonise(&w, true)?;
    lap(1);
    let mut positions = Vec::with_capacity(polys.len());
    let mut linear_of = Vec::with_capacity(polys.len());
    for (i, k) in polys.keys.iter().enumerate() {
        let v = polys.vertex(&w, i);
        let tp = match core.edges.get(k).or_else(|| added.edges.get(k)) {
            Some(&tp) if !tp.is_nan() => Some(tp),
            _ => None,
        };
        linear_of.push(tp.is_none());
        positions.push(lerp(v.a, v.b, tp.unwrap_or_else(|| linear(&v))));
    }
    let mut tris: Vec<[u32; 3]> = Vec::new();
    let mut tri_cell: Vec<[i64; 3]> = Vec::new();
    for (pi, poly) in polys.polys.iter().enumerate() {
        let centre = (poly.len() > 4).then(|| {
            positions.push(loop_centroid(poly, &positions));
            (positions.len() - 1) as u32
        });
        let before = tris.len();
        triangulate(poly, centre, &mut tris);
        tri_cell.extend(std::iter::repeat_n(polys.cells[pi], tris.len() - before));
    }
    // Components of the window; one that reaches the rim is larger than the threshold.
    let mut parent: Vec<u32> = (0..positions.len() as u32).collect();
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            p[x as usize] = p[p[x as usize] as usize];
            x = p[x as usize];
        }
        x
    }
    for f in &tris {
        let a = find(&mut parent, f[0]);
        for &v in &f[1..] {
            let b = find(&mut parent, v);
            if a != b {
                parent[b as usize] = a;
            }
        }
    }
    let on_rim = |c: &[i64; 3]| (0..3).any(|a| c[a] <= wlo[a] || c[a] >= whi[a]);
    let mut comp: FxHashMap<u32, (usize, bool, [i64; 3])> = FxHashMap::default();
    for (f, c) in tris.iter().zip(&tri_cell) {
        let e = comp.entry(find(&mut parent, f[0])).or_insert((0, false, *c));
        e.0 += 1;
        e.1 |= on_rim(c);
        e.2 = e.2.min(*c);
    }
    let min_faces = fz.cfg.grow.min_component_faces as usize;
    let small = |e: &(usize, bool, [i64; 3])| e.0 < min_faces && !e.1;
    // A small component spanning tiles is counted by the tile owning its lowest cell.
    let removed = comp.values().filter(|e| small(e) && plan.owner(e.2) == t).count() as u64;
    let keep: Vec<bool> = tris.iter().map(|f| !small(&comp[&find(&mut parent, f[0])])).collect();
    let is_core: Vec<bool> = tri_cell.iter().map(|c| plan.owner(*c) == t).collect();
    // Validation needs the core faces and their neighbours: the cells one step around.
    let near = |c: &[i64; 3]| (0..3).all(|a| c[a] >= lo[a] - 1 && c[a] <= hi[a] + 1);
    let kept: Vec<usize> = (0..tris.len()).filter(|&i| keep[i] && near(&tri_cell[i])).collect();
    let window = TriMesh { positions, triangles: kept.iter().map(|&i| tris[i]).collect() };
    let core_mask: Vec<bool> = kept.iter().map(|&i| is_core[i]).collect();
    lap(2);
    let any_core = core_mask.iter().any(|&c| c);
    let report = any_core.then(|| crate::mesh::validate::validate_window(&window, &core_mask));
    lap(3);
    let faces: Vec<[u32; 3]> = window.triangles.iter().zip(&core_mask).filter(|e| *e.1).map(|e| *e.0).collect();
    // Colours: nearest input point among those around the core (every vertex of a core face
    // lies within the distance cap plus a cell of some point, so the nearest is in there).
    let colours = match fz.cfg.colors {
        Some(max) if any_core => {
            let reach = plan.max_distance + 3.0 * plan.h();
            let (blo, bhi) = plan.core_box(t);
            let spill = fz.spill;
            let g = spill
                .gather(blo.map(|v| v - reach), bhi.map(|v| v + reach))
                .map_err(|e| crate::error::WriteError::Io { path: spill.path().to_path_buf(), source: e })?;
            let mut out = vec![[200u8; 3]; window.positions.len()];
            if !g.positions.is_empty() && g.rgb.len() == g.positions.len() {
                let tree = kiddo::ImmutableKdTree::<f64, 3>::new_from_slice(&g.positions)
                    .map_err(|e| MeshError::Occupancy(format!("k-d tree: {e}")))?;
                for f in &faces {
                    for &v in f {
                        let n = tree.query(&window.positions[v as usize]).nearest_one::<kiddo::SquaredEuclidean<f64>>().execute();
                        out[v as usize] = g.rgb[n.item as usize].map(|c| if max <= 255 { c as u8 } else { (c >> 8) as u8 });
                    }
                }
            }
            Some(out)
        }
        _ => None,
    };
    Ok(Window { tile: t, faces, positions: window.positions, keys: polys.keys, linear: linear_of, colours, report, removed, secs })
}

/// Linear interpolation of the zero crossing, kept strictly inside the edge.
fn linear(v: &EdgeVertex) -> f64 {
    let (a, b) = (v.fa as f64, v.fb as f64);
    let t = if a == b { 0.5 } else { a / (a - b) };
    if t.is_finite() { t.clamp(EDGE_EPS, 1.0 - EDGE_EPS) } else { 0.5 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shell_keeps_the_faces_of_its_core_and_counts_what_it_holds() {
        // A 10³ core with one entry per lattice point; the shell keeps those within 2 of a face.
        let core = ([0i64; 3], [9i64; 3]);
        let pts: Vec<[i64; 3]> = (0..1000).map(|i| [i / 100, (i / 10) % 10, i % 10]).collect();
        let r = TileResult {
            values: pts.iter().map(|&p| (p, 1.0)).collect(),
            cells: pts.clone(),
            edges: pts.iter().map(|&p| ((p, 0u8), 0.5)).collect(),
            ..Default::default()
        };
        let s = shell_of(&r, core, 2);
        // 10³ minus the 6³ deep inside.
        assert_eq!(s.values.len(), 1000 - 216);
        assert_eq!(s.cells.len(), 1000 - 216);
        assert_eq!(s.edges.len(), 1000 - 216);
        assert!(s.values.iter().all(|e| (0..3).any(|a| e.0[a] < 2 || e.0[a] > 7)));
        // The cache is charged for what the shell holds: exact capacities, true element sizes.
        assert_eq!(s.values.capacity(), s.values.len());
        let held = s.values.len() * std::mem::size_of::<([i64; 3], f32)>()
            + s.cells.len() * std::mem::size_of::<[i64; 3]>()
            + s.edges.len() * std::mem::size_of::<(EdgeKey, f64)>();
        assert_eq!(result_bytes(&s), held as u64);
        assert!(result_bytes(&s) >= (784 * (32 + 24 + 40)) as u64);
    }
}
