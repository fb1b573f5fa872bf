//! Encoder blocks: the learned model's latents computed once per block of a fixed world grid
//! (its edge and context halo set in model units, independent of `--tile`) and shared by every
//! tile that sees the block's points. A point's latent then depends on the point alone, not on
//! which tile asks, so neighbouring tiles evaluate the same field wherever they overlap and the
//! mesh does not depend on the tiling (DESIGN.md §3 "seamless"; the per-tile encoder gave each
//! tile its own crop as context, and tiles disagreed on inside/outside at 10–27 % of seam
//! samples).
//!
//! Blocks are computed on first use by whichever tile needs them, stored in the work directory
//! (one zstd file per block, written atomically, so concurrent array jobs at worst compute one
//! twice) and kept in an in-memory cache bounded in bytes (a share of `--memory`).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

use rustc_hash::FxHashMap;

use super::spill::Spill;
use crate::error::{Error, MeshError, WriteError};

/// A block of the encoder grid.
pub type BlockId = [i64; 3];

/// The encoded points of one block's core: position bits → row.
#[derive(Debug, Default)]
pub struct BlockRows {
    /// Row index of each point, by the bits of its world position.
    index: FxHashMap<[u64; 3], u32>,
    /// `[n × width]` rows (the decoder's `W_z·z + b`).
    rows: Vec<f32>,
    width: usize,
}

impl BlockRows {
    /// Bytes held in memory (rows plus the position index, ~48 bytes an entry).
    pub fn bytes(&self) -> u64 {
        (self.rows.len() * 4 + self.index.len() * 48) as u64
    }

    /// Rows of `positions` (`[n × width]` row-major).
    pub fn new(positions: &[[f64; 3]], rows: Vec<f32>, width: usize) -> BlockRows {
        let index = positions.iter().enumerate().map(|(i, p)| (bits(*p), i as u32)).collect();
        BlockRows { index, rows, width }
    }

    /// The row of the point at exactly `p`, if the block encoded it.
    pub fn row(&self, p: [f64; 3]) -> Option<&[f32]> {
        let i = *self.index.get(&bits(p))? as usize;
        Some(&self.rows[i * self.width..(i + 1) * self.width])
    }

    /// Writes the rows: `n`, `width` (u64), `n` position-bit triples, `n × width` f32, all
    /// little-endian, streamed (no copy of the block in memory).
    fn write_to(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        let mut pts: Vec<(&[u64; 3], &u32)> = self.index.iter().collect();
        pts.sort_unstable_by_key(|e| *e.1);
        w.write_all(&(pts.len() as u64).to_le_bytes())?;
        w.write_all(&(self.width as u64).to_le_bytes())?;
        let mut buf = Vec::with_capacity(1 << 16);
        for (b, _) in &pts {
            for v in b.iter() {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            if buf.len() >= 1 << 16 {
                w.write_all(&buf)?;
                buf.clear();
            }
        }
        for v in &self.rows {
            buf.extend_from_slice(&v.to_le_bytes());
            if buf.len() >= 1 << 16 {
                w.write_all(&buf)?;
                buf.clear();
            }
        }
        w.write_all(&buf)
    }

    /// Reads what [`BlockRows::write_to`] wrote, streamed (the rows are decoded straight into
    /// their own vector: a block read costs the block, not twice it). `None` if the data is
    /// short, long or inconsistent.
    fn read_from(r: &mut impl std::io::Read) -> Option<BlockRows> {
        let mut u = [0u8; 8];
        let mut next = |r: &mut dyn std::io::Read| -> Option<u64> {
            r.read_exact(&mut u).ok()?;
            Some(u64::from_le_bytes(u))
        };
        let (n, width) = (next(r)? as usize, next(r)? as usize);
        // A corrupt header must not allocate without bound: the rows must then be there.
        if n.checked_mul(width.max(1))? > 1 << 34 {
            return None;
        }
        let mut index = FxHashMap::default();
        index.reserve(n);
        let mut buf = vec![0u8; 24 * 2730];
        let mut i = 0;
        while i < n {
            let m = (n - i).min(2730);
            r.read_exact(&mut buf[..24 * m]).ok()?;
            for (k, c) in buf[..24 * m].chunks_exact(24).enumerate() {
                let w = |o: usize| u64::from_le_bytes(c[o..o + 8].try_into().expect("8 bytes"));
                index.insert([w(0), w(8), w(16)], (i + k) as u32);
            }
            i += m;
        }
        let total = n * width;
        let mut rows = Vec::with_capacity(total);
        while rows.len() < total {
            let m = (total - rows.len()).min(buf.len() / 4);
            r.read_exact(&mut buf[..4 * m]).ok()?;
            rows.extend(buf[..4 * m].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))));
        }
        // Nothing may follow.
        if r.read(&mut u).ok()? != 0 {
            return None;
        }
        Some(BlockRows { index, rows, width })
    }
}

fn bits(p: [f64; 3]) -> [u64; 3] {
    p.map(f64::to_bits)
}

type Slot = Arc<OnceLock<Result<Arc<BlockRows>, String>>>;

/// The blocks of one work directory: the spill they gather from, their files, a cache.
pub struct BlockStore {
    /// The run's point spill.
    pub spill: Spill,
    dir: PathBuf,
    slots: Mutex<Slots>,
    capacity_bytes: u64,
    stats: Mutex<BlockStats>,
    /// Held while a block is encoded: one encode at a time. An encode is parallel inside (its
    /// convolutions use every core), and its buffers are the largest of the tile stage
    /// (hundreds of MB for an interior block), so two at once doubled the peak for no speed.
    encoding: Mutex<()>,
}

/// What the block store did (the run summary's `blocks`).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct BlockStats {
    /// Blocks encoded (and written).
    pub encoded: u64,
    /// Blocks read from their files (not in memory).
    pub read: u64,
    /// Thread-seconds spent reading them.
    pub read_secs: f64,
    /// Seconds spent on the blocks encoded (gathering their points, the encoder, writing the
    /// file; not the wait for the encoder, which takes one block at a time).
    pub encode_secs: f64,
}

/// The cache: slots by block, their order of last use, the bytes of those that are ready.
#[derive(Default)]
struct Slots {
    map: FxHashMap<BlockId, Slot>,
    order: VecDeque<BlockId>,
    ready: FxHashMap<BlockId, u64>,
    bytes: u64,
    /// The largest block seen: room for one more is made before a block is read or encoded.
    largest: u64,
}

impl BlockStore {
    /// The store under `dir` (created on first write), keeping up to `capacity_bytes` of
    /// blocks in memory (at least the one just used), the block being read or encoded included:
    /// room for one block as large as the largest seen is made before it comes in. The least
    /// recently used blocks are dropped first and read back from their files when asked for
    /// again.
    pub fn new(spill: Spill, dir: PathBuf, capacity_bytes: u64) -> BlockStore {
        BlockStore { spill, dir, slots: Mutex::new(Slots::default()), capacity_bytes, stats: Mutex::default(), encoding: Mutex::new(()) }
    }

    /// Counters so far.
    pub fn stats(&self) -> BlockStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Bytes of blocks held in memory now.
    pub fn cached_bytes(&self) -> u64 {
        self.slots.lock().unwrap_or_else(|e| e.into_inner()).bytes
    }

    fn path(&self, b: BlockId, content: u64) -> PathBuf {
        self.dir.join(format!("block_{}_{}_{}_{content:016x}.zst", b[0], b[1], b[2]))
    }

    /// Block `b`: from memory, else its file (named by `content`, the key of the points it
    /// reads), else `compute` (then written). Threads asking for a block being computed wait
    /// for it instead of computing it again.
    pub fn get(
        &self,
        b: BlockId,
        content: impl FnOnce() -> u64,
        compute: impl FnOnce() -> Result<BlockRows, Error>,
    ) -> Result<Arc<BlockRows>, Error> {
        let slot = {
            let mut g = self.slots.lock().unwrap_or_else(|e| e.into_inner());
            match g.map.get(&b).cloned() {
                Some(s) => {
                    // Least recently used first out: a block every tile of a neighbourhood
                    // uses stays while they run.
                    if let Some(i) = g.order.iter().position(|&o| o == b) {
                        g.order.remove(i);
                        g.order.push_back(b);
                    }
                    s
                }
                None => {
                    let s: Slot = Arc::default();
                    g.map.insert(b, s.clone());
                    g.order.push_back(b);
                    s
                }
            }
        };
        let r = slot.get_or_init(|| {
            self.evict(b, self.capacity_bytes.saturating_sub(self.largest()));
            let path = self.path(b, content());
            let t = std::time::Instant::now();
            if let Some(rows) = read(&path) {
                let mut st = self.stats.lock().unwrap_or_else(|e| e.into_inner());
                st.read += 1;
                st.read_secs += t.elapsed().as_secs_f64();
                return Ok(Arc::new(rows));
            }
            let (rows, secs) = {
                let _one_at_a_time = self.encoding.lock().unwrap_or_else(|e| e.into_inner());
                let t = std::time::Instant::now();
                (compute().map_err(|e| e.to_string())?, t.elapsed().as_secs_f64())
            };
            let t = std::time::Instant::now();
            write(&self.dir, &path, &rows).map_err(|e| e.to_string())?;
            let mut st = self.stats.lock().unwrap_or_else(|e| e.into_inner());
            st.encoded += 1;
            st.encode_secs += secs + t.elapsed().as_secs_f64();
            Ok(Arc::new(rows))
        });
        if let Ok(rows) = r {
            self.account(b, rows.bytes());
        }
        r.clone().map_err(|e| MeshError::Occupancy(format!("encoder block {b:?}: {e}")).into())
    }

    /// Counts a ready block's bytes once, then drops the oldest ready blocks other than `b`
    /// while the cache is over its capacity. Blocks still being computed are never dropped
    /// (a thread waiting on one would compute it again).
    fn account(&self, b: BlockId, bytes: u64) {
        let mut g = self.slots.lock().unwrap_or_else(|e| e.into_inner());
        if !g.map.contains_key(&b) || g.ready.contains_key(&b) {
            return;
        }
        g.ready.insert(b, bytes);
        g.bytes += bytes;
        g.largest = g.largest.max(bytes);
        drop(g);
        self.evict(b, self.capacity_bytes);
    }

    fn largest(&self) -> u64 {
        self.slots.lock().unwrap_or_else(|e| e.into_inner()).largest
    }

    /// Drops the least recently used ready blocks other than `b` until at most `bytes` are
    /// held.
    fn evict(&self, b: BlockId, bytes: u64) {
        let mut g = self.slots.lock().unwrap_or_else(|e| e.into_inner());
        let mut i = 0;
        while g.bytes > bytes && i < g.order.len() {
            let old = g.order[i];
            match g.ready.get(&old).copied() {
                Some(n) if old != b => {
                    g.order.remove(i);
                    g.map.remove(&old);
                    g.ready.remove(&old);
                    g.bytes -= n;
                }
                _ => i += 1,
            }
        }
    }
}

fn read(path: &Path) -> Option<BlockRows> {
    let f = std::fs::File::open(path).ok()?;
    let mut d = zstd::Decoder::new(f).ok()?;
    BlockRows::read_from(&mut d)
}

/// Writes a block file atomically (a temporary name, then renamed), compressing as it goes.
fn write(dir: &Path, path: &Path, rows: &BlockRows) -> Result<(), Error> {
    std::fs::create_dir_all(dir).map_err(|e| WriteError::Create { path: dir.to_path_buf(), source: e })?;
    crate::io::atomic_write_with(path, |f| {
        let mut z = zstd::Encoder::new(std::io::BufWriter::new(f), 1)?;
        rows.write_to(&mut z)?;
        z.finish()?.into_inner().map_err(|e| e.into_error())
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A spill of one point under `dir` (the store needs one; these blocks do not read it).
    fn one_point_spill(dir: &Path) -> Spill {
        let mut w = crate::pipeline::spill::SpillWriter::create(&dir.join("s.spill"), 1.0, 1 << 16, false).unwrap();
        w.push(&[[0.5, 0.5, 0.5]], &[]).unwrap();
        w.finish().unwrap()
    }

    #[test]
    fn the_cache_stays_within_its_bytes_and_reads_dropped_blocks_back() {
        let dir = tempfile::tempdir().unwrap();
        let spill = one_point_spill(dir.path());
        let one = BlockRows::new(&[[0.0; 3]], vec![0.0; 250], 250).bytes();
        let store = BlockStore::new(spill, dir.path().join("blocks"), 3 * one);
        let computed = std::cell::Cell::new(0);
        let block = |i: i64| {
            store
                .get(
                    [i, 0, 0],
                    || 7,
                    || {
                        computed.set(computed.get() + 1);
                        Ok(BlockRows::new(&[[i as f64; 3]], vec![i as f32; 250], 250))
                    },
                )
                .unwrap()
        };
        for i in 0..10 {
            assert_eq!(block(i).row([i as f64; 3]).unwrap()[0], i as f32);
            assert!(store.cached_bytes() <= 3 * one, "cache holds {} bytes", store.cached_bytes());
        }
        assert_eq!(computed.get(), 10);
        // Block 0 was dropped from memory; it comes back from its file, not from a new encode.
        assert_eq!(block(0).row([0.0; 3]).unwrap()[0], 0.0);
        assert_eq!(computed.get(), 10);
        let st = store.stats();
        assert_eq!((st.encoded, st.read), (10, 1));
    }

    #[test]
    fn a_block_in_use_stays_while_older_ones_go() {
        let dir = tempfile::tempdir().unwrap();
        let spill = one_point_spill(dir.path());
        let one = BlockRows::new(&[[0.0; 3]], vec![0.0; 250], 250).bytes();
        let store = BlockStore::new(spill, dir.path().join("blocks"), 3 * one);
        let block = |i: i64| {
            store.get([i, 0, 0], || 7, || Ok(BlockRows::new(&[[i as f64; 3]], vec![i as f32; 250], 250))).unwrap();
        };
        // Block 0 is used between every new block (as the blocks around a strip are): least
        // recently used goes first, so it is never dropped and never read back.
        for i in 1..10 {
            block(0);
            block(i);
        }
        let st = store.stats();
        assert_eq!((st.encoded, st.read), (10, 0), "{st:?}");
    }

    #[test]
    fn rows_round_trip_through_bytes() {
        let pts = [[1.5, -2.0, 3.25], [1e6 + 0.1, 5e6, -7.0]];
        let r = BlockRows::new(&pts, vec![1.0, 2.0, 3.0, 4.0], 2);
        let mut bytes = Vec::new();
        r.write_to(&mut bytes).unwrap();
        let back = BlockRows::read_from(&mut &bytes[..]).unwrap();
        assert_eq!(back.row(pts[0]), Some(&[1.0f32, 2.0][..]));
        assert_eq!(back.row(pts[1]), Some(&[3.0f32, 4.0][..]));
        // Bit-exact keys: a nearby position is a different point.
        assert_eq!(back.row([1.5, -2.0, 3.2500000001]), None);
        assert!(BlockRows::read_from(&mut &bytes[..20]).is_none());
        assert!(BlockRows::read_from(&mut &bytes[..bytes.len() - 1]).is_none());
        let mut long = bytes.clone();
        long.push(0);
        assert!(BlockRows::read_from(&mut &long[..]).is_none());
        // A block of many points crosses the read buffer's chunks.
        let many: Vec<[f64; 3]> = (0..10_000).map(|i| [i as f64, 0.5, -1.0]).collect();
        let vals: Vec<f32> = (0..30_000).map(|i| i as f32 * 0.25).collect();
        let big = BlockRows::new(&many, vals, 3);
        let mut bytes = Vec::new();
        big.write_to(&mut bytes).unwrap();
        let back = BlockRows::read_from(&mut &bytes[..]).unwrap();
        assert_eq!(back.row(many[9_999]), Some(&[29_997.0 * 0.25, 29_998.0 * 0.25, 29_999.0 * 0.25][..]));
        assert_eq!(back.rows, big.rows);
    }
}
