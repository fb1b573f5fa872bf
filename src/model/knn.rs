//! Neighbour searches (an exact grid kNN, rayon-parallel) and grid subsampling for the encoder.

use rayon::prelude::*;
use std::num::NonZero;
use std::sync::Arc;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rustc_hash::FxHashMap;

/// Exact k-nearest-neighbour search over f32 points in the model frame: a uniform grid of
/// cells (points sorted by cell, occupied cells in a hash map). Queries run in cell order, the
/// queries of a cell against one gather of the 3 × 3 × 3 cells around it; a query that block
/// cannot answer is searched ring by ring around its cell until no unsearched cell can hold a
/// nearer point. Ties are broken by point index, so the result is the brute-force order
/// ([`knn_brute`]). The cell-ordered blocks took `bench_knn` from 922–1,007 to 462 ns a
/// 16-neighbour self-query and from 1,381–1,444 to 777 ns a 32-neighbour lattice query (session 30).
///
/// Replaced kiddo's `ImmutableKdTree::nearest_n` for the queries near the cloud (the tiles'
/// lattice points, the encoder's own points): about 14 µs a 32-neighbour query here, 40 % of the
/// fused query path. Queries beyond the 5 × 5 × 5 cells around them still go to kiddo, which
/// is faster there (BENCHMARKS.md, session 17: one tile of the 1M block 36.5–41.5 → 29.0 s; the
/// model benchmark, whose queries fill the cube around a sphere, 57k → 51k queries/s).
pub struct Knn {
    /// Points in cell order (shared with the coarse grid, whose cells are unions of 2 × 2 × 2
    /// of these: the order sorts by the coarse cell first, so both grids' cells are ranges).
    pts: Arc<Vec<[f32; 3]>>,
    /// Original index of each point of `pts`.
    ids: Arc<Vec<u32>>,
    /// Occupied cell → range of `pts`.
    cells: CellMap,
    /// Cells are anchored here; cell arithmetic is in f64 so that a point's cell and the
    /// search's reach agree to far below a cell (differences of f32 values are exact in f64).
    origin: [f64; 3],
    /// Cell edge and its inverse.
    cell: f64,
    inv: f64,
    /// Bounds of the occupied cells.
    lo: [i32; 3],
    hi: [i32; 3],
    /// kiddo's tree over `pts`, for queries far from every point, built by the first such
    /// query: built with the grid, it ran on one thread while the other core waited, also for
    /// searches that never go that far. Shared with the coarse grid (same points, same order).
    tree: Arc<std::sync::OnceLock<ImmutableKdTree<f32, 3>>>,
    /// The coarser grid for queries far from the points.
    coarse: Coarse,
}

/// Occupied cell → range of a grid's points.
type CellMap = FxHashMap<[i32; 3], (u32, u32)>;

/// A grid's coarser grid: built on first use, or never (a coarse grid's far queries go to
/// its k-d tree).
enum Coarse {
    Never,
    Unbuilt(std::sync::OnceLock<Box<Knn>>),
}

/// How much larger a coarse grid's cells are (2: a coarse cell is 2 × 2 × 2 fine cells, see
/// [`Knn::coarse`]). A lattice query several voxels off the surface
/// (the growth reaches `max_distance_voxels` = 6 from the points) needs rings of the fine grid
/// out to its 32nd neighbour, mostly empty cells: on the 1M block 221k of 9.7M searches ran
/// past 160 cell lookups to the k-d tree and 115k took three or four rings. `bench_knn`'s
/// lattice points 1–6 h off a shell, per query: 4.4–4.6 µs with the fine grid alone, 3.5–3.9 µs
/// with factor 2 after ring 1, 3.9–4.5 µs with 3 and 3.9–6.3 µs with 4 (session 36).
const COARSE_FACTOR: f64 = 2.0;
// `Knn::coarse` takes a coarse cell as 2 × 2 × 2 fine ones.
const _: () = assert!(COARSE_FACTOR == 2.0);

/// The last ring of the fine grid searched before a query goes to the coarse grid (which
/// starts again from its own first ring).
const COARSE_AFTER_RING: i64 = 1;

/// Cells looked up (plus ring columns) before a query goes to the k-d tree: the 5 × 5 × 5
/// cells around the query and a little more.
const FAR_LOOKUPS: usize = 160;

/// Queries per parallel chunk of [`Knn::knn`]'s cell-ordered search (at most).
const SEARCH_CHUNK: usize = 256;

/// Queries per parallel chunk of [`Knn::knn`] at the least (small batches).
const MIN_SEARCH_CHUNK: usize = 16;

/// The `[q, k]` result rows of [`Knn::knn`], written from the parallel search: each query
/// index occurs once in its search order, so no two writes meet.
struct Rows {
    ptr: *mut u32,
    len: usize,
}

// SAFETY: the pointer is only written through `put`, at rows no other thread writes (above),
// while the `Vec` it points into is borrowed mutably by `Knn::knn` and not resized.
#[allow(unsafe_code)]
unsafe impl Sync for Rows {}

impl Rows {
    /// The rows of `out`, which the caller does not touch until the writes are done.
    fn new(out: &mut [u32]) -> Rows {
        Rows { ptr: out.as_mut_ptr(), len: out.len() }
    }

    /// Writes `row` (`k` values) as row `qi`.
    #[inline]
    #[allow(unsafe_code)]
    fn put(&self, qi: usize, row: &[u32]) {
        let k = row.len();
        assert!((qi + 1) * k <= self.len, "result row out of range");
        // SAFETY: in bounds (above); row `qi` is written by this call only (`Rows`).
        unsafe { std::ptr::copy_nonoverlapping(row.as_ptr(), self.ptr.add(qi * k), k) };
    }
}

/// [`Knn::cell_key`] of a query outside the occupied cells.
const FAR_KEY: u64 = u64::MAX;

/// The points of the cells around one cell, as coordinate columns, with the per-query buffers
/// of [`Knn::search_block`].
#[derive(Default)]
struct Block {
    /// The centre cell gathered.
    cell: Option<[i64; 3]>,
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    ids: Vec<u32>,
    d: Vec<f32>,
    keys: Vec<u64>,
    best: Vec<(f32, u32)>,
    /// The last query answered from this block and the squared distance of its k-th
    /// neighbour (see [`Knn::search_block`]).
    last: Option<([f32; 3], f32)>,
}

impl Block {
    /// The points of the occupied cells within `r` cells of `c`.
    fn gather(&mut self, knn: &Knn, c: [i64; 3], r: i64) {
        self.cell = Some(c);
        self.last = None;
        self.xs.clear();
        self.ys.clear();
        self.zs.clear();
        self.ids.clear();
        let (lo, hi) = (knn.lo.map(i64::from), knn.hi.map(i64::from));
        let range = |a: usize| (c[a] - r).max(lo[a])..=(c[a] + r).min(hi[a]);
        for x in range(0) {
            for y in range(1) {
                for z in range(2) {
                    if let Some(&(s, e)) = knn.cells.get(&[x as i32, y as i32, z as i32]) {
                        let (s, e) = (s as usize, e as usize);
                        let cell = &knn.pts[s..e];
                        // One `extend` per column: pushing point by point checked the
                        // capacity of three vectors per point.
                        self.xs.extend(cell.iter().map(|p| p[0]));
                        self.ys.extend(cell.iter().map(|p| p[1]));
                        self.zs.extend(cell.iter().map(|p| p[2]));
                        self.ids.extend_from_slice(&knn.ids[s..e]);
                    }
                }
            }
        }
    }
}

/// Average points per occupied cell the grid aims at. On surface samples a query's 3 × 3 × 3
/// cells then hold about 90 points, so the 32 neighbours of the query path are mostly found in
/// the first ring; at 3.5 per cell most searches needed a second (125 cells). Measured on one
/// 100k-point tile of the 1M block: 3.5 → 34.7 s, 10 → 30.2 s, 20 → 30.3 s (kiddo: 36.5–41.5 s).
const POINTS_PER_CELL: f64 = 10.0;

impl Knn {
    /// Builds the grid.
    pub fn new(points: &[[f32; 3]]) -> Knn {
        let (lo, hi) = if points.is_empty() { ([0.0; 3], [0.0; 3]) } else { bounds(points) };
        let origin = lo.map(f64::from);
        let ext: Vec<f64> = (0..3).map(|a| f64::from(hi[a] - lo[a])).collect();
        let span = ext.iter().copied().fold(0.0, f64::max);
        // A first cell from the volume, then corrected twice by the measured occupancy: a cloud
        // of dimension d (2 for surfaces) holds ∝ cellᵈ points per occupied cell; the exponent is
        // taken as 2 and the second pass absorbs the error.
        let vol: f64 = ext.iter().map(|e| e.max(span * 1e-3).max(1e-12)).product();
        let mut cell = (vol / points.len().max(1) as f64).cbrt().max(span * 1e-6).max(1e-12);
        for _ in 0..2 {
            if points.len() < 2 {
                break;
            }
            let occupied = count_cells(points, origin, cell);
            let per = points.len() as f64 / occupied.max(1) as f64;
            cell *= (POINTS_PER_CELL / per).sqrt().clamp(0.125, 8.0);
        }
        // Cell indices stay far inside i32 (and the hash small) even for a few outliers.
        // A single point or coincident points: any cell works.
        let cell = if span > 0.0 { cell.max(span / 1e6) } else { 1.0 };
        Knn::with_cell(points, origin, cell)
    }

    /// The grid of `points` with cells of edge `cell` anchored at `origin`, its points sorted
    /// by their cell's [`coarse_major`] key, so that the coarse grid's cells are ranges of
    /// the same array.
    fn with_cell(points: &[[f32; 3]], origin: [f64; 3], cell: f64) -> Knn {
        let inv = 1.0 / cell;
        let mut order: Vec<([i32; 3], u32)> =
            points.par_iter().enumerate().map(|(i, p)| (cell_of(p, origin, inv).map(|v| v as i32), i as u32)).collect();
        // Parallel: the keys are distinct (the index is in them), so the order is the same.
        order.par_sort_unstable_by(|a, b| coarse_major(a.0).cmp(&coarse_major(b.0)).then(a.1.cmp(&b.1)));
        let (cells, lo, hi) = runs(order.iter().map(|e| e.0));
        let pts = order.par_iter().map(|&(_, i)| points[i as usize]).collect();
        let ids = order.par_iter().map(|&(_, i)| i).collect();
        Knn {
            pts: Arc::new(pts),
            ids: Arc::new(ids),
            cells,
            origin,
            cell,
            inv,
            lo,
            hi,
            tree: Arc::new(std::sync::OnceLock::new()),
            coarse: Coarse::Unbuilt(std::sync::OnceLock::new()),
        }
    }

    /// The same points on a grid of [`COARSE_FACTOR`] times the cell edge, built by the first
    /// ring search that runs past [`COARSE_AFTER_RING`]; `None` for a grid that is itself coarse.
    /// It shares the points, their ids and the k-d tree: a coarse cell is the 2 × 2 × 2 fine
    /// cells `c` with `c >> 1` equal to it (the coarse inverse edge is half the fine one, so
    /// `(p - origin) · inv / 2` is the fine value halved exactly and its floor is the fine
    /// cell's halved), and the fine order sorts by that first. It held a copy of the points and
    /// ids before (16 bytes a point, and a k-d tree of its own).
    fn coarse(&self) -> Option<&Knn> {
        match &self.coarse {
            Coarse::Never => None,
            Coarse::Unbuilt(c) => Some(c.get_or_init(|| {
                // One thread: it is built inside a parallel search, where a rayon call could run
                // another search's first use of it on this thread, inside its own initialisation.
                let (cells, lo, hi) = runs(self.pts.iter().map(|p| cell_of(p, self.origin, self.inv).map(|v| (v >> 1) as i32)));
                let cell = self.cell * COARSE_FACTOR;
                Box::new(Knn {
                    pts: Arc::clone(&self.pts),
                    ids: Arc::clone(&self.ids),
                    cells,
                    origin: self.origin,
                    cell,
                    inv: 1.0 / cell,
                    lo,
                    hi,
                    tree: Arc::clone(&self.tree),
                    coarse: Coarse::Never,
                })
            })),
        }
    }

    /// kiddo's tree over the points in cell order (its items index `pts`). An empty slice
    /// cannot build a tree; callers never search an empty cloud.
    fn tree(&self) -> &ImmutableKdTree<f32, 3> {
        self.tree.get_or_init(|| {
            let tree = if self.pts.is_empty() {
                ImmutableKdTree::new_from_slice(&[[0.0f32; 3]])
            } else {
                ImmutableKdTree::new_from_slice(&self.pts)
            };
            tree.expect("k-d tree construction from finite points")
        })
    }

    /// The `k` nearest points of each query (nearest first, ties by index), `k` clamped to the
    /// cloud size and padded by repeating the last neighbour when the cloud is smaller.
    /// Row-major `[q, k]`.
    ///
    /// The queries are searched in cell order: the queries of one cell share one gather of the
    /// points of the cells around it ([`Block`]), so the cell lookups are paid once a cell
    /// instead of once a query, and the distances run over contiguous coordinates. A query
    /// whose k-th neighbour the block cannot vouch for (nearer than anything outside it) and
    /// a query outside the occupied cells take the ring search ([`Knn::nearest`]); both give
    /// the brute-force order.
    pub fn knn(&self, queries: &[[f32; 3]], k: usize, out: &mut Vec<u32>) {
        out.clear();
        out.resize(queries.len() * k, 0);
        if self.pts.is_empty() || k == 0 {
            return;
        }
        let kk = k.min(self.pts.len());
        // The block: the 3 × 3 × 3 cells around a query's cell. On surface samples (about
        // POINTS_PER_CELL a cell) it vouches for the 16 nearest of every query and the 32
        // nearest of 94 % of lattice queries (bench_knn); 5 × 5 × 5 cells cost more than the
        // ring searches they save.
        let reach_cells = 1;
        // Parallel: the keys are distinct (the index is in them), so the order is the same.
        let mut order: Vec<(u64, u32)> = queries.par_iter().enumerate().map(|(i, q)| (self.cell_key(q), i as u32)).collect();
        order.par_sort_unstable();
        // Each result goes straight to its query's row. A slab of results in cell order,
        // copied to the rows afterwards, ran the copy on the calling thread (with the ordering:
        // 711 of the 1M block's 22,097 samples, 275 of them with the other core idle; session 31).
        let rows = Rows::new(out);
        let rows = &rows;
        // Smaller chunks for small batches, so that every thread gets some: a tile's growth
        // waves are mostly batches of 64-512 queries (a fifth of its queries on the 1M block),
        // which ran as one or two chunks of 256. The chunks change no result.
        let chunk = (queries.len() / (8 * rayon::current_num_threads())).clamp(MIN_SEARCH_CHUNK, SEARCH_CHUNK);
        order.par_chunks(chunk).for_each_init(
            || (Block::default(), vec![0u32; k]),
            |(b, row), ord| {
                for &(key, qi) in ord {
                    let q = &queries[qi as usize];
                    if key == FAR_KEY || !self.search_block(q, kk, reach_cells, b) {
                        self.nearest(q, kk, &mut b.best);
                    }
                    for (j, &(_, i)) in b.best.iter().enumerate() {
                        row[j] = i;
                    }
                    let last = row[kk - 1];
                    for v in row.iter_mut().skip(kk) {
                        *v = last;
                    }
                    rows.put(qi as usize, row);
                }
            },
        );
    }

    /// The sort key of a query's cell, or [`FAR_KEY`] outside the occupied cells' box (grown by
    /// two cells): 21 bits an axis, enough for the grid's at most 10⁶ cells a side.
    fn cell_key(&self, q: &[f32; 3]) -> u64 {
        let c = cell_of(q, self.origin, self.inv);
        let mut key = 0u64;
        for a in 0..3 {
            let v = c[a] - (i64::from(self.lo[a]) - 2);
            if v < 0 || c[a] > i64::from(self.hi[a]) + 2 {
                return FAR_KEY;
            }
            key = (key << 21) | v as u64;
        }
        key
    }

    /// Distance from `q` to the nearest face of its cell `qc`.
    fn face_distance(&self, q: &[f32; 3], qc: [i64; 3]) -> f64 {
        let u = [0, 1, 2].map(|a| (f64::from(q[a]) - self.origin[a]) * self.inv);
        (0..3).map(|a| (u[a] - qc[a] as f64).min(qc[a] as f64 + 1.0 - u[a])).fold(f64::INFINITY, f64::min).max(0.0) * self.cell
    }

    /// Whether the cells within `r` of `qc` hold every occupied cell.
    fn covers(&self, qc: [i64; 3], r: i64) -> bool {
        (0..3).all(|a| qc[a] - r <= i64::from(self.lo[a]) && qc[a] + r >= i64::from(self.hi[a]))
    }

    /// The `k` nearest of `q` into `b.best` from the points of the cells within
    /// `reach_cells` of `q`'s cell (gathered once per cell); false when that block cannot
    /// vouch for them (fewer than `k` points, or a k-th neighbour as far as the block's edge).
    fn search_block(&self, q: &[f32; 3], k: usize, reach_cells: i64, b: &mut Block) -> bool {
        let qc = cell_of(q, self.origin, self.inv);
        if b.cell != Some(qc) {
            b.gather(self, qc, reach_cells);
        }
        let n = b.xs.len();
        if n < k {
            return false;
        }
        let face = self.face_distance(q, qc);
        // As in `nearest`: every point outside the block is at least this far; only points
        // nearer than that can be vouched for (all of them when the block covers the cloud).
        let reach = (face + reach_cells as f64 * self.cell) * (1.0 - 1e-5);
        let covered = self.covers(qc, reach_cells);
        let limit = if covered { f64::INFINITY } else { reach * reach };
        // (distance bits, index) in one u64: distances are finite and ≥ 0, so the integer order
        // is the (distance, index) order and the selection and sort compare plain integers.
        // Every candidate is written; the end moves past it only if it is near enough.
        let Block { xs, ys, zs, ids, d, keys, .. } = b;
        let (xs, ys, zs, ids) = (&xs[..n], &ys[..n], &zs[..n], &ids[..n]);
        // The buffers only grow (every entry used is written first): no fill per query.
        if d.len() < n {
            d.resize(n, 0.0);
            keys.resize(n, 0);
        }
        let d = &mut d[..n];
        // Columns of one length: the loop vectorises.
        for (((di, &x), &y), &z) in d.iter_mut().zip(xs).zip(ys).zip(zs) {
            *di = (x - q[0]).powi(2) + (y - q[1]).powi(2) + (z - q[2]).powi(2);
        }
        let keep = |bound: f64, keys: &mut [u64]| keep_below(d, ids, f32_above(bound), keys);
        // The previous query of this block had its k nearest within √last of it, so this one
        // has k points within √last + |q - q_last| (the factor covers the f32 rounding of the
        // distances), and the selection and sort below work on the points inside that bound
        // instead of the whole block. When at least k candidates are within both bounds, the k
        // nearest of the block under `limit` are all among them (they are no farther than the
        // k-th of the subset), so the answer is the same; otherwise the block's candidates are
        // taken as before.
        let tight = b.last.map(|(p, d2)| {
            let step = ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2)).sqrt();
            let r = f64::from(d2).sqrt() + f64::from(step);
            (r * r * (1.0 + 1e-4) + 1e-30).min(limit)
        });
        let mut w = match tight {
            Some(t) => keep(t, keys),
            None => 0,
        };
        if w < k {
            w = keep(limit, keys);
        }
        if w < k {
            return false;
        }
        // The k nearest by (distance, index): every point as near as the k-th is among them.
        let keys = &mut b.keys[..w];
        keys.select_nth_unstable(k - 1);
        let keys = &mut keys[..k];
        keys.sort_unstable();
        b.best.clear();
        b.best.extend(keys.iter().map(|&key| (f32::from_bits((key >> 32) as u32), key as u32)));
        b.last = Some((*q, b.best[k - 1].0));
        true
    }

    /// The `k` (≤ the cloud size) nearest points of `q` into `best`: (squared distance, index),
    /// nearest first, ties by index.
    ///
    /// Each ring's points are appended unsorted (those farther than the k-th found so far are
    /// dropped without a branch), then the k nearest are selected and the rest truncated; one
    /// sort at the end. Inserting each candidate into a sorted list spent most of the search on
    /// mispredicted compares and shifts (`perf annotate`: the search was 23 % of a tile).
    fn nearest(&self, q: &[f32; 3], k: usize, best: &mut Vec<(f32, u32)>) {
        best.clear();
        let qc = cell_of(q, self.origin, self.inv);
        let face = self.face_distance(q, qc);
        // Rings nearer than the occupied cells' box are empty: start at the first that meets it.
        let mut r: i64 = (0..3).map(|a| (i64::from(self.lo[a]) - qc[a]).max(qc[a] - i64::from(self.hi[a])).max(0)).max().unwrap_or(0);
        let mut lookups = 0usize;
        // Squared distance of the k-th nearest so far (infinite until k are found): a point
        // farther cannot be among the k (one as far may be, by its index).
        let mut limit = f32::INFINITY;
        loop {
            lookups += 1 + self.scan_ring(q, qc, r, limit, best);
            if best.len() >= k {
                best.select_nth_unstable_by(k - 1, order);
                best.truncate(k);
                limit = best[k - 1].0;
            }
            // Every point outside the searched (2r+1)³ cells is at least this far; the factor
            // covers the f32 rounding of the distances compared with it.
            let reach = (face + r as f64 * self.cell) * (1.0 - 1e-5);
            let done = best.len() == k && f64::from(limit) < reach * reach;
            let covered = self.covers(qc, r);
            if done || covered {
                best.sort_unstable_by(order);
                return;
            }
            // Far from the points each further ring costs more cells: the coarse grid answers
            // (the same order: it holds the same points and ids).
            if r >= COARSE_AFTER_RING
                && let Some(c) = self.coarse()
            {
                c.nearest(q, k, best);
                return;
            }
            // A query far from the cloud (queries uniform in a training cube, a cloud stretched
            // by outliers into a sparse grid) would search ring after ring of empty cells: past
            // the 5 × 5 × 5 cells around it, the k-d tree answers.
            if lookups > FAR_LOOKUPS {
                self.nearest_far(q, k, best);
                return;
            }
            r += 1;
        }
    }

    /// [`Knn::nearest`] for a far query through the k-d tree, in the same order: the tree's
    /// `k + 16` nearest, distances recomputed as [`knn_brute`] does and sorted with ties by
    /// index, are the answer when the last of them is farther than the k-th (every point tied
    /// with the k-th is then among them); otherwise (many equal distances) all points are compared.
    fn nearest_far(&self, q: &[f32; 3], k: usize, best: &mut Vec<(f32, u32)>) {
        best.clear();
        let extra = (k + 16).min(self.pts.len());
        let res = self.tree().query(q).nearest_n::<SquaredEuclidean<f32>>(NonZero::new(extra).expect("k > 0")).execute();
        let mut c: Vec<(f32, u32)> = res.iter().map(|r| (dist2(&self.pts[r.item as usize], q), self.ids[r.item as usize])).collect();
        c.sort_unstable_by(order);
        let complete = extra == self.pts.len() || f64::from(c[extra - 1].0) > f64::from(c[k - 1].0) * (1.0 + 1e-5) + 1e-30;
        if complete {
            best.extend_from_slice(&c[..k]);
            return;
        }
        for (p, &i) in self.pts.iter().zip(self.ids.iter()) {
            push(best, k, (dist2(p, q), i));
        }
    }

    /// Appends the points of the cells at Chebyshev distance exactly `r` from `qc` that are
    /// no farther than `limit` (squared) to `best`, unsorted; returns the cells looked up.
    #[inline]
    fn scan_ring(&self, q: &[f32; 3], qc: [i64; 3], r: i64, limit: f32, best: &mut Vec<(f32, u32)>) -> usize {
        let (lo, hi) = (self.lo.map(i64::from), self.hi.map(i64::from));
        let mut lookups = 0;
        let range = |a: usize| (qc[a] - r).max(lo[a])..=(qc[a] + r).min(hi[a]);
        for x in range(0) {
            let xe = (x - qc[0]).abs() == r;
            for y in range(1) {
                // Counted too: a flat cloud's rings are mostly columns with no cell to look up.
                lookups += 1;
                let ye = xe || (y - qc[1]).abs() == r;
                let mut visit = |z: i64| {
                    lookups += 1;
                    if let Some(&(s, e)) = self.cells.get(&[x as i32, y as i32, z as i32]) {
                        let (s, e) = (s as usize, e as usize);
                        // Every point is written, and the end moves past it only if it is near
                        // enough: no branch on the distance.
                        let mut w = best.len();
                        best.resize(w + (e - s), (0.0, 0));
                        for (p, &id) in self.pts[s..e].iter().zip(&self.ids[s..e]) {
                            let d = dist2(p, q);
                            best[w] = (d, id);
                            w += usize::from(d <= limit);
                        }
                        best.truncate(w);
                    }
                };
                if ye {
                    for z in range(2) {
                        visit(z);
                    }
                } else {
                    // Only the two faces of the ring along z.
                    for z in [qc[2] - r, qc[2] + r] {
                        if z >= lo[2] && z <= hi[2] {
                            visit(z);
                        }
                    }
                }
            }
        }
        lookups
    }
}

/// The smallest f32 not below `b` (≥ 0): for every f32 `d`, `d < f32_above(b)` exactly when
/// `f64::from(d) < b`, so the candidate filter can compare in f32.
fn f32_above(b: f64) -> f32 {
    let c = b as f32;
    if f64::from(c) < b { f32::from_bits(c.to_bits() + 1) } else { c }
}

/// Writes the `(distance bits, index)` keys of the candidates nearer than `bound` to `keys`
/// (in order) and returns how many. Eight comparisons make a mask and only its set bits are
/// written: under the tight bound of [`Knn::search_block`] most candidates fail, and writing
/// every key with a conditional advance cost a store and an add per candidate (14 % of
/// `bench_knn`'s instructions, callgrind).
#[inline(always)]
fn keep_below(d: &[f32], ids: &[u32], bound: f32, keys: &mut [u64]) -> usize {
    let key = |i: usize| (u64::from(d[i].to_bits()) << 32) | u64::from(ids[i]);
    let mut w = 0;
    let full = d.len() / 8 * 8;
    for base in (0..full).step_by(8) {
        let c: &[f32; 8] = d[base..base + 8].try_into().expect("eight distances");
        let mut m = 0u32;
        for (i, &v) in c.iter().enumerate() {
            m |= u32::from(v < bound) << i;
        }
        while m != 0 {
            keys[w] = key(base + m.trailing_zeros() as usize);
            w += 1;
            m &= m - 1;
        }
    }
    for i in full..d.len() {
        keys[w] = key(i);
        w += usize::from(d[i] < bound);
    }
    w
}

/// Nearest first, ties by index: the order of [`knn_brute`] (distances are finite and never
/// -0, so `total_cmp` is the numeric order).
#[inline(always)]
fn order(a: &(f32, u32), b: &(f32, u32)) -> std::cmp::Ordering {
    a.0.total_cmp(&b.0).then(a.1.cmp(&b.1))
}

/// Squared distance, summed as [`knn_brute`] does (same bits, so the same ties).
#[inline(always)]
fn dist2(p: &[f32; 3], q: &[f32; 3]) -> f32 {
    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
}

/// Inserts `c` into the ascending `best` (at most `k` entries), ordered by distance then index.
#[inline(always)]
fn push(best: &mut Vec<(f32, u32)>, k: usize, c: (f32, u32)) {
    let less = |a: &(f32, u32), b: &(f32, u32)| a.0 < b.0 || (a.0 == b.0 && a.1 < b.1);
    if best.len() == k {
        if !less(&c, &best[k - 1]) {
            return;
        }
        best.pop();
    }
    let mut i = best.len();
    while i > 0 && less(&c, &best[i - 1]) {
        i -= 1;
    }
    best.insert(i, c);
}

/// The grid cell of `p` (cells of edge `1 / inv` anchored at `origin`), clamped far inside
/// i64 for queries at any distance.
#[inline]
fn cell_of(p: &[f32; 3], origin: [f64; 3], inv: f64) -> [i64; 3] {
    [0, 1, 2].map(|a| floor_i64(((f64::from(p[a]) - origin[a]) * inv).clamp(-1e9, 1e9)))
}

/// The fine grid's sort key of a cell: its coarse cell (`c >> 1`, floor halving) first, then
/// which of the eight it is, so that each coarse cell's points are one range.
#[inline]
fn coarse_major(c: [i32; 3]) -> ([i32; 3], i32) {
    (c.map(|v| v >> 1), (c[0] & 1) << 2 | (c[1] & 1) << 1 | (c[2] & 1))
}

/// The cell map of points whose cells come in runs (each cell's points consecutive): cell →
/// range, and the bounds of the cells.
fn runs(cells_in_order: impl Iterator<Item = [i32; 3]>) -> (CellMap, [i32; 3], [i32; 3]) {
    let mut cells = CellMap::default();
    let (mut lo, mut hi) = ([i32::MAX; 3], [i32::MIN; 3]);
    let mut cur: Option<([i32; 3], u32)> = None;
    let mut n = 0u32;
    for c in cells_in_order {
        match cur {
            Some((pc, _)) if pc == c => {}
            _ => {
                if let Some((pc, start)) = cur {
                    let prev = cells.insert(pc, (start, n));
                    debug_assert!(prev.is_none(), "a cell's points are not consecutive");
                }
                cur = Some((c, n));
                for a in 0..3 {
                    lo[a] = lo[a].min(c[a]);
                    hi[a] = hi[a].max(c[a]);
                }
            }
        }
        n += 1;
    }
    if let Some((pc, start)) = cur {
        let prev = cells.insert(pc, (start, n));
        debug_assert!(prev.is_none(), "a cell's points are not consecutive");
    }
    (cells, lo, hi)
}

/// `x.floor() as i64` for |x| ≤ 10⁹ (and 0 for NaN, as the cast gives): truncation corrected
/// for negative fractions. The baseline x86-64 target has no rounding instruction, so `floor`
/// was a libm call per axis per query (5 % of `bench_knn`'s instructions, callgrind).
#[inline(always)]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    t - i64::from(x < t as f64)
}

/// Distinct cells of edge `cell` holding `points` (cells anchored at `origin`).
fn count_cells(points: &[[f32; 3]], origin: [f64; 3], cell: f64) -> usize {
    // One set per parallel piece, merged: one set filled on the calling thread ran while the
    // other core waited (with the rest of `Knn::new`: 393 of the 1M block's 22,097 samples,
    // 334 of them alone; session 31). Sets rather than a sorted array of every point's cell
    // (24 bytes a point).
    type Set = rustc_hash::FxHashSet<[i64; 3]>;
    let inv = 1.0 / cell;
    let seen = points.par_chunks(4096).map(|c| c.iter().map(|p| cell_of(p, origin, inv)).collect::<Set>()).reduce(Set::default, |a, b| {
        let (mut big, small) = if a.len() >= b.len() { (a, b) } else { (b, a) };
        big.extend(small);
        big
    });
    seen.len()
}

/// Lowest and highest coordinate per axis of a non-empty cloud.
fn bounds(points: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// Brute-force kNN (the test oracle).
pub fn knn_brute(points: &[[f32; 3]], queries: &[[f32; 3]], k: usize) -> Vec<Vec<(f32, u32)>> {
    queries
        .iter()
        .map(|q| {
            let mut d: Vec<(f32, u32)> = points
                .iter()
                .enumerate()
                .map(|(i, p)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2), i as u32))
                .collect();
            d.sort_by(order);
            d.truncate(k);
            d
        })
        .collect()
}

/// A small deterministic RNG (SplitMix64), so samples depend only on their seed.
#[derive(Debug, Clone)]
pub struct Rng(pub u64);

impl Rng {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform integer in 0..n.
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u = self.f64().max(1e-300);
        let v = self.f64();
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }

    /// Shuffles in place (Fisher-Yates).
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            v.swap(i, self.below(i + 1));
        }
    }
}

/// Mixes a seed with an index (per-sample seeds independent of worker count and restarts).
pub fn mix_seed(seed: u64, index: u64) -> u64 {
    let mut r = Rng(seed ^ index.wrapping_mul(0xD6E8_FEB8_6659_FD93));
    r.next_u64()
}

/// Grid subsampling to exactly `target` points (indices into `points`): one random point per
/// voxel of size `diag / sqrt(target)`; too few voxels are filled up with random other points,
/// too many are thinned at random. This is the quantized sampling of the reference (§1.3) up to
/// its random rotation, which only matters for exact checkpoint parity.
pub fn grid_subsample(points: &[[f32; 3]], target: usize, rng: &mut Rng) -> Vec<u32> {
    subsample_with(points, target, rng, first_of_each_voxel)
}

/// [`grid_subsample`] with the choice of each voxel's point made by `first`: given the points,
/// the shuffled order, the lowest corner and the voxel edge, it marks (by rank in the order) the
/// first point of each voxel.
fn subsample_with(
    points: &[[f32; 3]],
    target: usize,
    rng: &mut Rng,
    first: impl Fn(&[[f32; 3]], &[u32], [f32; 3], f32) -> Vec<bool>,
) -> Vec<u32> {
    let n = points.len();
    let target = target.min(n).max(1.min(n));
    if target == n {
        return (0..n as u32).collect();
    }
    let (lo, hi) = bounds(points);
    let diag = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt().max(1e-12);
    let voxel = diag / (target as f32).sqrt();
    let mut order: Vec<u32> = (0..n as u32).collect();
    rng.shuffle(&mut order);
    let first = first(points, &order, lo, voxel);
    let mut chosen = Vec::with_capacity(target);
    let mut rest = Vec::new();
    for (&i, &f) in order.iter().zip(&first) {
        if f { chosen.push(i) } else { rest.push(i) }
    }
    if chosen.len() > target {
        chosen.truncate(target); // `order` was shuffled, so this is a random choice
    } else {
        let need = target - chosen.len();
        chosen.extend_from_slice(&rest[..need]);
    }
    chosen.sort_unstable();
    chosen
}

/// The voxel of `p` (edge `voxel`, anchored at `lo`).
#[inline]
fn voxel_of(p: &[f32; 3], lo: [f32; 3], voxel: f32) -> [i32; 3] {
    [0, 1, 2].map(|a| ((p[a] - lo[a]) / voxel) as i32)
}

/// The first point of each voxel in shuffled order, marked by rank: (voxel, rank in that order)
/// sorted in parallel, the first of each voxel marked. A hash set filled in shuffled order gave
/// the same choice on one thread, the encoder preparation's longest stretch with the other core
/// idle (`perf record -a` of `bench_encoder`, session 36).
fn first_of_each_voxel(points: &[[f32; 3]], order: &[u32], lo: [f32; 3], voxel: f32) -> Vec<bool> {
    let mut keyed: Vec<([i32; 3], u32)> =
        order.par_iter().enumerate().map(|(r, &i)| (voxel_of(&points[i as usize], lo, voxel), r as u32)).collect();
    keyed.par_sort_unstable();
    let mut first = vec![false; order.len()];
    for (j, &(key, r)) in keyed.iter().enumerate() {
        if j == 0 || keyed[j - 1].0 != key {
            first[r as usize] = true;
        }
    }
    first
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_above_compares_as_f64() {
        let mut rng = Rng(11);
        for _ in 0..20_000 {
            let b = rng.f64() * 10f64.powi(rng.below(12) as i32 - 6);
            let c = f32_above(b);
            // The f32 values around the bound decide; all of them agree.
            for d in [c, f32::from_bits(c.to_bits().saturating_sub(1)), f32::from_bits(c.to_bits() + 1), b as f32] {
                assert_eq!(d < c, f64::from(d) < b, "bound {b:e}, d {d:e}");
            }
        }
        assert_eq!(f32_above(f64::INFINITY), f32::INFINITY);
        assert_eq!(f32_above(0.0), 0.0);
    }

    #[test]
    fn floor_i64_is_floor() {
        let mut rng = Rng(5);
        for _ in 0..20_000 {
            let x = (rng.f64() - 0.5) * 10f64.powi(rng.below(10) as i32);
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
        }
        for x in [0.0, -0.0, -1.0, -0.5, 1.0, 1e9, -1e9, -1e9 + 0.5, f64::NAN] {
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
        }
    }

    /// Lattice-like queries one to six cells off a sphere shell take the coarse grid (it gets
    /// built) and give the brute-force rows, ties included.
    #[test]
    fn far_queries_through_the_coarse_grid_equal_brute_force() {
        let mut rng = Rng(17);
        let shell: Vec<[f32; 3]> = (0..6000)
            .map(|_| {
                let v = [rng.f64() - 0.5, rng.f64() - 0.5, rng.f64() - 0.5];
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-9);
                v.map(|c| (2.0 * c / l) as f32)
            })
            // Repeated points: exact ties.
            .flat_map(|p| [p, p])
            .collect();
        let knn = Knn::new(&shell);
        let cell = knn.cell as f32;
        let queries: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                let v = [rng.f64() - 0.5, rng.f64() - 0.5, rng.f64() - 0.5];
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-9);
                let r = 2.0 + (if i % 2 == 0 { 1.0 } else { -1.0 }) * (1.0 + 5.0 * rng.f64()) * f64::from(cell);
                v.map(|c| (r * c / l) as f32)
            })
            .collect();
        for k in [16usize, 32, 50] {
            let mut got = Vec::new();
            knn.knn(&queries, k, &mut got);
            for (qi, w) in knn_brute(&shell, &queries, k).iter().enumerate() {
                let ids: Vec<u32> = w.iter().map(|e| e.1).collect();
                assert_eq!(&got[qi * k..(qi + 1) * k], &ids[..], "k {k} query {qi}");
            }
        }
        assert!(matches!(&knn.coarse, Coarse::Unbuilt(c) if c.get().is_some()), "the coarse grid was not used");
    }

    /// The parallel grid subsample picks what a hash set filled in shuffled order picked
    /// (the implementation before session 36), on clouds with many points a voxel and with
    /// fewer voxels than the target.
    #[test]
    fn grid_subsample_equals_the_sequential_choice() {
        // The sequential marking: a hash set filled in shuffled order.
        fn sequential(points: &[[f32; 3]], order: &[u32], lo: [f32; 3], voxel: f32) -> Vec<bool> {
            let mut seen = rustc_hash::FxHashSet::default();
            order.iter().map(|&i| seen.insert(voxel_of(&points[i as usize], lo, voxel))).collect()
        }
        let mut rng = Rng(41);
        let cube: Vec<[f32; 3]> = (0..20_000).map(|_| [rng.f64() as f32, rng.f64() as f32, rng.f64() as f32]).collect();
        let plate: Vec<[f32; 3]> = (0..20_000).map(|_| [rng.f64() as f32 * 4.0, rng.f64() as f32, 0.0]).collect();
        for pts in [&cube, &plate] {
            for target in [1usize, 50, 5_000, 19_999] {
                let (mut a, mut b) = (Rng(target as u64), Rng(target as u64));
                assert_eq!(grid_subsample(pts, target, &mut a), subsample_with(pts, target, &mut b, sequential), "target {target}");
                assert_eq!(a.next_u64(), b.next_u64(), "the same draws");
            }
        }
    }

    #[test]
    fn keep_below_keeps_in_order() {
        let mut rng = Rng(2);
        for n in [0usize, 1, 7, 8, 9, 31, 100] {
            let d: Vec<f32> = (0..n).map(|_| rng.f64() as f32).collect();
            let ids: Vec<u32> = (0..n as u32).map(|i| 3 * i).collect();
            let mut keys = vec![0u64; n];
            let w = keep_below(&d, &ids, 0.5, &mut keys);
            let want: Vec<u64> = (0..n).filter(|&i| d[i] < 0.5).map(|i| (u64::from(d[i].to_bits()) << 32) | u64::from(ids[i])).collect();
            assert_eq!(&keys[..w], &want[..]);
        }
    }
}
