//! One tile: gather core + halo points from the spill, thin them, build the tile's field, grow
//! over the cells that touch the tile's own lattice points (evaluating only those: each lattice
//! point has exactly one owner), and refine the edges whose lower end it owns. The result is a
//! self-contained file: the stitch needs nothing else from the tile.

use std::path::Path;
use std::time::Instant;

use rustc_hash::{FxHashMap, FxHashSet};
use serde::{Deserialize, Serialize};

use super::field::{Capped, TileField};
use super::plan::{Plan, TileId};
use super::spill::{Gathered, Spill};
use crate::error::{Error, MeshError, WriteError};
use crate::mesh::Occupancy;
use crate::mesh::grow::{EdgeKey, EdgeVertex, GrowConfig, GrowRules, GrowStats, GrownField, add, grow_core, refine};
use crate::mesh::tables::{EDGE_CORNERS, corner_offset, edge_axis};

/// Counters of one tile.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct TileStats {
    /// Points gathered (core + halo).
    pub points_seen: u64,
    /// Points after thinning (what the field sees).
    pub points_used: u64,
    /// Owned lattice points evaluated (the stored values).
    pub lattice_evaluations: u64,
    /// Margin points evaluated to steer growth (stored for the stitch unless cut, below).
    pub margin_evaluations: u64,
    /// Of those, points whose neighbourhood reached past the tile's gather box (a sparse part
    /// of the scan): the value is not what the owner computes, so it is not stored.
    #[serde(default)]
    pub margin_cut: u64,
    /// Owned points whose neighbourhood reached past the gather box: values a larger halo would
    /// change (the halo is sized for the median spacing; where a scan is much sparser the mesh
    /// there depends on the tiling).
    #[serde(default)]
    pub core_cut: u64,
    /// How much farther than the gather box the farthest of those neighbourhoods reached (world
    /// units; 0 when none did): the halo would need to be this much larger.
    #[serde(default)]
    pub halo_short: f64,
    /// Of those, answered by the distance cap.
    pub capped: u64,
    /// Evaluations spent refining edges (including probes of a neighbour's end point).
    pub refine_evaluations: u64,
    /// Grown cells.
    pub cells: u64,
    /// Seconds spent.
    pub secs: f64,
}

/// What a tile hands to the stitch.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TileResult {
    /// The tile.
    pub id: TileId,
    /// The manifest's key of the tile this result was computed for (0 = none): a file of an
    /// older plan, input or binary is recognised and recomputed.
    pub key: u64,
    /// Owned lattice values, sorted by point.
    pub values: Vec<([i64; 3], f32)>,
    /// Values this tile computed for its neighbours' points (margin), sorted: used by the
    /// stitch only where the owner itself never evaluated the point, instead of reloading the
    /// owner.
    pub margin_values: Vec<([i64; 3], f32)>,
    /// Grown cells, sorted.
    pub cells: Vec<[i64; 3]>,
    /// Refined edges with an owned lower end, sorted: parameter `t` along the edge, or NaN
    /// where the tile saw no sign change on it (the stitch then interpolates linearly).
    pub edges: Vec<(EdgeKey, f64)>,
    /// Counters.
    pub stats: TileStats,
}

/// A tile's points and field, ready to evaluate.
pub struct LoadedTile<'a> {
    /// How many points were gathered (unthinned). The points themselves are dropped once
    /// thinned: an interior tile of the 10M block gathers ~0.25 M, 6 MB that were held through
    /// its encode and queries for this count.
    pub points_seen: u64,
    /// Thinned points the field sees.
    pub used: Vec<[f64; 3]>,
    /// The capped field.
    pub occ: Capped<'a>,
}

/// Keeps one point per thinning cell (world-anchored grid of edge `s`): the one closest to the
/// cell centre, ties by position. The choice depends only on the points in the cell, so
/// neighbouring tiles agree wherever they both see a whole cell.
///
/// Parallel: (cell, distance, index) sorted, the first of each cell kept, which is the point a
/// pass in index order keeping the strictly nearer one chose (ties: the lower index, the lower
/// position, since gathers are sorted). On one thread, with a hash map, it ran at the start of
/// every block encode and tile while the other core waited (`perf record -a` of the 1M block:
/// the top function in windows a quarter to a half idle, session 36).
pub fn thin(points: &[[f64; 3]], s: f64) -> Vec<[f64; 3]> {
    use rayon::prelude::*;
    if s <= 0.0 || points.len() < 2 {
        return points.to_vec();
    }
    if points.len() > u32::MAX as usize {
        return thin_wide(points, s);
    }
    let (lo, hi) = points
        .par_iter()
        .map(|p| {
            let c = thin_cell(p, s);
            (c, c)
        })
        .reduce(|| ([i64::MAX; 3], [i64::MIN; 3]), |a, b| ([0, 1, 2].map(|i| a.0[i].min(b.0[i])), [0, 1, 2].map(|i| a.1[i].max(b.1[i]))));
    // Cells relative to the lowest, 21 bits an axis, in one u64 (lexicographic order kept):
    // 24 bytes a point sorted instead of 40 (a tile's gather at 10M: ~0.25 M points).
    if (0..3).any(|a| hi[a].saturating_sub(lo[a]) >= 1 << 21) {
        return thin_wide(points, s);
    }
    let keyed: Vec<(u64, u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let k = thin_cell(p, s);
            let packed = (0..3).fold(0u64, |acc, a| (acc << 21) | (k[a] - lo[a]) as u64);
            (packed, thin_distance(p, k, s), i as u32)
        })
        .collect();
    first_of_each_cell(keyed).into_par_iter().map(|i| points[i as usize]).collect()
}

/// The index of each cell's first (cell, distance bits, index) in sorted order, ascending.
fn first_of_each_cell<K: Ord + Copy + Send, I: Ord + Copy + Send>(mut keyed: Vec<(K, u64, I)>) -> Vec<I> {
    use rayon::prelude::*;
    keyed.par_sort_unstable();
    let mut keep: Vec<I> = Vec::new();
    for (j, &(k, _, i)) in keyed.iter().enumerate() {
        if j == 0 || keyed[j - 1].0 != k {
            keep.push(i);
        }
    }
    drop(keyed);
    keep.par_sort_unstable();
    keep
}

/// [`thin`] with full cell keys, for a cloud too wide to pack them.
fn thin_wide(points: &[[f64; 3]], s: f64) -> Vec<[f64; 3]> {
    use rayon::prelude::*;
    let keyed: Vec<([i64; 3], u64, usize)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let k = thin_cell(p, s);
            (k, thin_distance(p, k, s), i)
        })
        .collect();
    first_of_each_cell(keyed).into_par_iter().map(|i| points[i]).collect()
}

/// The thinning cell of `p` (edge `s`, anchored at the world origin).
#[inline]
fn thin_cell(p: &[f64; 3], s: f64) -> [i64; 3] {
    p.map(|v| (v / s).floor() as i64)
}

/// The bits of `p`'s squared distance to the centre of its cell `k`: sums of squares (≥ 0, +0
/// at the least), so the bits sort as the values.
#[inline]
fn thin_distance(p: &[f64; 3], k: [i64; 3], s: f64) -> u64 {
    (0..3).map(|a| (p[a] - (k[a] as f64 + 0.5) * s).powi(2)).sum::<f64>().to_bits()
}

/// A tile's core + halo points from the spill.
pub fn gather(plan: &Plan, spill: &Spill, tile: TileId) -> Result<Gathered, Error> {
    let (lo, hi) = plan.gather_box(tile);
    Ok(spill.gather(lo, hi).map_err(|e| WriteError::Io { path: spill.path().to_path_buf(), source: e })?)
}

/// Gathers, thins and builds the field of a tile.
pub fn load<'a>(plan: &Plan, spill: &Spill, field: &'a dyn TileField, tile: TileId, cache: Option<&Path>) -> Result<LoadedTile<'a>, Error> {
    load_from(plan, field, tile, gather(plan, spill, tile)?, cache)
}

/// Thins gathered points and builds the field (`cache`: see [`TileField::build`]).
pub fn load_from<'a>(
    plan: &Plan,
    field: &'a dyn TileField,
    tile: TileId,
    gathered: Gathered,
    cache: Option<&Path>,
) -> Result<LoadedTile<'a>, Error> {
    let used = thin(&gathered.positions, plan.thin_spacing);
    let points_seen = gathered.positions.len() as u64;
    drop(gathered);
    let inner = field.build(plan, tile, &used, cache)?;
    let occ = Capped::new(inner, &used, plan.max_distance);
    Ok(LoadedTile { points_seen, used, occ })
}

fn owned(core: &([i64; 3], [i64; 3]), p: [i64; 3]) -> bool {
    (0..3).all(|a| p[a] >= core.0[a] && p[a] <= core.1[a])
}

/// Cells with at least one owned corner.
fn touches(core: &([i64; 3], [i64; 3]), c: [i64; 3]) -> bool {
    (0..3).all(|a| c[a] >= core.0[a] - 1 && c[a] <= core.1[a])
}

/// Counts of a tile's points on a coarse grid over its gather box (at most 64 cells a side:
/// 65³ prefix sums, 1.1 MB), as 3-D prefix sums: an O(1) certificate that at least `k` points lie within a radius
/// of a query, so that only the sparse spots need a k-nearest query.
struct Counts {
    origin: [f64; 3],
    inv: f64,
    n: [usize; 3],
    /// `(n + 1)³` prefix sums: points in cells `[0, i) × [0, j) × [0, l)`.
    prefix: Vec<u32>,
}

impl Counts {
    const CELLS: f64 = 64.0;

    fn new(points: &[[f64; 3]], lo: [f64; 3], hi: [f64; 3]) -> Counts {
        let span = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
        let cell = (span / Self::CELLS).max(1e-12);
        let inv = 1.0 / cell;
        let n = [0, 1, 2].map(|a| (((hi[a] - lo[a]) * inv).ceil() as usize).clamp(1, Self::CELLS as usize));
        let mut c = Counts { origin: lo, inv, n, prefix: vec![0; (n[0] + 1) * (n[1] + 1) * (n[2] + 1)] };
        for p in points {
            // Points outside the box (none are gathered there) would break the certificate.
            if !(0..3).all(|a| p[a] >= lo[a] && p[a] < hi[a]) {
                continue;
            }
            let i = [0, 1, 2].map(|a| (((p[a] - lo[a]) * inv) as usize).min(n[a] - 1) + 1);
            let at = c.at(i);
            c.prefix[at] += 1;
        }
        for a in 0..3 {
            let step = [1, n[0] + 1, (n[0] + 1) * (n[1] + 1)][a];
            for idx in 0..c.prefix.len() {
                let coord = idx / step % (n[a] + 1);
                if coord > 0 {
                    c.prefix[idx] += c.prefix[idx - step];
                }
            }
        }
        c
    }

    fn at(&self, i: [usize; 3]) -> usize {
        i[0] + (self.n[0] + 1) * (i[1] + (self.n[1] + 1) * i[2])
    }

    /// Points in the cells `[a, b)`.
    fn count(&self, a: [usize; 3], b: [usize; 3]) -> i64 {
        let mut sum = 0i64;
        for corner in 0..8usize {
            let i = [0, 1, 2].map(|ax| if corner >> ax & 1 == 1 { b[ax] } else { a[ax] });
            // Inclusion-exclusion: a corner with j coordinates from `a` counts (-1)^j.
            let sign = if corner.count_ones() % 2 == 1 { 1 } else { -1 };
            sum += sign * i64::from(self.prefix[self.at(i)]);
        }
        sum
    }

    /// Whether at least `k` points certainly lie within `r` of `q`: those in the whole cells
    /// inside the cube inscribed in that ball (a sufficient test, not a necessary one).
    fn at_least(&self, q: [f64; 3], r: f64, k: usize) -> bool {
        let h = r / 3f64.sqrt() * (1.0 - 1e-9);
        let (mut a, mut b) = ([0usize; 3], [0usize; 3]);
        for ax in 0..3 {
            let lo = ((q[ax] - h - self.origin[ax]) * self.inv).ceil().max(0.0);
            let hi = ((q[ax] + h - self.origin[ax]) * self.inv).floor().min(self.n[ax] as f64);
            if lo.is_nan() || hi.is_nan() || lo >= hi {
                return false;
            }
            (a[ax], b[ax]) = (lo as usize, hi as usize);
        }
        self.count(a, b) >= k as i64
    }
}

/// Runs one tile on its gathered points.
pub fn run_gathered(
    plan: &Plan,
    field: &dyn TileField,
    tile: TileId,
    gathered: Gathered,
    gcfg: &GrowConfig,
    cache: Option<&Path>,
) -> Result<TileResult, Error> {
    let t0 = Instant::now();
    let lattice = plan.lattice;
    // The seeds' cells, from every gathered point (before thinning drops them).
    let mut point_cells: Vec<[i64; 3]> = gathered.positions.iter().map(|p| lattice.cell_of(*p)).collect();
    point_cells.sort_unstable();
    point_cells.dedup();
    point_cells.shrink_to_fit();
    let mut lt = load_from(plan, field, tile, gathered, cache)?;
    let core = plan.core(tile);
    let m = plan.margin_cells;
    let reach = (core.0.map(|v| v - m), core.1.map(|v| v + m));
    let mut g = GrownField::new(lattice, None);
    // Seeds: the cells holding points, dilated by `seed_dilation_cells` (the same rule in
    // every tile and in an untiled run). Dilation finds a surface that passes near points but
    // through none of their cells from this tile's own seeds; by default (0) growth reaches it
    // from a crossed cell, or from a neighbour through a repair wave at the stitch.
    let d = plan.seed_dilation_cells;
    let mut wave = Vec::new();
    for c in point_cells {
        for dx in -d..=d {
            for dy in -d..=d {
                for dz in -d..=d {
                    let n = [c[0] + dx, c[1] + dy, c[2] + dz];
                    if touches(&reach, n) && g.cells.insert(n) {
                        wave.push(n);
                    }
                }
            }
        }
    }
    let mut gs = GrowStats::default();
    {
        let occ = &mut lt.occ;
        let mut world = Vec::new();
        let mut eval = |pts: &[[i64; 3]], out: &mut Vec<f32>| {
            // SIGTERM / Ctrl-C stop a tile between batches (a pre-empted task must not run on
            // past its grace period); the caller turns this into the signal's exit code.
            if crate::signal::pending().is_some() {
                return Err(MeshError::Occupancy("stopped by a signal".into()));
            }
            world.clear();
            world.extend(pts.iter().map(|&p| lattice.world(p)));
            occ.eval_batch(&world, out)
        };
        // The margin steers: its points are evaluated here only to decide which cells grow.
        let rules = GrowRules { may_eval: &|p| owned(&reach, p), may_grow: &|c| touches(&reach, c) };
        grow_core(&mut g, wave, &mut eval, &rules, gcfg, &mut gs)?;
    }
    let capped_lattice = lt.occ.capped;
    // Edges with an owned lower end, of the grown cells.
    let mut keys: FxHashSet<EdgeKey> = FxHashSet::default();
    // Only cells touching the core are this tile's to report; margin cells are the
    // neighbour's (its own growth finds them from its side).
    let cells: Vec<[i64; 3]> = g.cells.sorted().into_iter().filter(|&c| touches(&core, c)).collect();
    for &c in &cells {
        for (e, &(a, _)) in EDGE_CORNERS.iter().enumerate() {
            let lo = add(c, corner_offset(a));
            if owned(&core, lo) {
                keys.insert((lo, edge_axis(e) as u8));
            }
        }
    }
    let mut keys: Vec<EdgeKey> = keys.into_iter().collect();
    keys.sort_unstable();
    // The far end of an edge leaving the core belongs to a neighbour: probe it with this
    // tile's own field (a refinement evaluation; the stored value stays the owner's).
    let far = |k: &EdgeKey| {
        let mut hi = k.0;
        hi[k.1 as usize] += 1;
        hi
    };
    let probes: Vec<[i64; 3]> = keys.iter().map(far).filter(|p| g.value(*p).is_none()).collect();
    let mut probe_vals = Vec::new();
    let world: Vec<[f64; 3]> = probes.iter().map(|&p| lattice.world(p)).collect();
    for chunk in world.chunks(gcfg.batch_queries.max(1)) {
        let mut v = Vec::new();
        lt.occ.eval_batch(chunk, &mut v)?;
        probe_vals.extend(v);
    }
    let probe_of: FxHashMap<[i64; 3], f32> = probes.iter().copied().zip(probe_vals.iter().copied()).collect();
    let mut verts = Vec::new();
    let mut which = Vec::new();
    let mut edges: Vec<(EdgeKey, f64)> = Vec::new();
    for k in &keys {
        let hi = far(k);
        let fa = g.value(k.0).ok_or_else(|| MeshError::Occupancy(format!("owned corner {:?} of a grown cell was not evaluated", k.0)))?;
        let fb = match g.value(hi) {
            Some(v) => v,
            None => probe_of[&hi],
        };
        if (fa < 0.0) != (fb < 0.0) {
            which.push(edges.len());
            verts.push(EdgeVertex { a: lattice.world(k.0), b: lattice.world(hi), fa, fb });
            edges.push((*k, 0.0));
        } else if g.value(hi).is_none() {
            // Only edges whose crossing the stitch might see (values from two owners) need
            // the "no crossing here" mark.
            edges.push((*k, f64::NAN));
        }
    }
    let ts = refine(&verts, gcfg.refine_iterations, &mut lt.occ, gcfg.batch_queries, &mut gs)?;
    for (i, t) in which.into_iter().zip(ts) {
        edges[i].1 = t;
    }
    // Values whose neighbourhood the gather box cuts: margin ones are not stored (the owner's
    // value is the field there, evaluated at the stitch if the owner has none); owned ones are
    // counted. Only points the coarse counts cannot vouch for (k points certainly within the
    // room) take a k-nearest query: the sparse spots.
    let (glo, ghi) = plan.gather_box(tile);
    let room = |w: [f64; 3]| (0..3).map(|a| (w[a] - glo[a]).min(ghi[a] - w[a])).fold(f64::INFINITY, f64::min);
    let k = field.neighbours();
    let counts = Counts::new(&lt.used, glo, ghi);
    let corner_of_grown = |p: [i64; 3]| {
        (0..8u8).any(|k| {
            let o = corner_offset(k);
            g.cells.contains([p[0] - o[0], p[1] - o[1], p[2] - o[2]])
        })
    };
    let mut cut: FxHashSet<[i64; 3]> = FxHashSet::default();
    let (mut core_cut, mut halo_short) = (0u64, 0f64);
    for (p, _) in g.field.iter() {
        if !corner_of_grown(p) {
            continue;
        }
        let w = lattice.world(p);
        let r = room(w);
        if counts.at_least(w, r, k) {
            continue;
        }
        let short = lt.occ.reach(w, k) - r;
        if short > 0.0 {
            if owned(&core, p) {
                core_cut += 1;
                halo_short = halo_short.max(short);
            } else {
                cut.insert(p);
            }
        }
    }
    // The last evaluation: the field (the tile's latent rows, tens of MB) goes before the
    // results are assembled.
    let (points_seen, points_used) = (lt.points_seen, lt.used.len() as u64);
    drop(lt);
    // The stored values: each evaluated point that is a corner of a grown cell, once, split into
    // owned points and margin, sorted. Taken from the field rather than from every grown cell's
    // eight corners, which pushed each point up to eight times before the dedup (32 MB of
    // values for an interior tile of the 10M block, held beside the other worker's encode).
    // An owned point's cells all touch the core, so "a corner of a cell touching the core" is
    // "a corner of a grown cell" for it.
    type Values = Vec<([i64; 3], f32)>;
    let (mut values, mut margin_values): (Values, Values) =
        g.field.iter().filter(|&(p, _)| corner_of_grown(p)).partition(|&(p, _)| owned(&core, p));
    values.sort_unstable_by_key(|a| a.0);
    let margin_evaluations = margin_values.len() as u64;
    margin_values.retain(|e| !cut.contains(&e.0));
    let margin_cut = margin_evaluations - margin_values.len() as u64;
    margin_values.sort_unstable_by_key(|a| a.0);
    let stats = TileStats {
        points_seen,
        points_used,
        lattice_evaluations: values.len() as u64,
        margin_evaluations,
        margin_cut,
        core_cut,
        halo_short,
        capped: capped_lattice,
        refine_evaluations: gs.refine_evaluations + probes.len() as u64,
        cells: cells.len() as u64,
        secs: t0.elapsed().as_secs_f64(),
    };
    Ok(TileResult { id: tile, key: 0, values, margin_values, cells, edges, stats })
}

const MAGIC: &[u8; 8] = b"PPSTILE3";

impl TileResult {
    /// Serialises (zstd) to bytes: the tile file of the work directory.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::new();
        for v in self.id {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&self.key.to_le_bytes());
        let stats = serde_json::to_vec(&self.stats).expect("stats serialise");
        b.extend_from_slice(&(stats.len() as u64).to_le_bytes());
        b.extend_from_slice(&stats);
        b.extend_from_slice(&(self.values.len() as u64).to_le_bytes());
        for (p, v) in &self.values {
            for c in p {
                b.extend_from_slice(&c.to_le_bytes());
            }
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&(self.margin_values.len() as u64).to_le_bytes());
        for (p, v) in &self.margin_values {
            for c in p {
                b.extend_from_slice(&c.to_le_bytes());
            }
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&(self.cells.len() as u64).to_le_bytes());
        for c in &self.cells {
            for v in c {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b.extend_from_slice(&(self.edges.len() as u64).to_le_bytes());
        for ((p, a), t) in &self.edges {
            for c in p {
                b.extend_from_slice(&c.to_le_bytes());
            }
            b.push(*a);
            b.extend_from_slice(&t.to_le_bytes());
        }
        let mut out = MAGIC.to_vec();
        out.extend(zstd::bulk::compress(&b, 3).expect("in-memory zstd"));
        out
    }

    /// Parses a tile file; `None` when it is not one (truncated, foreign, corrupt).
    pub fn from_bytes(bytes: &[u8]) -> Option<TileResult> {
        let body = bytes.strip_prefix(MAGIC.as_slice())?;
        let raw = zstd::stream::decode_all(body).ok()?;
        let mut r = crate::io::ByteReader::new(&raw);
        let id = [r.i64()?, r.i64()?, r.i64()?];
        let key = r.u64()?;
        let sl = r.u64()? as usize;
        let stats: TileStats = serde_json::from_slice(r.take(sl)?).ok()?;
        let n = r.u64()? as usize;
        let mut values = Vec::with_capacity(n.min(raw.len() / 28));
        for _ in 0..n {
            values.push(([r.i64()?, r.i64()?, r.i64()?], f32::from_le_bytes(r.take(4)?.try_into().ok()?)));
        }
        let n = r.u64()? as usize;
        let mut margin_values = Vec::with_capacity(n.min(raw.len() / 28));
        for _ in 0..n {
            margin_values.push(([r.i64()?, r.i64()?, r.i64()?], f32::from_le_bytes(r.take(4)?.try_into().ok()?)));
        }
        let n = r.u64()? as usize;
        let mut cells = Vec::with_capacity(n.min(raw.len() / 24));
        for _ in 0..n {
            cells.push([r.i64()?, r.i64()?, r.i64()?]);
        }
        let n = r.u64()? as usize;
        let mut edges = Vec::with_capacity(n.min(raw.len() / 33));
        for _ in 0..n {
            let p = [r.i64()?, r.i64()?, r.i64()?];
            let a = r.take(1)?[0];
            edges.push(((p, a), f64::from_le_bytes(r.take(8)?.try_into().ok()?)));
        }
        r.at_end().then_some(TileResult { id, key, values, margin_values, cells, edges, stats })
    }

    /// Writes the tile file atomically (temporary file, fsync, rename): a killed run leaves
    /// either the whole file or none.
    pub fn write(&self, path: &Path) -> Result<(), WriteError> {
        crate::io::atomic_write(path, &self.to_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tile_file_round_trips_and_rejects_truncation() {
        let r = TileResult {
            id: [1, -2, 3],
            key: 0xdead_beef,
            values: vec![([1, 2, 3], -0.5), ([1, 2, 4], 0.25)],
            margin_values: vec![([9, 2, 3], 1.5)],
            cells: vec![[0, 0, 0], [5, 6, 7]],
            edges: vec![(([1, 2, 3], 2), 0.4)],
            stats: TileStats { points_seen: 9, ..Default::default() },
        };
        let b = r.to_bytes();
        assert_eq!(TileResult::from_bytes(&b), Some(r));
        assert_eq!(TileResult::from_bytes(&b[..b.len() - 3]), None);
    }

    /// A stand-in whose value depends on the k nearest points, as the network's does:
    /// `f(x) = d_k(x) − r` over the tile's points.
    struct KthBalls {
        k: usize,
        r: f64,
    }

    struct KthField {
        near: super::super::field::Nearest,
        k: usize,
        r: f64,
    }

    impl Occupancy for KthField {
        fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
            out.clear();
            out.extend(points.iter().map(|p| (self.near.kth_distance(*p, self.k) - self.r) as f32));
            Ok(())
        }
    }

    impl TileField for KthBalls {
        fn build<'a>(&'a self, _: &Plan, _: TileId, points: &[[f64; 3]], _: Option<&Path>) -> Result<Box<dyn Occupancy + 'a>, Error> {
            Ok(Box::new(KthField { near: super::super::field::Nearest::new(points), k: self.k, r: self.r }))
        }
        fn describe(&self) -> String {
            format!("kth(k={}, r={})", self.k, self.r)
        }
        fn neighbours(&self) -> usize {
            self.k
        }
    }

    /// Runs tiles (0,0,0) and (1,0,0) on `points` (given relative to the point where their
    /// cores meet) and returns them.
    fn two_tiles(points: impl Fn([f64; 3]) -> Vec<[f64; 3]>) -> (Plan, TileResult, TileResult) {
        let plan = Plan::new(([0.0; 3], [2.0, 1.0, 1.0]), 0.01, &super::super::plan::test_params(1.0, 8));
        let (lo, hi) = plan.core_box([0, 0, 0]);
        let seam = [hi[0], 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])];
        let pts = points(seam);
        let field = KthBalls { k: 8, r: 0.5 * plan.h() };
        let run = |t: TileId| {
            let (glo, ghi) = plan.gather_box(t);
            let positions = pts.iter().copied().filter(|p| (0..3).all(|a| p[a] >= glo[a] && p[a] < ghi[a])).collect();
            run_gathered(&plan, &field, t, Gathered { positions, rgb: Vec::new() }, &GrowConfig::default(), None).unwrap()
        };
        let (a, b) = (run([0, 0, 0]), run([1, 0, 0]));
        (plan, a, b)
    }

    /// Margin values of `a` at points `b` owns, compared with `b`'s: (compared, differing).
    fn compare(a: &TileResult, b: &TileResult) -> (usize, usize) {
        let mut n = (0, 0);
        for (p, v) in &a.margin_values {
            if let Ok(i) = b.values.binary_search_by_key(p, |e| e.0) {
                n.0 += 1;
                n.1 += usize::from(b.values[i].1 != *v);
            }
        }
        n
    }

    #[test]
    fn margin_values_with_cut_neighbourhoods_are_not_stored() {
        // A dense patch across the seam: every neighbourhood fits both gather boxes, so the
        // margin values are the owner's, bit for bit.
        let (_, a, b) = two_tiles(|c| {
            let mut v = Vec::new();
            for i in -30..=30 {
                for j in -30..=30 {
                    v.push([c[0] + 0.01 * i as f64 + 0.003, c[1] + 0.01 * j as f64, c[2]]);
                }
            }
            v
        });
        let (n, bad) = compare(&a, &b);
        assert!(n > 100, "{n} margin values compared");
        assert_eq!(bad, 0);
        assert_eq!((a.stats.margin_cut, a.stats.core_cut, b.stats.core_cut), (0, 0, 0));
        // A sparse row across the seam, 10 cells apart: the 8 nearest points of a lattice point
        // by the seam span ±1.6 along it, past both gather boxes (halo about 0.5). The margin
        // values tile (0,0,0) computes there see only its side of the row; they are dropped,
        // and the owner counts its own cut values.
        let (plan, a, b) = two_tiles(|c| (-4..=4).map(|i| [c[0] + 0.01 + 0.4 * i as f64, c[1], c[2]]).collect());
        assert!(plan.halo < 0.6, "halo {}", plan.halo);
        assert!(a.stats.margin_cut > 0, "{:?}", a.stats);
        assert!(b.stats.core_cut > 0 && b.stats.halo_short > 0.5, "{:?}", b.stats);
        assert_eq!(compare(&a, &b).1, 0, "stored margin values differ from the owner's");
        assert_eq!(a.margin_values.len() as u64, a.stats.margin_evaluations - a.stats.margin_cut);
    }

    #[test]
    fn coarse_counts_only_vouch_for_balls_holding_k_points() {
        // Deterministic pseudo-random points: a dense cluster and a sparse spread.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut pts: Vec<[f64; 3]> = (0..3000).map(|_| [0.3 + 0.1 * next(), 0.3 + 0.1 * next(), 0.5]).collect();
        pts.extend((0..300).map(|_| [next(), next(), next()]));
        let c = Counts::new(&pts, [0.0; 3], [1.0; 3]);
        let (mut vouched, mut tried) = (0, 0);
        for _ in 0..2000 {
            let q = [next(), next(), next()];
            let r = 0.3 * next();
            for k in [1, 32, 500] {
                tried += 1;
                if c.at_least(q, r, k) {
                    vouched += 1;
                    let within = pts.iter().filter(|p| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>() <= r * r).count();
                    assert!(within >= k, "q {q:?} r {r} k {k}: {within} within");
                }
            }
        }
        // It must vouch often enough to spare the k-nearest queries on dense data.
        assert!(vouched > tried / 10, "{vouched} of {tried}");
        // Near the dense cluster with a room of a few cells, 32 points are vouched for.
        assert!(c.at_least([0.35, 0.35, 0.5], 0.2, 32));
        assert!(!c.at_least([0.9, 0.9, 0.1], 0.01, 32));
    }

    /// The parallel thinning keeps what one pass in index order keeping the strictly nearer
    /// point of each cell keeps (the implementation before session 36), ties included.
    #[test]
    fn thinning_equals_the_sequential_choice() {
        fn reference(points: &[[f64; 3]], s: f64) -> Vec<[f64; 3]> {
            let mut best: FxHashMap<[i64; 3], (f64, usize)> = FxHashMap::default();
            for (i, p) in points.iter().enumerate() {
                let k = p.map(|v| (v / s).floor() as i64);
                let d: f64 = (0..3).map(|a| (p[a] - (k[a] as f64 + 0.5) * s).powi(2)).sum();
                let e = best.entry(k).or_insert((d, i));
                if d < e.0 {
                    *e = (d, i);
                }
            }
            let mut keep: Vec<usize> = best.values().map(|v| v.1).collect();
            keep.sort_unstable();
            keep.into_iter().map(|i| points[i]).collect()
        }
        let mut rng = crate::model::knn::Rng(21);
        let mut pts: Vec<[f64; 3]> = (0..30_000).map(|_| [rng.f64() * 3.0 - 1.0, rng.f64() * 2.0, rng.f64() * 0.5]).collect();
        // Exact ties: repeated points, and points mirrored about their cell centre.
        for i in 0..3_000 {
            pts.push(pts[i]);
            let p = pts[i];
            pts.push(p.map(|v| (2.0 * ((v / 0.25).floor() + 0.5) * 0.25) - v));
        }
        for s in [0.01, 0.25, 1.0] {
            assert_eq!(thin(&pts, s), reference(&pts, s), "spacing {s}");
            assert_eq!(thin_wide(&pts, s), reference(&pts, s), "spacing {s}, full keys");
        }
        // A cloud wider than 2²¹ cells takes the full keys.
        pts.push([1e7, 0.0, 0.0]);
        assert_eq!(thin(&pts, 0.25), reference(&pts, 0.25));
    }

    #[test]
    fn thinning_keeps_one_point_per_cell() {
        let pts: Vec<[f64; 3]> = (0..100).map(|i| [i as f64 * 0.01, 0.0, 0.0]).collect();
        let t = thin(&pts, 0.1);
        assert_eq!(t.len(), 10);
    }
}
