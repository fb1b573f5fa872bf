//! Encoder blocks: the learned model's latents computed once per block of a fixed world grid
//! (its edge and context halo set in model units, independent of `--tile`) and shared by every
//! tile that sees the block's points. A point's latent then depends on the point alone, not on
//! which tile asks, so neighbouring tiles evaluate the same field wherever they overlap and the
//! mesh does not depend on the tiling (DESIGN.md §3 "seamless"; the per-tile encoder gave each
//! tile its own crop as context, and tiles disagreed on inside/outside at 10–27 % of seam
//! samples).
//!
//! Blocks are computed on first use by whichever tile needs them and stored in the work
//! directory (one file per block, written atomically, so concurrent array jobs at worst
//! compute one twice). No block is kept in memory once written: each is streamed from its file
//! straight into the asking tile's rows, so a block is never held whole outside its encode (an
//! interior block is ~40 MB, and a tile meets up to eight).

use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::thread::ThreadId;

use rustc_hash::{FxHashMap, FxHashSet};

use super::spill::Spill;
use crate::error::{Error, MeshError, WriteError};

/// A block of the encoder grid.
pub type BlockId = [i64; 3];

/// The encoded points of one block's core, in memory (the tests' blocks; the encoder streams a
/// block's rows into a [`BlockSink`] instead).
#[cfg(test)]
#[derive(Debug, Default)]
pub struct BlockRows {
    positions: Vec<[f64; 3]>,
    /// `[n × width]` rows (the decoder's `W_z·z + b`).
    rows: Vec<f32>,
    width: usize,
    /// Points the encoder read to compute these rows (core plus halo, after thinning).
    context_points: u64,
}

#[cfg(test)]
impl BlockRows {
    /// Rows of `positions` (`[n × width]` row-major).
    pub fn new(positions: &[[f64; 3]], rows: Vec<f32>, width: usize) -> BlockRows {
        BlockRows { positions: positions.to_vec(), rows, width, context_points: 0 }
    }

    /// The same rows, noting that the encoder read `n` points (core plus halo) for them.
    pub fn with_context_points(mut self, n: u64) -> BlockRows {
        self.context_points = n;
        self
    }

    /// Points with a row.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether no point has a row.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Copies the rows of the points in `want` into `out` (what streaming a block's file
    /// gives, for the tests).
    #[cfg(test)]
    fn copy_into(&self, want: &Wanted, out: &mut Fill<'_>) {
        let w = out.width;
        for (i, p) in self.positions.iter().enumerate() {
            if let Some(&slot) = want.slots.get(&bits(*p)) {
                let slot = slot as usize;
                out.values[slot * w..(slot + 1) * w].copy_from_slice(&self.rows[i * w..(i + 1) * w]);
                out.found[slot] = true;
            }
        }
        out.copy_duplicates(want);
    }
}

/// Where an encode writes its block, as it goes: `n`, `width` (u64), `n` position-bit triples,
/// then `n × width` f32 rows, all little-endian. The positions come first and the rows may
/// follow in pieces, so a block encoded in parts ([`super::field`]) never holds all its rows:
/// they were the largest buffer left that grew with the block's points.
pub struct BlockSink<'a> {
    w: &'a mut dyn std::io::Write,
    path: &'a Path,
    /// Points and values per row, once begun.
    n: u64,
    width: u64,
    begun: bool,
    rows_written: u64,
    context_points: u64,
    parts: u64,
    buf: Vec<u8>,
}

impl<'a> BlockSink<'a> {
    /// A sink writing to `w` (the file at `path`, named in errors).
    pub fn new(w: &'a mut dyn std::io::Write, path: &'a Path) -> BlockSink<'a> {
        BlockSink { w, path, n: 0, width: 0, begun: false, rows_written: 0, context_points: 0, parts: 1, buf: Vec::with_capacity(1 << 16) }
    }

    fn io(&self, source: std::io::Error) -> Error {
        WriteError::Io { path: self.path.to_path_buf(), source }.into()
    }

    /// The folder of the block's file: where its encode may spill (see
    /// [`crate::model::engine::Engine::keyed_rows_each`]).
    pub fn dir(&self) -> Option<&Path> {
        self.path.parent()
    }

    fn flush_over(&mut self, bytes: usize) -> Result<(), Error> {
        if self.buf.len() >= bytes {
            let r = self.w.write_all(&self.buf);
            self.buf.clear();
            r.map_err(|e| self.io(e))?;
        }
        Ok(())
    }

    /// Starts the block: its points (rows follow in this order) and values per row.
    pub fn begin(&mut self, positions: &[[f64; 3]], width: usize) -> Result<(), Error> {
        if self.begun {
            return Err(MeshError::Occupancy("encoder block begun twice".into()).into());
        }
        self.begun = true;
        self.n = positions.len() as u64;
        self.width = width as u64;
        self.buf.extend_from_slice(&self.n.to_le_bytes());
        self.buf.extend_from_slice(&self.width.to_le_bytes());
        for p in positions {
            for v in bits(*p) {
                self.buf.extend_from_slice(&v.to_le_bytes());
            }
            self.flush_over(1 << 16)?;
        }
        Ok(())
    }

    /// The next rows (whole rows, in the order of the positions).
    pub fn rows(&mut self, rows: &[f32]) -> Result<(), Error> {
        let w = self.width.max(1) as usize;
        if !self.begun || !rows.len().is_multiple_of(w) || self.rows_written + (rows.len() / w) as u64 > self.n {
            return Err(MeshError::Occupancy(format!(
                "encoder block rows out of order: {} values after {} of {} rows of {}",
                rows.len(),
                self.rows_written,
                self.n,
                self.width
            ))
            .into());
        }
        for v in rows {
            self.buf.extend_from_slice(&v.to_le_bytes());
            self.flush_over(1 << 16)?;
        }
        self.rows_written += (rows.len() / w) as u64;
        Ok(())
    }

    /// Notes that the encoder read `n` more points (core plus halo) for this block.
    pub fn context_points(&mut self, n: u64) {
        self.context_points += n;
    }

    /// Notes that the block was encoded in `n` parts (1 unless said).
    pub fn parts(&mut self, n: u64) {
        self.parts = n;
    }

    /// Writes a block held in memory.
    #[cfg(test)]
    pub fn put(&mut self, r: BlockRows) -> Result<(), Error> {
        self.begin(&r.positions, r.width)?;
        self.rows(&r.rows)?;
        self.context_points(r.context_points);
        Ok(())
    }

    /// Flushes; `(own points, context points, parts)` once every row is written.
    pub fn finish(mut self) -> Result<(u64, u64, u64), Error> {
        if !self.begun || self.rows_written != self.n {
            return Err(MeshError::Occupancy(format!("encoder block incomplete: {} of {} rows", self.rows_written, self.n)).into());
        }
        self.flush_over(0)?;
        Ok((self.n, self.context_points, self.parts))
    }
}

/// The points whose rows a block is asked for: position bits → destination row. Points at a
/// position already wanted (exact duplicates) take the same row.
#[derive(Debug, Default)]
pub struct Wanted {
    slots: FxHashMap<[u64; 3], u32>,
    /// (duplicate's row, first row at its position).
    dups: Vec<(u32, u32)>,
}

impl Wanted {
    /// Asks for the row of the point at `p` into destination row `slot`.
    pub fn push(&mut self, p: [f64; 3], slot: u32) {
        match self.slots.entry(bits(p)) {
            std::collections::hash_map::Entry::Occupied(e) => self.dups.push((slot, *e.get())),
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(slot);
            }
        }
    }

    /// Forgets every point (keeps the allocation).
    pub fn clear(&mut self) {
        self.slots.clear();
        self.dups.clear();
    }
}

/// Destination rows: `[n × width]` values and whether each row was found.
pub struct Fill<'a> {
    /// `[n × width]`, row-major.
    pub values: &'a mut [f32],
    /// Row `i` was filled.
    pub found: &'a mut [bool],
    /// Values per row (the network's).
    pub width: usize,
}

impl Fill<'_> {
    fn copy_duplicates(&mut self, want: &Wanted) {
        let w = self.width;
        for &(d, f) in &want.dups {
            let (d, f) = (d as usize, f as usize);
            if self.found[f] {
                self.values.copy_within(f * w..(f + 1) * w, d * w);
                self.found[d] = true;
            }
        }
    }
}

fn width_error(b: BlockId, have: usize, want: usize) -> Error {
    MeshError::Occupancy(format!("encoder block {b:?} has rows of {have} values, the network takes {want}")).into()
}

/// Streams what [`BlockRows::write_to`] wrote into the rows of the points in `want`, holding
/// only the matches (8 bytes each) and a read buffer, not the block. `None` if the data is short,
/// long or inconsistent; `Some(Err(width))` if its rows do not have `out.width` values. Rows
/// are flagged found only once the whole block has been read and checked.
fn stream_from(r: &mut impl std::io::Read, want: &Wanted, out: &mut Fill<'_>) -> Option<Result<(), usize>> {
    let mut u = [0u8; 8];
    let mut next = |r: &mut dyn std::io::Read| -> Option<u64> {
        r.read_exact(&mut u).ok()?;
        Some(u64::from_le_bytes(u))
    };
    let (n, width) = (next(r)? as usize, next(r)? as usize);
    // A corrupt header must not loop without bound: the rows must then be there.
    if n.checked_mul(width.max(1))? > 1 << 34 {
        return None;
    }
    if width != out.width && n > 0 {
        return Some(Err(width));
    }
    // (row in the block, destination row), in block order.
    let mut hits: Vec<(u32, u32)> = Vec::with_capacity(want.slots.len());
    let mut buf = vec![0u8; 24 * 2730];
    let mut i = 0;
    while i < n {
        let m = (n - i).min(2730);
        r.read_exact(&mut buf[..24 * m]).ok()?;
        for (k, c) in buf[..24 * m].chunks_exact(24).enumerate() {
            let w = |o: usize| u64::from_le_bytes(c[o..o + 8].try_into().expect("8 bytes"));
            if let Some(&slot) = want.slots.get(&[w(0), w(8), w(16)]) {
                hits.push(((i + k) as u32, slot));
            }
        }
        i += m;
    }
    let row_bytes = 4 * width;
    let per_read = (buf.len() / row_bytes.max(1)).max(1);
    if buf.len() < per_read * row_bytes {
        buf.resize(per_read * row_bytes, 0);
    }
    let (mut row, mut h) = (0usize, 0usize);
    while row < n {
        let m = (n - row).min(per_read);
        r.read_exact(&mut buf[..m * row_bytes]).ok()?;
        while h < hits.len() && (hits[h].0 as usize) < row + m {
            let (src, slot) = (hits[h].0 as usize - row, hits[h].1 as usize);
            let bytes = &buf[src * row_bytes..(src + 1) * row_bytes];
            for (v, c) in out.values[slot * width..(slot + 1) * width].iter_mut().zip(bytes.chunks_exact(4)) {
                *v = f32::from_le_bytes(c.try_into().expect("4 bytes"));
            }
            h += 1;
        }
        row += m;
    }
    // Nothing may follow.
    if r.read(&mut u).ok()? != 0 {
        return None;
    }
    for &(_, slot) in &hits {
        out.found[slot as usize] = true;
    }
    out.copy_duplicates(want);
    Some(Ok(()))
}

fn bits(p: [f64; 3]) -> [u64; 3] {
    p.map(f64::to_bits)
}

/// A block's file once it exists (or why it could not be made); threads asking for a block
/// being computed wait on it.
type Slot = Arc<OnceLock<Result<PathBuf, String>>>;

/// The blocks of one work directory: the spill they gather from, their files.
pub struct BlockStore {
    /// The run's point spill.
    pub spill: Spill,
    dir: PathBuf,
    slots: Mutex<FxHashMap<BlockId, Slot>>,
    stats: Mutex<BlockStats>,
    /// One encode at a time, and in the tile stage none while a tile queries its field.
    phase: Phase,
}

/// Who may run: block encodes (one at a time: an encode is parallel inside, its convolutions
/// use every core, and its buffers are the largest of the tile stage, so two at once doubled
/// the peak for no speed) and, in the tile stage, the query phases of tiles (any number at
/// once). An encode waits until no tile is querying, and a tile waits to start querying while
/// an encode runs or waits: the tile stage's peak was one worker's encode beside the other's
/// tile (its latent rows, evaluations and results; 276 MB on five interior tiles of the 10M
/// block, 223 MB with encodes alone, in the same time).
///
/// A thread that queries never waits for an encode (that would be a wait on itself): it
/// entered only after its blocks were encoded, and the one encode it may still need (a block
/// file that cannot be read back) runs beside the other queries.
#[derive(Default)]
struct Phase {
    state: Mutex<PhaseState>,
    changed: Condvar,
}

#[derive(Default)]
struct PhaseState {
    /// Threads in a query phase.
    querying: FxHashSet<ThreadId>,
    encoding: bool,
    encodes_waiting: usize,
}

impl Phase {
    fn lock(&self) -> std::sync::MutexGuard<'_, PhaseState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn wait<'a>(&self, g: std::sync::MutexGuard<'a, PhaseState>) -> std::sync::MutexGuard<'a, PhaseState> {
        self.changed.wait(g).unwrap_or_else(|e| e.into_inner())
    }

    fn begin_queries(&self) {
        let me = std::thread::current().id();
        let mut s = self.lock();
        if s.querying.contains(&me) {
            return;
        }
        while s.encoding || s.encodes_waiting > 0 {
            s = self.wait(s);
        }
        s.querying.insert(me);
    }

    fn end_queries(&self) {
        let me = std::thread::current().id();
        if self.lock().querying.remove(&me) {
            self.changed.notify_all();
        }
    }

    /// Runs `f` as the only encode, once no tile is querying (at once on a querying thread).
    fn encode<T>(&self, f: impl FnOnce() -> T) -> T {
        let me = std::thread::current().id();
        let mut s = self.lock();
        if s.querying.contains(&me) {
            drop(s);
            return f();
        }
        s.encodes_waiting += 1;
        while s.encoding || !s.querying.is_empty() {
            s = self.wait(s);
        }
        s.encodes_waiting -= 1;
        s.encoding = true;
        drop(s);
        // Released on unwind too: a panicking encode must not stop every other thread.
        struct Done<'a>(&'a Phase);
        impl Drop for Done<'_> {
            fn drop(&mut self) {
                self.0.lock().encoding = false;
                self.0.changed.notify_all();
            }
        }
        let _done = Done(self);
        f()
    }
}

/// What the block store did (the run summary's `blocks`).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct BlockStats {
    /// Blocks encoded (and written).
    pub encoded: u64,
    /// Times a block was streamed from its file into a tile.
    pub read: u64,
    /// Thread-seconds spent streaming them.
    pub read_secs: f64,
    /// Seconds spent on the blocks encoded (gathering their points, the encoder, writing the
    /// file; not the wait for the encoder, which takes one block at a time).
    pub encode_secs: f64,
    /// Points the encoded blocks own (one row each).
    pub own_points: u64,
    /// Points the encoder read for them (own plus halo, after thinning): each is in every TTA
    /// round, so a row costs `rounds × context_points / own_points` point-passes.
    pub context_points: u64,
    /// Blocks over `model.block_max_points`, encoded in parts.
    pub divided: u64,
    /// The parts of those blocks.
    pub parts: u64,
}

impl BlockStore {
    /// The store under `dir` (created on first write). No block is kept in memory: each is
    /// written to its file when computed and streamed from it into every tile that asks, the
    /// tile that computed it included. A kept block (~46 MB for an interior block of the 10M
    /// block, with its index) stayed resident while the other worker's tile encoded, and
    /// saved only a read from the page cache (~8 ms; 672 reads took 5.2 s on the 10M block).
    pub fn new(spill: Spill, dir: PathBuf) -> BlockStore {
        BlockStore { spill, dir, slots: Mutex::default(), stats: Mutex::default(), phase: Phase::default() }
    }

    /// Starts this thread's query phase (a tile of the tile stage whose blocks are all
    /// encoded, [`BlockStore::ensure`]): from here until [`BlockStore::end_queries`] no block
    /// is encoded on another thread. Waits while an encode runs or waits. Only the tile stage
    /// uses it (a tile there holds one field at a time; the stitch holds several and encodes
    /// between them).
    pub fn begin_queries(&self) {
        self.phase.begin_queries();
    }

    /// Ends this thread's query phase (nothing if it has none).
    pub fn end_queries(&self) {
        self.phase.end_queries();
    }

    /// Counters so far.
    pub fn stats(&self) -> BlockStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn path(&self, b: BlockId, content: u64) -> PathBuf {
        self.dir.join(format!("block_{}_{}_{}_{content:016x}.rows", b[0], b[1], b[2]))
    }

    /// The file of block `b` (named by `content`, the key of the points it reads), `compute`d
    /// and written first if there is none. Threads asking for a block being computed wait for
    /// it instead of computing it again. A tile ensures all its blocks before it allocates its
    /// own rows, so that its rows and an encode's buffers are not held at once.
    pub fn ensure(
        &self,
        b: BlockId,
        content: impl FnOnce() -> u64,
        compute: impl FnOnce(&mut BlockSink<'_>) -> Result<(), Error>,
    ) -> Result<PathBuf, Error> {
        let slot = self.slots.lock().unwrap_or_else(|e| e.into_inner()).entry(b).or_default().clone();
        slot.get_or_init(|| {
            let path = self.path(b, content());
            if !path.is_file() {
                self.encode(&path, compute).map_err(|e| e.to_string())?;
            }
            Ok(path)
        })
        .clone()
        .map_err(|e| MeshError::Occupancy(format!("encoder block {b:?}: {e}")).into())
    }

    /// Fills the rows of the points in `want` from block `b`, streamed from its file
    /// ([`BlockStore::ensure`]; the block is never held whole). A file that cannot be read is
    /// computed again and rewritten.
    pub fn fill(
        &self,
        b: BlockId,
        content: impl FnOnce() -> u64,
        compute: impl FnOnce(&mut BlockSink<'_>) -> Result<(), Error>,
        want: &Wanted,
        out: &mut Fill<'_>,
    ) -> Result<(), Error> {
        let mut compute = Some(compute);
        let path = self.ensure(b, content, |sink| compute.take().expect("computed once")(sink))?;
        let t = std::time::Instant::now();
        let stream = |out: &mut Fill<'_>| std::fs::File::open(&path).ok().and_then(|mut f| stream_from(&mut f, want, out));
        let mut streamed = stream(out);
        if streamed.is_none() {
            // `ensure` found the file there, so `compute` was not used: the file is unreadable,
            // computed again and streamed from its new copy.
            let fail = |e: String| -> Error { MeshError::Occupancy(format!("encoder block {b:?}: {e}")).into() };
            let compute = compute.take().ok_or_else(|| fail("computed twice".into()))?;
            self.encode(&path, compute).map_err(|e| fail(e.to_string()))?;
            streamed = stream(out);
        }
        match streamed {
            Some(Ok(())) => {
                let mut st = self.stats.lock().unwrap_or_else(|e| e.into_inner());
                st.read += 1;
                st.read_secs += t.elapsed().as_secs_f64();
                Ok(())
            }
            Some(Err(width)) => Err(width_error(b, width, out.width)),
            None => Err(MeshError::Occupancy(format!("encoder block {b:?}: its file {} cannot be read back", path.display())).into()),
        }
    }

    /// Computes block `b` (one encode at a time) into its file, written atomically (a
    /// temporary name, then renamed) as the encode streams its rows. Not compressed: zstd took
    /// 9 % off an interior block of the 10M block (its rows are f32 latents, 42.5 → 38.6 MB)
    /// and its decoding was most of a block read, which every tile does (blocks are streamed).
    fn encode(&self, path: &Path, compute: impl FnOnce(&mut BlockSink<'_>) -> Result<(), Error>) -> Result<(), Error> {
        std::fs::create_dir_all(&self.dir).map_err(|e| WriteError::Create { path: self.dir.clone(), source: e })?;
        let ((own, context, parts), secs) = self.phase.encode(|| -> Result<((u64, u64, u64), f64), Error> {
            let t = std::time::Instant::now();
            let mut failed = None;
            let mut counts = (0, 0, 0);
            let written = crate::io::atomic_write_with(path, |f| {
                let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
                let mut sink = BlockSink::new(&mut w, path);
                match compute(&mut sink).and_then(|()| sink.finish()) {
                    Ok(c) => counts = c,
                    Err(e) => {
                        failed = Some(e);
                        return Err(std::io::Error::other("the block's encode failed"));
                    }
                }
                w.into_inner().map_err(|e| e.into_error())
            });
            if let Some(e) = failed {
                return Err(e);
            }
            written?;
            Ok((counts, t.elapsed().as_secs_f64()))
        })?;
        let mut st = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        st.encoded += 1;
        st.encode_secs += secs;
        st.own_points += own;
        st.context_points += context;
        if parts > 1 {
            st.divided += 1;
            st.parts += parts;
        }
        Ok(())
    }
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

    /// Fills the rows of `points` (width `w`) from block `i` of `store`, computing it as
    /// `compute` says; returns the rows and which were found.
    fn fill_from(
        store: &BlockStore,
        i: i64,
        points: &[[f64; 3]],
        w: usize,
        compute: impl FnOnce(&mut BlockSink<'_>) -> Result<(), Error>,
    ) -> (Vec<f32>, Vec<bool>) {
        let mut want = Wanted::default();
        for (k, p) in points.iter().enumerate() {
            want.push(*p, k as u32);
        }
        let (mut values, mut found) = (vec![f32::NAN; points.len() * w], vec![false; points.len()]);
        store.fill([i, 0, 0], || 7, compute, &want, &mut Fill { values: &mut values, found: &mut found, width: w }).unwrap();
        (values, found)
    }

    #[test]
    fn blocks_are_computed_once_written_and_streamed_back() {
        let dir = tempfile::tempdir().unwrap();
        let spill = one_point_spill(dir.path());
        let store = BlockStore::new(spill, dir.path().join("blocks"));
        let computed = std::cell::Cell::new(0);
        let block = |i: i64| {
            fill_from(&store, i, &[[i as f64; 3]], 250, |s| {
                computed.set(computed.get() + 1);
                s.put(BlockRows::new(&[[i as f64; 3]], vec![i as f32; 250], 250).with_context_points(4))
            })
        };
        for i in 0..10 {
            let (v, found) = block(i);
            assert_eq!((v[0], v[249], found[0]), (i as f32, i as f32, true));
        }
        assert_eq!(computed.get(), 10);
        // Block 0 comes back from its file, not from a new encode.
        assert_eq!(block(0).0[0], 0.0);
        assert_eq!(computed.get(), 10);
        let st = store.stats();
        // Every fill streams, the one after the encode included.
        assert_eq!((st.encoded, st.read), (10, 11));
        // Only encodes count points: one own and four read per block, not the read-backs.
        assert_eq!((st.own_points, st.context_points), (10, 40));
        // A store on the same directory (another process) finds the files.
        std::fs::create_dir(dir.path().join("x")).unwrap();
        let again = BlockStore::new(one_point_spill(&dir.path().join("x")), dir.path().join("blocks"));
        let (v, _) = fill_from(&again, 3, &[[3.0; 3]], 250, |_| panic!("the file is there"));
        assert_eq!(v[0], 3.0);
    }

    #[test]
    fn ensure_writes_the_file_without_reading_it_and_threads_share_one_encode() {
        let dir = tempfile::tempdir().unwrap();
        let spill = one_point_spill(dir.path());
        let store = BlockStore::new(spill, dir.path().join("blocks"));
        let computed = std::sync::atomic::AtomicU32::new(0);
        let compute = |s: &mut BlockSink<'_>| {
            computed.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            std::thread::sleep(std::time::Duration::from_millis(50));
            s.put(BlockRows::new(&[[1.0; 3]], vec![4.0, 5.0], 2))
        };
        std::thread::scope(|s| {
            for _ in 0..4 {
                s.spawn(|| store.ensure([0, 0, 0], || 7, compute).unwrap());
            }
        });
        assert_eq!(computed.load(std::sync::atomic::Ordering::SeqCst), 1);
        assert!(store.ensure([0, 0, 0], || 7, |_| panic!("ensured")).unwrap().is_file());
        assert_eq!((store.stats().encoded, store.stats().read), (1, 0));
        let (v, found) = fill_from(&store, 0, &[[1.0; 3]], 2, |_| panic!("ensured"));
        assert_eq!((v, found), (vec![4.0, 5.0], vec![true]));
        assert_eq!((store.stats().encoded, store.stats().read), (1, 1));
    }

    #[test]
    fn a_streamed_block_gives_the_computed_rows_bits_and_duplicates_share_them() {
        let dir = tempfile::tempdir().unwrap();
        let spill = one_point_spill(dir.path());
        // More points than one read buffer holds, rows of 3 values.
        let pts: Vec<[f64; 3]> = (0..10_000).map(|i| [i as f64 * 0.1, 0.5, -1.0]).collect();
        let vals: Vec<f32> = (0..30_000).map(|i| (i as f32).sin()).collect();
        let store = BlockStore::new(spill, dir.path().join("blocks"));
        // Ask for every third point, one of them twice, and a point the block does not have.
        let mut ask: Vec<[f64; 3]> = pts.iter().step_by(3).copied().collect();
        ask.push(pts[9_999]);
        ask.push(pts[9_999]);
        ask.push([0.1, 0.5, -1.0000000001]);
        let (streamed, found_s) = fill_from(&store, 0, &ask, 3, |s| s.put(BlockRows::new(&pts, vals.clone(), 3)));
        assert_eq!(store.stats().read, 1);
        // The in-memory copy (what a tile gets when its block file turned out unreadable).
        let mut want = Wanted::default();
        for (k, p) in ask.iter().enumerate() {
            want.push(*p, k as u32);
        }
        let (mut computed, mut found_c) = (vec![f32::NAN; ask.len() * 3], vec![false; ask.len()]);
        BlockRows::new(&pts, vals.clone(), 3).copy_into(&want, &mut Fill { values: &mut computed, found: &mut found_c, width: 3 });
        assert_eq!(found_c, found_s);
        assert!(found_s[..ask.len() - 1].iter().all(|&f| f) && !found_s[ask.len() - 1]);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let n = ask.len() - 1;
        assert_eq!(bits(&computed[..3 * n]), bits(&streamed[..3 * n]));
        assert_eq!(streamed[3 * 3_333..3 * 3_334], vals[3 * 9_999..]);
        assert_eq!(streamed[3 * (n - 2)..3 * (n - 1)], streamed[3 * (n - 1)..3 * n]);
    }

    #[test]
    fn an_unreadable_block_file_is_computed_again() {
        let dir = tempfile::tempdir().unwrap();
        let spill = one_point_spill(dir.path());
        let store = BlockStore::new(spill, dir.path().join("blocks"));
        fill_from(&store, 0, &[[1.0; 3]], 2, |s| s.put(BlockRows::new(&[[1.0; 3]], vec![4.0, 5.0], 2)));
        // Another block (counted in `encoded` below).
        fill_from(&store, 1, &[[0.0; 3]], 2, |s| s.put(BlockRows::new(&[[0.0; 3]], vec![0.0; 2], 2)));
        let file = std::fs::read_dir(dir.path().join("blocks"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("block_0_0_0_"))
            .unwrap();
        std::fs::write(&file, b"not a block").unwrap();
        let (v, found) = fill_from(&store, 0, &[[1.0; 3]], 2, |s| s.put(BlockRows::new(&[[1.0; 3]], vec![4.0, 5.0], 2)));
        assert_eq!((v, found), (vec![4.0, 5.0], vec![true]));
        assert_eq!(store.stats().encoded, 3);
        // The rewritten file streams.
        let (v, _) = fill_from(&store, 0, &[[1.0; 3]], 2, |_| panic!("the file was rewritten"));
        assert_eq!(v, vec![4.0, 5.0]);
    }

    #[test]
    fn encodes_wait_for_query_phases_and_a_querying_thread_reencodes_at_once() {
        use std::sync::atomic::{AtomicBool, Ordering::SeqCst};
        use std::sync::mpsc::channel;
        use std::time::Duration;
        let dir = tempfile::tempdir().unwrap();
        let store = BlockStore::new(one_point_spill(dir.path()), dir.path().join("blocks"));
        let rows = |v: f32| BlockRows::new(&[[v as f64; 3]], vec![v, v], 2);
        // Block 0's file, then broken: a querying thread finds it unreadable.
        fill_from(&store, 0, &[[0.0; 3]], 2, |s| s.put(rows(0.0)));
        let file = std::fs::read_dir(dir.path().join("blocks")).unwrap().next().unwrap().unwrap().path();
        let encoded_1 = AtomicBool::new(false);
        std::thread::scope(|s| {
            let (began, began_rx) = channel();
            let (reencoded, reencoded_rx) = channel();
            let (end, end_rx) = channel::<()>();
            let (store, file) = (&store, &file);
            s.spawn(move || {
                store.begin_queries();
                began.send(()).unwrap();
                std::fs::write(file, b"not a block").unwrap();
                let (v, _) = fill_from(store, 0, &[[0.0; 3]], 2, |s| s.put(rows(0.0)));
                reencoded.send(v).unwrap();
                end_rx.recv().unwrap();
                store.end_queries();
            });
            began_rx.recv().unwrap();
            let encoded = &encoded_1;
            let encoder = s.spawn(move || {
                fill_from(store, 1, &[[1.0; 3]], 2, |s| {
                    encoded.store(true, SeqCst);
                    s.put(rows(1.0))
                })
            });
            // The querying thread's own re-encode does not wait (on itself or the encoder).
            let v = reencoded_rx.recv_timeout(Duration::from_secs(20)).expect("the querying thread's re-encode waited");
            assert_eq!(v, vec![0.0, 0.0]);
            std::thread::sleep(Duration::from_millis(100));
            assert!(!encoded_1.load(SeqCst), "a block was encoded during another thread's query phase");
            end.send(()).unwrap();
            assert_eq!(encoder.join().unwrap().0, vec![1.0, 1.0]);
        });
        assert!(encoded_1.load(SeqCst));
        assert_eq!(store.stats().encoded, 3);
        // Without query phases an encode does not wait; ending a phase never begun is nothing.
        store.end_queries();
        assert_eq!(fill_from(&store, 2, &[[2.0; 3]], 2, |s| s.put(rows(2.0))).0, vec![2.0, 2.0]);
    }

    #[test]
    fn rows_in_pieces_are_the_same_file_and_a_failed_encode_leaves_none() {
        let pts = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]];
        let vals = vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let bytes_of = |f: &dyn Fn(&mut BlockSink<'_>) -> Result<(), Error>| {
            let mut bytes = Vec::new();
            let mut sink = BlockSink::new(&mut bytes, Path::new("rows"));
            f(&mut sink).and_then(|()| sink.finish().map(|_| ())).map(|()| bytes)
        };
        let whole = bytes_of(&|s| s.put(BlockRows::new(&pts, vals.clone(), 2))).unwrap();
        let pieces = bytes_of(&|s| {
            s.begin(&pts, 2)?;
            s.rows(&vals[..2])?;
            s.rows(&vals[2..])
        })
        .unwrap();
        assert_eq!(whole, pieces);
        // Missing, extra and partial rows are errors, not files that read back wrong.
        assert!(
            bytes_of(&|s| {
                s.begin(&pts, 2)?;
                s.rows(&vals[..4])
            })
            .is_err()
        );
        assert!(
            bytes_of(&|s| {
                s.begin(&pts, 2)?;
                s.rows(&vals)?;
                s.rows(&vals[..2])
            })
            .is_err()
        );
        assert!(
            bytes_of(&|s| {
                s.begin(&pts, 2)?;
                s.rows(&vals[..3])
            })
            .is_err()
        );
        // An encode that fails writes nothing at the block's path, and the next one does.
        let dir = tempfile::tempdir().unwrap();
        let store = BlockStore::new(one_point_spill(dir.path()), dir.path().join("blocks"));
        let err = store.ensure(
            [0, 0, 0],
            || 7,
            |s| {
                s.begin(&pts, 2)?;
                Err(MeshError::Occupancy("no encoder".into()).into())
            },
        );
        assert!(err.unwrap_err().to_string().contains("no encoder"));
        assert_eq!(std::fs::read_dir(dir.path().join("blocks")).unwrap().count(), 0);
        let store = BlockStore::new(one_point_spill(dir.path()), dir.path().join("blocks"));
        let (v, found) = fill_from(&store, 0, &pts[1..2], 2, |s| s.put(BlockRows::new(&pts, vals.clone(), 2)));
        assert_eq!((v, found), (vec![3.0, 4.0], vec![true]));
    }

    #[test]
    fn rows_round_trip_through_bytes() {
        let pts = [[1.5, -2.0, 3.25], [1e6 + 0.1, 5e6, -7.0]];
        let r = BlockRows::new(&pts, vec![1.0, 2.0, 3.0, 4.0], 2);
        let mut bytes = Vec::new();
        let mut sink = BlockSink::new(&mut bytes, Path::new("rows"));
        sink.put(r).unwrap();
        assert_eq!(sink.finish().unwrap(), (2, 0, 1));
        // Bit-exact keys: a nearby position is a different point.
        let mut want = Wanted::default();
        for (k, p) in [pts[1], pts[0], [1.5, -2.0, 3.2500000001]].iter().enumerate() {
            want.push(*p, k as u32);
        }
        let stream = |bytes: &[u8], width: usize| {
            let (mut values, mut found) = (vec![0f32; 3 * width], vec![false; 3]);
            let r = stream_from(&mut &bytes[..], &want, &mut Fill { values: &mut values, found: &mut found, width });
            r.map(|r| r.map(|()| (values, found)))
        };
        assert_eq!(stream(&bytes, 2), Some(Ok((vec![3.0, 4.0, 1.0, 2.0, 0.0, 0.0], vec![true, true, false]))));
        assert_eq!(stream(&bytes, 3), Some(Err(2)));
        assert!(stream(&bytes[..20], 2).is_none());
        assert!(stream(&bytes[..bytes.len() - 1], 2).is_none());
        let mut long = bytes.clone();
        long.push(0);
        assert!(stream(&long, 2).is_none());
    }
}
