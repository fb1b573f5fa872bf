//! The bin stage's spill: every kept input point, decoded once, grouped into fine cells and
//! appended as zstd-compressed chunks to one file in the work directory, with an in-memory
//! chunk index. Tiles gather their core + halo points from it by positioned reads (no memory
//! map, so no file pages count against the budget). The index is saved beside the spill
//! (`points.spill.idx`) once the spill is complete, so separate `tile` and `stitch` processes
//! reopen it, and each cell carries an order-independent content hash: a tile's key covers
//! exactly the cells it reads, so a changed input invalidates only the tiles it touches.
//!
//! Chunk layout (little endian, then zstd): `n: u32`, `flags: u32` (bit 0: colour), `n × 3 f64`
//! positions, then `n × 3 u16` colours when flagged.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use rustc_hash::FxHashMap;

use crate::error::WriteError;

/// Fine-cell key.
pub type CellKey = [i64; 3];

const INDEX_MAGIC: &[u8; 8] = b"PPSSPIX2";

/// One chunk in the spill file.
#[derive(Debug, Clone, Copy)]
struct Chunk {
    offset: u64,
    len: u32,
    points: u32,
}

/// Points of one fine cell waiting to be flushed.
#[derive(Default)]
struct Pending {
    pos: Vec<[f64; 3]>,
    rgb: Vec<[u16; 3]>,
}

impl Pending {
    /// Heap bytes held.
    fn held(&self) -> usize {
        self.pos.capacity() * 24 + self.rgb.capacity() * 6
    }
}

/// Points gathered for one tile.
#[derive(Debug, Default, Clone)]
pub struct Gathered {
    /// World positions.
    pub positions: Vec<[f64; 3]>,
    /// Colours (empty when the input has none).
    pub rgb: Vec<[u16; 3]>,
}

/// Appends points into fine cells; memory is bounded by `buffer_bytes`.
pub struct SpillWriter {
    path: PathBuf,
    file: std::io::BufWriter<File>,
    offset: u64,
    cell: f64,
    pending: FxHashMap<CellKey, Pending>,
    pending_bytes: usize,
    buffer_bytes: usize,
    chunk_points: usize,
    index: FxHashMap<CellKey, Vec<Chunk>>,
    hashes: FxHashMap<CellKey, CellHash>,
    has_rgb: bool,
    rgb_max: u16,
    points: u64,
    lo: [f64; 3],
    hi: [f64; 3],
    samples: std::collections::BinaryHeap<(u64, [u64; 3])>,
}

/// Order-independent content hash of a cell's points (two wrapping sums of per-point hashes),
/// so neither the input order nor the chunking changes it.
pub type CellHash = (u64, u64);

fn add_point(h: &mut CellHash, p: &[f64; 3], rgb: [u16; 3]) {
    let a = point_hash(p) ^ ((rgb[0] as u64) | (rgb[1] as u64) << 16 | (rgb[2] as u64) << 32).wrapping_mul(0x2545_f491_4f6c_dd1d);
    h.0 = h.0.wrapping_add(a);
    let b = (a ^ (a >> 31)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h.1 = h.1.wrapping_add(b ^ (b >> 29));
}

/// Points kept as the spacing sample.
const SAMPLES: usize = 256;

/// A hash of a position: the sample is the points with the smallest hashes, so it depends on
/// the points alone — not on their order, the binning or the tiling.
fn point_hash(p: &[f64; 3]) -> u64 {
    let mut h = 0x9e37_79b9_7f4a_7c15u64;
    for c in p {
        h = (h ^ c.to_bits()).wrapping_mul(0xff51_afd7_ed55_8ccd);
        h ^= h >> 33;
    }
    h
}

fn io_err(path: &Path, source: std::io::Error) -> WriteError {
    WriteError::Io { path: path.to_path_buf(), source }
}

impl SpillWriter {
    /// Creates (truncates) the spill file. `cell` is the fine-cell edge (world units).
    pub fn create(path: &Path, cell: f64, buffer_bytes: usize, has_rgb: bool) -> Result<SpillWriter, WriteError> {
        let file = File::create(path).map_err(|e| WriteError::Create { path: path.to_path_buf(), source: e })?;
        Ok(SpillWriter {
            path: path.to_path_buf(),
            file: std::io::BufWriter::with_capacity(1 << 20, file),
            offset: 0,
            cell,
            pending: FxHashMap::default(),
            pending_bytes: 0,
            buffer_bytes: buffer_bytes.max(1 << 16),
            chunk_points: 16_384,
            index: FxHashMap::default(),
            hashes: FxHashMap::default(),
            has_rgb,
            rgb_max: 0,
            points: 0,
            lo: [f64::INFINITY; 3],
            hi: [f64::NEG_INFINITY; 3],
            samples: std::collections::BinaryHeap::new(),
        })
    }

    fn point_bytes(&self) -> usize {
        24 + if self.has_rgb { 6 } else { 0 }
    }

    /// Adds points (colours either empty or one per point).
    pub fn push(&mut self, positions: &[[f64; 3]], rgb: &[[u16; 3]]) -> Result<(), WriteError> {
        for (i, p) in positions.iter().enumerate() {
            for a in 0..3 {
                self.lo[a] = self.lo[a].min(p[a]);
                self.hi[a] = self.hi[a].max(p[a]);
            }
            let hsh = point_hash(p);
            if self.samples.len() < SAMPLES || self.samples.peek().is_some_and(|t| hsh < t.0) {
                let bits = p.map(f64::to_bits);
                if !self.samples.iter().any(|t| t.1 == bits) {
                    self.samples.push((hsh, bits));
                    if self.samples.len() > SAMPLES {
                        self.samples.pop();
                    }
                }
            }
            let key = p.map(|v| (v / self.cell).floor() as i64);
            let c = if self.has_rgb { rgb.get(i).copied().unwrap_or([0; 3]) } else { [0; 3] };
            self.rgb_max = self.rgb_max.max(c[0]).max(c[1]).max(c[2]);
            add_point(self.hashes.entry(key).or_default(), p, c);
            let e = self.pending.entry(key).or_default();
            // The buffer is charged what the cells hold (their capacities), not their points:
            // vectors grow by doubling, and counting points let the buffer reach twice its share.
            let before = e.held();
            e.pos.push(*p);
            if self.has_rgb {
                e.rgb.push(c);
            }
            self.pending_bytes += e.held() - before;
            if e.pos.len() >= self.chunk_points {
                self.flush_cell(key)?;
            }
        }
        self.points += positions.len() as u64;
        if self.pending_bytes > self.buffer_bytes {
            // Flush the fullest cells until half the buffer is free: few, large chunks.
            let mut sizes: Vec<(usize, CellKey)> = self.pending.iter().map(|(k, v)| (v.pos.len(), *k)).collect();
            sizes.sort_unstable_by(|a, b| b.cmp(a));
            for (_, k) in sizes {
                if self.pending_bytes <= self.buffer_bytes / 2 {
                    break;
                }
                self.flush_cell(k)?;
            }
        }
        Ok(())
    }

    fn flush_cell(&mut self, key: CellKey) -> Result<(), WriteError> {
        let Some(p) = self.pending.remove(&key) else { return Ok(()) };
        if p.pos.is_empty() {
            return Ok(());
        }
        let mut raw = Vec::with_capacity(8 + p.pos.len() * self.point_bytes());
        raw.extend_from_slice(&(p.pos.len() as u32).to_le_bytes());
        raw.extend_from_slice(&u32::from(self.has_rgb).to_le_bytes());
        for q in &p.pos {
            for c in q {
                raw.extend_from_slice(&c.to_le_bytes());
            }
        }
        for c in &p.rgb {
            for v in c {
                raw.extend_from_slice(&v.to_le_bytes());
            }
        }
        let comp = zstd::bulk::compress(&raw, 1).map_err(|e| io_err(&self.path, e))?;
        self.file.write_all(&comp).map_err(|e| io_err(&self.path, e))?;
        self.index.entry(key).or_default().push(Chunk { offset: self.offset, len: comp.len() as u32, points: p.pos.len() as u32 });
        self.offset += comp.len() as u64;
        self.pending_bytes -= p.held();
        Ok(())
    }

    /// Flushes everything and returns the reader.
    pub fn finish(mut self) -> Result<Spill, WriteError> {
        let mut keys: Vec<CellKey> = self.pending.keys().copied().collect();
        keys.sort_unstable();
        for k in keys {
            self.flush_cell(k)?;
        }
        self.file.flush().map_err(|e| io_err(&self.path, e))?;
        let file = self.file.into_inner().map_err(|e| io_err(&self.path, e.into_error()))?;
        drop(file);
        let file = File::open(&self.path).map_err(|e| io_err(&self.path, e))?;
        Ok(Spill {
            path: self.path,
            file,
            len: self.offset,
            cell: self.cell,
            index: self.index,
            hashes: self.hashes,
            has_rgb: self.has_rgb,
            rgb_max: self.rgb_max,
            points: self.points,
            bounds: (self.lo, self.hi),
            samples: {
                let mut v: Vec<[f64; 3]> = self.samples.into_iter().map(|t| t.1.map(f64::from_bits)).collect();
                v.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])).then(a[2].total_cmp(&b[2])));
                v
            },
        })
    }
}

/// The finished spill.
pub struct Spill {
    path: PathBuf,
    file: File,
    len: u64,
    cell: f64,
    index: FxHashMap<CellKey, Vec<Chunk>>,
    hashes: FxHashMap<CellKey, CellHash>,
    /// Whether points carry colour.
    pub has_rgb: bool,
    /// Largest colour channel value: LAS files store 8-bit colours in 16-bit fields as often as
    /// full 16-bit ones, and this tells which.
    pub rgb_max: u16,
    /// Points stored.
    pub points: u64,
    /// Bounds of the stored points.
    pub bounds: ([f64; 3], [f64; 3]),
    /// Up to 256 points chosen by position hash (the spacing sample), sorted.
    pub samples: Vec<[f64; 3]>,
}

impl Spill {
    /// Non-empty fine cells, sorted.
    pub fn cells(&self) -> Vec<CellKey> {
        let mut k: Vec<CellKey> = self.index.keys().copied().collect();
        k.sort_unstable();
        k
    }

    /// Points of one fine cell, appended to `out` (chunks in file order).
    pub fn read_cell(&self, key: CellKey, out: &mut Gathered) -> std::io::Result<()> {
        use std::os::unix::fs::FileExt;
        let Some(chunks) = self.index.get(&key) else { return Ok(()) };
        let mut comp = Vec::new();
        for c in chunks {
            comp.resize(c.len as usize, 0);
            self.file.read_exact_at(&mut comp, c.offset)?;
            let raw = zstd::bulk::decompress(&comp, 8 + c.points as usize * 30)?;
            let bad = || std::io::Error::new(std::io::ErrorKind::InvalidData, format!("corrupt spill chunk at {}", c.offset));
            if raw.len() < 8 {
                return Err(bad());
            }
            let n = u32::from_le_bytes(raw[0..4].try_into().expect("4 bytes")) as usize;
            let rgb = u32::from_le_bytes(raw[4..8].try_into().expect("4 bytes")) & 1 == 1;
            if n != c.points as usize || raw.len() != 8 + n * (24 + if rgb { 6 } else { 0 }) {
                return Err(bad());
            }
            let f = |o: usize| f64::from_le_bytes(raw[o..o + 8].try_into().expect("8 bytes"));
            for i in 0..n {
                let o = 8 + 24 * i;
                out.positions.push([f(o), f(o + 8), f(o + 16)]);
            }
            if rgb {
                let base = 8 + 24 * n;
                let g = |o: usize| u16::from_le_bytes(raw[o..o + 2].try_into().expect("2 bytes"));
                for i in 0..n {
                    let o = base + 6 * i;
                    out.rgb.push([g(o), g(o + 2), g(o + 4)]);
                }
            }
        }
        Ok(())
    }

    /// All points inside the half-open world box `[lo, hi)`, sorted lexicographically by
    /// position (so a tile's points do not depend on how they were binned).
    pub fn gather(&self, lo: [f64; 3], hi: [f64; 3]) -> std::io::Result<Gathered> {
        use rayon::prelude::*;
        // Cells read and decompressed in parallel (on one thread, the start of every block
        // encode ran while the other core waited: session 36), joined in cell order.
        let inside = |p: &[f64; 3]| (0..3).all(|a| p[a] >= lo[a] && p[a] < hi[a]);
        let cells: Vec<Gathered> = self
            .cells_in(lo, hi)
            .par_iter()
            .map(|&k| {
                let mut cell = Gathered::default();
                self.read_cell(k, &mut cell)?;
                if cell.positions.iter().all(inside) {
                    return Ok(cell);
                }
                let mut out = Gathered::default();
                for (i, p) in cell.positions.iter().enumerate() {
                    if inside(p) {
                        out.positions.push(*p);
                        if let Some(c) = cell.rgb.get(i) {
                            out.rgb.push(*c);
                        }
                    }
                }
                Ok(out)
            })
            .collect::<std::io::Result<_>>()?;
        let n = cells.iter().map(|c| c.positions.len()).sum();
        let cmp = |p: &[f64; 3], q: &[f64; 3]| p[0].total_cmp(&q[0]).then(p[1].total_cmp(&q[1])).then(p[2].total_cmp(&q[2]));
        // Stable sorts: equal positions keep their gathered order (the order the index
        // tie-break of the one-thread sort gave).
        if cells.iter().all(|c| c.rgb.is_empty()) {
            let mut positions = Vec::with_capacity(n);
            for c in cells {
                positions.extend_from_slice(&c.positions);
            }
            positions.par_sort_by(cmp);
            return Ok(Gathered { positions, rgb: Vec::new() });
        }
        let mut both: Vec<([f64; 3], [u16; 3])> = Vec::with_capacity(n);
        for c in cells {
            // Every chunk of a coloured spill has colours; a cell without them gets black
            // rather than shifting the colours of the others.
            let rgb = c.rgb.iter().copied().chain(std::iter::repeat([0; 3]));
            both.extend(c.positions.iter().copied().zip(rgb));
        }
        both.par_sort_by(|a, b| cmp(&a.0, &b.0));
        Ok(Gathered { positions: both.iter().map(|b| b.0).collect(), rgb: both.iter().map(|b| b.1).collect() })
    }

    /// The non-empty fine cells overlapping the world box `[lo, hi)`, sorted: by walking the
    /// box's cells when it has fewer than the index, else by filtering the index (so a small
    /// box costs its own size, whatever the spill holds).
    fn cells_in(&self, lo: [f64; 3], hi: [f64; 3]) -> Vec<CellKey> {
        let clo = lo.map(|v| (v / self.cell).floor() as i64);
        let chi = hi.map(|v| (v / self.cell).floor() as i64);
        let ncells = (0..3).map(|a| (chi[a] - clo[a] + 1).max(0) as u128).product::<u128>();
        if ncells > self.index.len() as u128 {
            let mut k: Vec<CellKey> = self.index.keys().copied().filter(|k| (0..3).all(|a| k[a] >= clo[a] && k[a] <= chi[a])).collect();
            k.sort_unstable();
            k
        } else {
            let mut k = Vec::new();
            for x in clo[0]..=chi[0] {
                for y in clo[1]..=chi[1] {
                    for z in clo[2]..=chi[2] {
                        if self.index.contains_key(&[x, y, z]) {
                            k.push([x, y, z]);
                        }
                    }
                }
            }
            k
        }
    }

    /// FNV-64 over the sorted (cell, content hash) pairs of the non-empty fine cells that
    /// overlap the world box `[lo, hi)`: what a tile gathering that box depends on.
    pub fn content_key(&self, lo: [f64; 3], hi: [f64; 3]) -> u64 {
        let cells: Vec<(CellKey, CellHash)> = self.cells_in(lo, hi).into_iter().filter_map(|k| Some((k, *self.hashes.get(&k)?))).collect();
        let mut bytes = Vec::with_capacity(cells.len() * 40);
        for (k, h) in cells {
            for v in k {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            bytes.extend_from_slice(&h.0.to_le_bytes());
            bytes.extend_from_slice(&h.1.to_le_bytes());
        }
        super::fnv64(&bytes)
    }

    /// Saves the index (atomically) so another process can [`Spill::open`] the spill.
    pub fn save_index(&self, path: &Path) -> Result<(), WriteError> {
        let mut b = Vec::new();
        b.extend_from_slice(INDEX_MAGIC);
        b.extend_from_slice(&self.len.to_le_bytes());
        b.extend_from_slice(&self.cell.to_le_bytes());
        b.push(u8::from(self.has_rgb));
        b.extend_from_slice(&self.rgb_max.to_le_bytes());
        b.extend_from_slice(&self.points.to_le_bytes());
        for v in self.bounds.0.iter().chain(&self.bounds.1) {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&(self.samples.len() as u64).to_le_bytes());
        for s in &self.samples {
            for v in s {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        let keys = self.cells();
        b.extend_from_slice(&(keys.len() as u64).to_le_bytes());
        for k in keys {
            for v in k {
                b.extend_from_slice(&v.to_le_bytes());
            }
            let h = self.hashes.get(&k).copied().unwrap_or_default();
            b.extend_from_slice(&h.0.to_le_bytes());
            b.extend_from_slice(&h.1.to_le_bytes());
            let chunks = &self.index[&k];
            b.extend_from_slice(&(chunks.len() as u64).to_le_bytes());
            for c in chunks {
                b.extend_from_slice(&c.offset.to_le_bytes());
                b.extend_from_slice(&c.len.to_le_bytes());
                b.extend_from_slice(&c.points.to_le_bytes());
            }
        }
        let comp = zstd::bulk::compress(&b, 3).map_err(|e| io_err(path, e))?;
        crate::io::atomic_write(path, &comp)
    }

    /// Reopens a complete spill from its index. `None` when the index is missing, corrupt or
    /// does not match the spill file (a run killed while binning): bin again.
    pub fn open(spill: &Path, index: &Path) -> Option<Spill> {
        let comp = std::fs::read(index).ok()?;
        let raw = zstd::stream::decode_all(comp.as_slice()).ok()?;
        let mut r = crate::io::ByteReader::new(&raw);
        if r.take(8)? != INDEX_MAGIC {
            return None;
        }
        let len = r.u64()?;
        let cell = r.f64()?;
        let has_rgb = r.take(1)?[0] == 1;
        let rgb_max = u16::from_le_bytes(r.take(2)?.try_into().ok()?);
        let points = r.u64()?;
        let mut bv = [0f64; 6];
        for v in &mut bv {
            *v = r.f64()?;
        }
        let ns = r.u64()? as usize;
        let mut samples = Vec::with_capacity(ns.min(1 << 16));
        for _ in 0..ns {
            samples.push([r.f64()?, r.f64()?, r.f64()?]);
        }
        let nc = r.u64()? as usize;
        let mut index_map = FxHashMap::default();
        let mut hashes = FxHashMap::default();
        for _ in 0..nc {
            let k = [r.u64()? as i64, r.u64()? as i64, r.u64()? as i64];
            hashes.insert(k, (r.u64()?, r.u64()?));
            let n = r.u64()? as usize;
            let mut chunks = Vec::with_capacity(n.min(1 << 20));
            for _ in 0..n {
                let offset = r.u64()?;
                let l = r.u32()?;
                let p = r.u32()?;
                chunks.push(Chunk { offset, len: l, points: p });
            }
            index_map.insert(k, chunks);
        }
        if !r.at_end() {
            return None;
        }
        let file = File::open(spill).ok()?;
        if file.metadata().ok()?.len() != len {
            return None;
        }
        Some(Spill {
            path: spill.to_path_buf(),
            file,
            len,
            cell,
            index: index_map,
            hashes,
            has_rgb,
            rgb_max,
            points,
            bounds: ([bv[0], bv[1], bv[2]], [bv[3], bv[4], bv[5]]),
            samples,
        })
    }

    /// The fine-cell edge.
    pub fn cell_size(&self) -> f64 {
        self.cell
    }

    /// The spill's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gather_returns_exactly_the_box() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = SpillWriter::create(&dir.path().join("s"), 0.3, 1 << 16, true).unwrap();
        let mut pts = Vec::new();
        let mut rgb = Vec::new();
        let mut rng = crate::model::knn::Rng(7);
        for i in 0..20_000u32 {
            pts.push([rng.f64() * 2.0, rng.f64() * 2.0 - 1.0, rng.f64()]);
            rgb.push([i as u16, 0, 1]);
        }
        // Repeated positions with other colours: they keep the order they were pushed in.
        for i in 0..2_000 {
            pts.push(pts[i * 7]);
            rgb.push([i as u16, 1, 0]);
        }
        for (c, r) in pts.chunks(777).zip(rgb.chunks(777)) {
            w.push(c, r).unwrap();
        }
        let s = w.finish().unwrap();
        assert_eq!(s.points, 22_000);
        let (lo, hi) = ([0.5, -0.2, 0.1], [1.1, 0.7, 0.9]);
        let g = s.gather(lo, hi).unwrap();
        let mut want: Vec<([f64; 3], [u16; 3])> =
            pts.iter().zip(&rgb).filter(|(p, _)| (0..3).all(|a| p[a] >= lo[a] && p[a] < hi[a])).map(|(p, c)| (*p, *c)).collect();
        want.sort_by(|a, b| a.0[0].total_cmp(&b.0[0]));
        let got: Vec<([f64; 3], [u16; 3])> = g.positions.iter().copied().zip(g.rgb.iter().copied()).collect();
        assert_eq!(got, want);
        // The saved index reopens the same spill; a spill of another length is refused.
        s.save_index(&dir.path().join("s.idx")).unwrap();
        let r = Spill::open(&dir.path().join("s"), &dir.path().join("s.idx")).expect("reopens");
        assert_eq!(r.gather(lo, hi).unwrap().positions, g.positions);
        assert_eq!(r.content_key(lo, hi), s.content_key(lo, hi));
        assert_eq!(r.samples, s.samples);
        std::fs::OpenOptions::new().append(true).open(dir.path().join("s")).unwrap().write_all(b"x").unwrap();
        assert!(Spill::open(&dir.path().join("s"), &dir.path().join("s.idx")).is_none());
    }

    #[test]
    fn content_keys_ignore_order_and_see_only_their_cells() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = crate::model::knn::Rng(9);
        let pts: Vec<[f64; 3]> = (0..5000).map(|_| [rng.f64() * 4.0, rng.f64() * 4.0, rng.f64()]).collect();
        let build = |name: &str, pts: &[[f64; 3]], buffer: usize| {
            let mut w = SpillWriter::create(&dir.path().join(name), 1.0, buffer, false).unwrap();
            for c in pts.chunks(333) {
                w.push(c, &[]).unwrap();
            }
            w.finish().unwrap()
        };
        let a = build("a", &pts, 1 << 16);
        let mut rev = pts.clone();
        rev.reverse();
        let b = build("b", &rev, 1 << 20);
        let (lo, hi) = ([0.0, 0.0, 0.0], [1.5, 1.5, 1.0]);
        assert_eq!(a.content_key(lo, hi), b.content_key(lo, hi), "order and chunking do not matter");
        // Move one point far from the box: the box's key stays, a box around it changes.
        let mut moved = pts.clone();
        let i = moved.iter().position(|p| p[0] > 3.0 && p[1] > 3.0).unwrap();
        moved[i][2] += 0.01;
        let c = build("c", &moved, 1 << 16);
        assert_eq!(a.content_key(lo, hi), c.content_key(lo, hi));
        assert_ne!(a.content_key([3.0, 3.0, 0.0], [4.0, 4.0, 1.0]), c.content_key([3.0, 3.0, 0.0], [4.0, 4.0, 1.0]));
    }
}
