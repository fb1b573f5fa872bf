//! Region growing over the lattice, marching cubes on complete cells, edge refinement, cleanup.
//!
//! Growth keeps the closure invariant of DESIGN.md §3: whenever a lattice edge of a grown cell
//! changes sign, all four cells around that edge are grown (all 8 corners evaluated) too. Marching
//! cubes runs exactly on the grown cells, whose faces are cut by the face rule of
//! [`super::tables`], so every mesh edge is shared by two triangles: closed by construction.
//! Every lattice point is evaluated at most once (the field is the cache), in sorted batches.

use rustc_hash::FxHashMap;

use super::grid::{CellSet, SparseField};
use super::smooth::LatticeSmoothing;
use super::tables::{EDGE_CORNERS, cases, corner_offset, edge_axis};
use super::topology::{TunnelStats, close_tunnels, remove_membrane_cavities};
use super::{Lattice, Occupancy, TriMesh};
use crate::error::MeshError;

/// Value of lattice points outside the domain: outside, never evaluated.
pub const OUTSIDE: f32 = 1.0;

/// Refined vertices stay within `[EDGE_EPS, 1 - EDGE_EPS]` of their edge.
pub const EDGE_EPS: f64 = 1e-3;

/// Settings of one reconstruction.
#[derive(Debug, Clone)]
pub struct GrowConfig {
    /// Refinement evaluations per edge vertex (0 = linear interpolation).
    pub refine_iterations: u32,
    /// Components with fewer faces are removed.
    pub min_component_faces: u32,
    /// Points per occupancy batch.
    pub batch_queries: usize,
    /// Cap on lattice evaluations (runaway growth fails instead of stalling).
    pub max_evaluations: u64,
    /// Inclusive lattice-point range that may be evaluated; points outside are [`OUTSIDE`].
    pub domain: Option<([i64; 3], [i64; 3])>,
    /// Standard deviation, in lattice steps, of the Gaussian low-pass applied to the lattice
    /// values ([`super::smooth`]); 0 = the raw field. With a low-pass, vertices are placed by
    /// linear interpolation only: refinement would need the whole stencil at every off-lattice
    /// point, so `refine_iterations` is ignored.
    pub smooth_sigma_voxels: f64,
    /// Tunnels that the field's level set `tunnel_logit` closes are closed by a membrane
    /// ([`super::topology`]); 0 = off. With it on, vertices are placed by linear interpolation
    /// only (the membrane's values are not the field's), so `refine_iterations` is ignored.
    pub tunnel_logit: f32,
}

impl Default for GrowConfig {
    fn default() -> Self {
        GrowConfig {
            refine_iterations: 3,
            min_component_faces: 7,
            batch_queries: 16384,
            max_evaluations: 2_000_000_000,
            domain: None,
            smooth_sigma_voxels: 0.0,
            tunnel_logit: 0.0,
        }
    }
}

/// Counters of one reconstruction.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct GrowStats {
    /// Lattice points evaluated (each exactly once).
    pub lattice_evaluations: u64,
    /// Evaluations spent refining vertices.
    pub refine_evaluations: u64,
    /// Raw field evaluations behind a low-pass's lattice values (each point once; 0 without
    /// one): with a low-pass these, not `lattice_evaluations`, are the network's lattice work.
    pub smoothing_evaluations: u64,
    /// Cells grown.
    pub cells: u64,
    /// Growth waves.
    pub waves: u64,
    /// Components removed as too small.
    pub removed_components: u64,
    /// Faces removed with them.
    pub removed_faces: u64,
    /// What tunnel closing did ([`super::topology`]).
    pub tunnels: TunnelStats,
}

fn in_domain(d: &Option<([i64; 3], [i64; 3])>, p: [i64; 3]) -> bool {
    match d {
        None => true,
        Some((lo, hi)) => (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]),
    }
}

/// `a + b` on lattice indices.
pub(crate) fn add(a: [i64; 3], b: [i64; 3]) -> [i64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// Evaluates lattice points in sorted batches through `occ` and stores them.
pub(crate) fn evaluate_with(
    points: &mut Vec<[i64; 3]>,
    eval: &mut LatticeEval<'_>,
    field: &mut SparseField,
    batch: usize,
) -> Result<u64, MeshError> {
    points.sort_unstable();
    points.dedup();
    let mut vals = Vec::new();
    for chunk in points.chunks(batch.max(1)) {
        eval(chunk, &mut vals)?;
        if vals.len() != chunk.len() {
            return Err(MeshError::Occupancy(format!("returned {} values for {} points", vals.len(), chunk.len())));
        }
        for (p, v) in chunk.iter().zip(&vals) {
            field.set(*p, *v);
        }
    }
    Ok(points.len() as u64)
}

/// Evaluates a batch of lattice points (values appended to the cleared output).
pub type LatticeEval<'a> = dyn FnMut(&[[i64; 3]], &mut Vec<f32>) -> Result<(), MeshError> + 'a;

/// Which lattice points a growth may evaluate and which cells it may grow. The unrestricted
/// growth of one object allows everything; a tile evaluates only the points it owns and grows
/// only the cells that touch them (DESIGN.md §2).
pub struct GrowRules<'a> {
    /// Unknown points that may be evaluated now.
    pub may_eval: &'a dyn Fn([i64; 3]) -> bool,
    /// Cells that may be grown.
    pub may_grow: &'a dyn Fn([i64; 3]) -> bool,
}

/// The grown field: values plus the set of complete cells.
pub struct GrownField {
    /// Lattice.
    pub lattice: Lattice,
    /// Values.
    pub field: SparseField,
    /// Complete cells.
    pub cells: CellSet,
    /// Domain.
    pub domain: Option<([i64; 3], [i64; 3])>,
    /// Lattice points that tunnel closing turned inside ([`super::topology`]), sorted.
    pub membrane: Vec<[i64; 3]>,
}

impl GrownField {
    /// An empty field.
    pub fn new(lattice: Lattice, domain: Option<([i64; 3], [i64; 3])>) -> GrownField {
        GrownField { lattice, field: SparseField::default(), cells: CellSet::default(), domain, membrane: Vec::new() }
    }

    /// Value at a lattice point (outside the domain: [`OUTSIDE`]).
    pub fn value(&self, p: [i64; 3]) -> Option<f32> {
        if !in_domain(&self.domain, p) {
            return Some(OUTSIDE);
        }
        self.field.get(p)
    }
}

/// Grows `g` from the cells of `wave` (already inserted in `g.cells`) until no known sign
/// change leads to a new cell: each wave evaluates the allowed unknown corners of its cells in
/// one sorted batch, then every edge whose two ends are known and differ in sign adds the four
/// cells around it. Edges with an unknown end are left for whoever owns that end.
pub fn grow_core(
    g: &mut GrownField,
    mut wave: Vec<[i64; 3]>,
    eval: &mut LatticeEval<'_>,
    rules: &GrowRules<'_>,
    cfg: &GrowConfig,
    stats: &mut GrowStats,
) -> Result<(), MeshError> {
    let mut pending = Vec::new();
    while !wave.is_empty() {
        stats.waves += 1;
        wave.sort_unstable();
        pending.clear();
        for &c in &wave {
            for k in 0..8u8 {
                let p = add(c, corner_offset(k));
                if in_domain(&g.domain, p) && g.field.get(p).is_none() && (rules.may_eval)(p) {
                    pending.push(p);
                }
            }
        }
        if stats.lattice_evaluations + pending.len() as u64 > cfg.max_evaluations {
            return Err(MeshError::EvaluationCap { cap: cfg.max_evaluations });
        }
        stats.lattice_evaluations += evaluate_with(&mut pending, eval, &mut g.field, cfg.batch_queries)?;
        let mut next = Vec::new();
        for &c in &wave {
            let v: [Option<bool>; 8] = std::array::from_fn(|k| g.value(add(c, corner_offset(k as u8))).map(|f| f < 0.0));
            for (e, &(a, b)) in EDGE_CORNERS.iter().enumerate() {
                match (v[a as usize], v[b as usize]) {
                    (Some(x), Some(y)) if x != y => {}
                    _ => continue,
                }
                for n in cells_around_edge(add(c, corner_offset(a)), edge_axis(e)) {
                    if (rules.may_grow)(n) && g.cells.insert(n) {
                        next.push(n);
                    }
                }
            }
        }
        wave = next;
    }
    stats.cells = g.cells.len() as u64;
    Ok(())
}

/// The four cells around the lattice edge from `lo` along `axis`: the only cells that use it.
pub fn cells_around_edge(lo: [i64; 3], axis: usize) -> [[i64; 3]; 4] {
    let (u, w) = ((axis + 1) % 3, (axis + 2) % 3);
    [(-1, -1), (-1, 0), (0, -1), (0, 0)].map(|(du, dw)| {
        let mut n = lo;
        n[u] += du;
        n[w] += dw;
        n
    })
}

/// Grows from the cells containing `seeds` (world points) until the closure invariant holds.
pub fn grow(
    lattice: Lattice,
    seeds: &[[f64; 3]],
    occ: &mut dyn Occupancy,
    cfg: &GrowConfig,
    stats: &mut GrowStats,
) -> Result<GrownField, MeshError> {
    let mut g = GrownField::new(lattice, cfg.domain);
    let mut wave: Vec<[i64; 3]> = Vec::new();
    for s in seeds {
        let c = lattice.cell_of(*s);
        if g.cells.insert(c) {
            wave.push(c);
        }
    }
    let mut world = Vec::new();
    let mut eval = |pts: &[[i64; 3]], out: &mut Vec<f32>| {
        world.clear();
        world.extend(pts.iter().map(|&p| lattice.world(p)));
        occ.eval_batch(&world, out)
    };
    let rules = GrowRules { may_eval: &|_| true, may_grow: &|_| true };
    match LatticeSmoothing::new(cfg.smooth_sigma_voxels, cfg.domain) {
        None => grow_core(&mut g, wave, &mut eval, &rules, cfg, stats)?,
        Some(mut s) => {
            let batch = cfg.batch_queries;
            let mut smoothed = |pts: &[[i64; 3]], out: &mut Vec<f32>| s.eval(pts, &mut eval, batch, out);
            grow_core(&mut g, wave, &mut smoothed, &rules, cfg, stats)?;
            stats.smoothing_evaluations = s.raw_evaluations();
        }
    }
    stats.tunnels = close_tunnels(&mut g, cfg.tunnel_logit);
    stats.cells = g.cells.len() as u64;
    Ok(g)
}

/// One edge vertex to refine: the bracket along its lattice edge.
#[derive(Debug, Clone, Copy)]
pub struct EdgeVertex {
    /// World position of the edge's lower end.
    pub a: [f64; 3],
    /// World position of the upper end.
    pub b: [f64; 3],
    /// Field at `a`.
    pub fa: f32,
    /// Field at `b`.
    pub fb: f32,
}

/// A lattice edge: its lower end and its axis (0 = x).
pub type EdgeKey = ([i64; 3], u8);

/// The point at parameter `t` from `a` to `b`.
pub fn lerp(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

/// The regula-falsi estimate on a bracket; an exact zero at an end is the root itself.
#[inline]
fn falsi(t0: f64, f0: f64, t1: f64, f1: f64) -> f64 {
    if f0 == 0.0 {
        return t0;
    }
    if f1 == 0.0 {
        return t1;
    }
    let t = t0 - f0 * (t1 - t0) / (f1 - f0);
    if t.is_finite() && t > t0.min(t1) && t < t0.max(t1) { t } else { 0.5 * (t0 + t1) }
}

/// Refines edge vertices with Illinois regula falsi on the field; returns parameters `t`.
/// Each vertex's result depends only on its own bracket and the field, not on the batch.
pub fn refine(
    verts: &[EdgeVertex],
    iterations: u32,
    occ: &mut dyn Occupancy,
    batch: usize,
    stats: &mut GrowStats,
) -> Result<Vec<f64>, MeshError> {
    // Bracket per vertex: (t0, f0) on the side of corner a, (t1, f1) on the side of corner b.
    let mut br: Vec<(f64, f64, f64, f64, i8)> = verts.iter().map(|v| (0.0, v.fa as f64, 1.0, v.fb as f64, 0)).collect();
    let mut pts = Vec::new();
    let mut vals = Vec::new();
    let mut ts = Vec::new();
    for _ in 0..iterations {
        for start in (0..verts.len()).step_by(batch.max(1)) {
            let end = (start + batch.max(1)).min(verts.len());
            pts.clear();
            ts.clear();
            let mut idx = Vec::with_capacity(end - start);
            for i in start..end {
                let (t0, f0, t1, f1, _) = br[i];
                if f0 == 0.0 || f1 == 0.0 {
                    continue; // an exact root was hit: nothing left to refine
                }
                let t = falsi(t0, f0, t1, f1);
                ts.push(t);
                idx.push(i);
                pts.push(lerp(verts[i].a, verts[i].b, t));
            }
            occ.eval_batch(&pts, &mut vals)?;
            if vals.len() != pts.len() {
                return Err(MeshError::Occupancy(format!("returned {} values for {} points", vals.len(), pts.len())));
            }
            stats.refine_evaluations += pts.len() as u64;
            for (k, &i) in idx.iter().enumerate() {
                let (t, f) = (ts[k], vals[k] as f64);
                let f = if f.is_nan() { 1.0 } else { f };
                let b = &mut br[i];
                let inside_a = b.1 < 0.0;
                if (f < 0.0) == inside_a {
                    b.0 = t;
                    b.1 = f;
                    if b.4 == -1 {
                        b.3 *= 0.5; // Illinois: the far end stuck twice, halve its weight.
                    }
                    b.4 = -1;
                } else {
                    b.2 = t;
                    b.3 = f;
                    if b.4 == 1 {
                        b.1 *= 0.5;
                    }
                    b.4 = 1;
                }
            }
        }
    }
    Ok(br.iter().map(|&(t0, f0, t1, f1, _)| falsi(t0, f0, t1, f1).clamp(EDGE_EPS, 1.0 - EDGE_EPS)).collect())
}

/// Moves each loop centre onto the surface along the loop normal, inside its cell: a bracket
/// of half a voxel each way (clipped to the cell), refined like edge vertices. Without
/// refinement, or without a sign change in the bracket, the centroid stays.
fn refine_centres(
    centres: &[(usize, [f64; 3], [f64; 3])],
    _polys: &Loops,
    cells: &[[i64; 3]],
    g: &GrownField,
    occ: &mut dyn Occupancy,
    cfg: &GrowConfig,
    stats: &mut GrowStats,
) -> Result<Vec<[f64; 3]>, MeshError> {
    let mut out: Vec<[f64; 3]> = centres.iter().map(|c| c.1).collect();
    if cfg.refine_iterations == 0 || centres.is_empty() {
        return Ok(out);
    }
    let h = g.lattice.h;
    let mut ends = Vec::with_capacity(centres.len() * 2);
    let mut segs = Vec::with_capacity(centres.len());
    for &(pi, c, n) in centres {
        let lo = g.lattice.world(cells[pi]);
        let margin = EDGE_EPS * h;
        // Largest step along ±n that keeps the point inside the cell (minus a margin).
        let mut r = 0.5 * h;
        for a in 0..3 {
            if n[a].abs() > 1e-12 {
                let room_pos = ((lo[a] + h - margin) - c[a]) / n[a].abs();
                let room_neg = (c[a] - (lo[a] + margin)) / n[a].abs();
                r = r.min(room_pos.max(0.0)).min(room_neg.max(0.0));
            }
        }
        let a = [c[0] - r * n[0], c[1] - r * n[1], c[2] - r * n[2]];
        let b = [c[0] + r * n[0], c[1] + r * n[1], c[2] + r * n[2]];
        ends.push(a);
        ends.push(b);
        segs.push((a, b, r));
    }
    let mut vals = Vec::new();
    let mut fvals = Vec::with_capacity(ends.len());
    for chunk in ends.chunks(cfg.batch_queries.max(1)) {
        occ.eval_batch(chunk, &mut vals)?;
        if vals.len() != chunk.len() {
            return Err(MeshError::Occupancy(format!("returned {} values for {} points", vals.len(), chunk.len())));
        }
        fvals.extend_from_slice(&vals);
    }
    stats.refine_evaluations += ends.len() as u64;
    let mut todo = Vec::new();
    let mut which = Vec::new();
    for (k, &(a, b, r)) in segs.iter().enumerate() {
        let (fa, fb) = (fvals[2 * k], fvals[2 * k + 1]);
        if r > 0.0 && fa < 0.0 && fb >= 0.0 {
            todo.push(EdgeVertex { a, b, fa, fb });
            which.push(k);
        }
    }
    let iters = cfg.refine_iterations.saturating_sub(1).max(1);
    let ts = refine(&todo, iters, occ, cfg.batch_queries, stats)?;
    for ((k, v), t) in which.into_iter().zip(&todo).zip(ts) {
        out[k] = lerp(v.a, v.b, t);
    }
    Ok(out)
}

/// Triangles of one polygon given its centre (when it has one).
fn poly_tris(poly: &[u32], centre: Option<[f64; 3]>, pos: &[[f64; 3]]) -> Vec<[[f64; 3]; 3]> {
    let p = |i: u32| pos[i as usize];
    match centre {
        None => (1..poly.len() - 1).map(|i| [p(poly[0]), p(poly[i]), p(poly[i + 1])]).collect(),
        Some(c) => (0..poly.len()).map(|i| [c, p(poly[i]), p(poly[(i + 1) % poly.len()])]).collect(),
    }
}

fn accept_centres(
    centres: &[(usize, [f64; 3], [f64; 3])],
    moved: Vec<[f64; 3]>,
    polys: &Loops,
    cells: &[[i64; 3]],
    pos: &[[f64; 3]],
) -> Vec<[f64; 3]> {
    let mut out: Vec<[f64; 3]> = centres.iter().map(|c| c.1).collect();
    let centre_of: FxHashMap<usize, usize> = centres.iter().enumerate().map(|(k, c)| (c.0, k)).collect();
    // Polygons of one cell are consecutive (cells are visited in order).
    let mut start = 0;
    while start < polys.len() {
        let mut end = start + 1;
        while end < polys.len() && cells[end] == cells[start] {
            end += 1;
        }
        for pi in start..end {
            let Some(&k) = centre_of.get(&pi) else { continue };
            if moved[k] == out[k] {
                continue;
            }
            let fan = poly_tris(&polys[pi], Some(moved[k]), pos);
            let mut ok = true;
            // The fan against itself (non-neighbouring triangles) and against the cell's others.
            for a in 0..fan.len() {
                for b in a + 2..fan.len() {
                    if (a == 0 && b == fan.len() - 1) || !ok {
                        continue;
                    }
                    ok &= !super::validate::triangles_cross(&fan[a], &fan[b]);
                }
            }
            for pj in start..end {
                if pj == pi || !ok {
                    continue;
                }
                let other = poly_tris(&polys[pj], centre_of.get(&pj).map(|&kj| out[kj]), pos);
                ok &= !fan.iter().any(|t| other.iter().any(|o| super::validate::triangles_cross(t, o)));
            }
            if ok {
                out[k] = moved[k];
            }
        }
        start = end;
    }
    out
}

/// Polygon loops as one flat list of vertex ids with offsets (a `Vec` per loop costs three
/// times the memory, and a big stitch holds tens of millions of loops).
#[derive(Debug, Clone, Default)]
pub struct Loops {
    ids: Vec<u32>,
    start: Vec<u32>,
}

impl Loops {
    /// Number of loops.
    pub fn len(&self) -> usize {
        self.start.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.start.is_empty()
    }

    /// Appends a loop.
    pub fn push(&mut self, ids: &[u32]) {
        self.start.push(self.ids.len() as u32);
        self.ids.extend_from_slice(ids);
    }

    /// The loops in order.
    pub fn iter(&self) -> impl Iterator<Item = &[u32]> + '_ {
        (0..self.len()).map(|i| &self[i])
    }
}

impl std::ops::Index<usize> for Loops {
    type Output = [u32];
    fn index(&self, i: usize) -> &[u32] {
        let a = self.start[i] as usize;
        let b = self.start.get(i + 1).map_or(self.ids.len(), |&e| e as usize);
        &self.ids[a..b]
    }
}

/// The marching-cubes polygons of a grown field before vertex placement.
pub struct Polygons {
    /// The lattice edge of each vertex (one vertex per cut edge, in first-use order); the edge's
    /// end points and values come from the field ([`Polygons::vertex`]), not stored twice.
    pub keys: Vec<EdgeKey>,
    /// Outward-oriented loops of vertex ids.
    pub polys: Loops,
    /// The cell of each loop (empty unless asked for: only centre refinement needs it).
    pub cells: Vec<[i64; 3]>,
}

impl Polygons {
    /// Vertices.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Vertex `i`: its edge's end points and field values.
    pub fn vertex(&self, g: &GrownField, i: usize) -> EdgeVertex {
        let (lo, axis) = self.keys[i];
        let mut hi = lo;
        hi[axis as usize] += 1;
        // Both ends are corners of a complete cell, so both are known.
        EdgeVertex { a: g.lattice.world(lo), b: g.lattice.world(hi), fa: g.value(lo).unwrap_or(0.0), fb: g.value(hi).unwrap_or(0.0) }
    }

    /// All vertices.
    pub fn vertices(&self, g: &GrownField) -> Vec<EdgeVertex> {
        (0..self.len()).map(|i| self.vertex(g, i)).collect()
    }
}

/// Marching cubes over the grown cells (sorted order, so the result is deterministic).
/// `with_cells` records each loop's cell (needed to refine loop centres).
pub fn polygonise(g: &GrownField, with_cells: bool) -> Result<Polygons, MeshError> {
    let table = cases();
    let mut edge_ids: FxHashMap<EdgeKey, u32> = FxHashMap::default();
    let mut out = Polygons { keys: Vec::new(), polys: Loops::default(), cells: Vec::new() };
    let mut ids: Vec<u32> = Vec::with_capacity(12);
    for c in g.cells.sorted() {
        let mut f = [0f32; 8];
        let mut case = 0usize;
        for k in 0..8u8 {
            let p = add(c, corner_offset(k));
            let v = g.value(p).ok_or_else(|| {
                MeshError::Occupancy(format!("closure violated: lattice point {p:?} of grown cell {c:?} was never evaluated"))
            })?;
            f[k as usize] = v;
            if v < 0.0 {
                case |= 1 << k;
            }
        }
        if case == 0 || case == 255 {
            continue;
        }
        for lp in &table[case].loops {
            ids.clear();
            for &e in lp {
                let (a, _) = EDGE_CORNERS[e as usize];
                let lo = add(c, corner_offset(a));
                let key = (lo, edge_axis(e as usize) as u8);
                let id = *edge_ids.entry(key).or_insert_with(|| {
                    out.keys.push(key);
                    (out.keys.len() - 1) as u32
                });
                ids.push(id);
            }
            out.polys.push(&ids);
            if with_cells {
                out.cells.push(c);
            }
        }
    }
    Ok(out)
}

/// Marching cubes over the grown cells, refinement, and removal of small components.
pub fn extract(g: &GrownField, occ: &mut dyn Occupancy, cfg: &GrowConfig, stats: &mut GrowStats) -> Result<TriMesh, MeshError> {
    // A low-pass's values exist on the lattice only: refining edge vertices and loop centres
    // would need its whole stencil at every off-lattice point, so both are skipped with one.
    // A tunnel membrane's values are not the field's either.
    let off = cfg.smooth_sigma_voxels > 0.0 || cfg.tunnel_logit > 0.0;
    let cfg = &GrowConfig { refine_iterations: if off { 0 } else { cfg.refine_iterations }, ..cfg.clone() };
    let p = polygonise(g, true)?;
    let ts = refine(&p.vertices(g), cfg.refine_iterations, occ, cfg.batch_queries, stats)?;
    let mesh = assemble(g, p, &ts, Some(occ), cfg, stats)?;
    Ok(remove_membrane_cavities(mesh, g, &mut stats.tunnels))
}

/// Places the vertices at their edge parameters `ts`, adds loop centres (moved onto the surface
/// with `centre_field` when given, else left at the loop centroid), triangulates and removes
/// small components.
pub fn assemble(
    g: &GrownField,
    p: Polygons,
    ts: &[f64],
    centre_field: Option<&mut dyn Occupancy>,
    cfg: &GrowConfig,
    stats: &mut GrowStats,
) -> Result<TriMesh, MeshError> {
    let mut positions: Vec<[f64; 3]> = (0..p.len())
        .zip(ts)
        .map(|(i, &t)| {
            let v = p.vertex(g, i);
            lerp(v.a, v.b, t)
        })
        .collect();
    let Polygons { polys, cells: cells_of_polys, keys } = p;
    // Freed as soon as used: at a large stitch this is hundreds of MB.
    drop(keys);
    // Loops of more than 4 vertices get a centre vertex: fans from a loop vertex could put a
    // triangle into a cube face, a fan around an interior point cannot.
    let mut centres: Vec<(usize, [f64; 3], [f64; 3])> = Vec::new(); // (poly, centroid, unit normal)
    for (pi, poly) in polys.iter().enumerate() {
        if poly.len() <= 4 {
            continue;
        }
        let c = loop_centroid(poly, &positions);
        // Newell normal of the loop (outward, as loops are oriented outward).
        let mut nn = [0.0; 3];
        for k in 0..poly.len() {
            let p = positions[poly[k] as usize];
            let q = positions[poly[(k + 1) % poly.len()] as usize];
            nn[0] += (p[1] - q[1]) * (p[2] + q[2]);
            nn[1] += (p[2] - q[2]) * (p[0] + q[0]);
            nn[2] += (p[0] - q[0]) * (p[1] + q[1]);
        }
        let len = (nn[0] * nn[0] + nn[1] * nn[1] + nn[2] * nn[2]).sqrt();
        let nn = if len > 0.0 { nn.map(|v| v / len) } else { [0.0; 3] };
        centres.push((pi, c, nn));
    }
    let cells_of_polys = &cells_of_polys;
    let centre_pos = match centre_field {
        Some(occ) => {
            let moved = refine_centres(&centres, &polys, cells_of_polys, g, occ, cfg, stats)?;
            // A centre moved onto the surface must not make its fan cross the other triangles
            // of its cell (with a learned, noisy field the bracket can land on another sheet):
            // only such moves are kept; the rest stay at the loop centroid. Triangles of
            // different cells meet only on shared faces, so checking within the cell suffices.
            accept_centres(&centres, moved, &polys, cells_of_polys, &positions)
        }
        None => centres.iter().map(|c| c.1).collect(),
    };
    let mut triangles = Vec::new();
    let mut ci_iter = centre_pos.into_iter();
    for poly in polys.iter() {
        let centre = (poly.len() > 4).then(|| {
            positions.push(ci_iter.next().expect("one centre per long loop"));
            (positions.len() - 1) as u32
        });
        triangulate(poly, centre, &mut triangles);
    }
    let mesh = TriMesh { positions, triangles };
    Ok(remove_small_components(mesh, cfg.min_component_faces as usize, stats))
}

/// The centroid of a loop's vertices.
pub fn loop_centroid(poly: &[u32], positions: &[[f64; 3]]) -> [f64; 3] {
    let n = poly.len() as f64;
    let mut c = [0.0; 3];
    for &i in poly {
        for a in 0..3 {
            c[a] += positions[i as usize][a] / n;
        }
    }
    c
}

/// Triangles of one outward loop: a fan from its first vertex (up to 4 vertices), else a fan
/// around its `centre` vertex (loops of more than 4 vertices get one: a fan from a loop vertex
/// could put a triangle into a cube face, a fan around an interior point cannot).
pub fn triangulate(poly: &[u32], centre: Option<u32>, out: &mut Vec<[u32; 3]>) {
    match centre {
        None => {
            for i in 1..poly.len() - 1 {
                out.push([poly[0], poly[i], poly[i + 1]]);
            }
        }
        Some(ci) => {
            for i in 0..poly.len() {
                out.push([ci, poly[i], poly[(i + 1) % poly.len()]]);
            }
        }
    }
}

/// Removes components (by shared vertices) with fewer than `min_faces` faces; compacts vertices
/// in first-use order (deterministic).
pub fn remove_small_components(mesh: TriMesh, min_faces: usize, stats: &mut GrowStats) -> TriMesh {
    let comps = mesh.triangle_components();
    let mut count = vec![0usize; comps.iter().map(|&c| c as usize + 1).max().unwrap_or(0)];
    for &c in &comps {
        count[c as usize] += 1;
    }
    stats.removed_components += count.iter().filter(|&&c| c < min_faces).count() as u64;
    stats.removed_faces += comps.iter().filter(|&&c| count[c as usize] < min_faces).count() as u64;
    mesh.retain_triangles(|i| count[comps[i] as usize] >= min_faces)
}

/// Grow, extract and clean in one call.
pub fn reconstruct(
    lattice: Lattice,
    seeds: &[[f64; 3]],
    occ: &mut dyn Occupancy,
    cfg: &GrowConfig,
) -> Result<(TriMesh, GrowStats), MeshError> {
    let mut stats = GrowStats::default();
    let g = grow(lattice, seeds, occ, cfg, &mut stats)?;
    let mesh = extract(&g, occ, cfg, &mut stats)?;
    Ok((mesh, stats))
}

/// Marching cubes over a dense, fully evaluated field of `dims` points (x fastest), with the
/// same tables and edge keys; no refinement. Returns the number of triangles and vertices.
/// Used to measure the raw cell rate.
pub fn extract_dense_counts(values: &[f32], dims: [usize; 3]) -> (usize, usize) {
    let table = cases();
    let [nx, ny, nz] = dims;
    let idx = |x: usize, y: usize, z: usize| x + nx * (y + ny * z);
    let mut tris = 0usize;
    let mut verts = 0usize;
    let offs: [usize; 8] = std::array::from_fn(|k| {
        let o = corner_offset(k as u8);
        idx(o[0] as usize, o[1] as usize, o[2] as usize)
    });
    for z in 0..nz - 1 {
        for y in 0..ny - 1 {
            let row = idx(0, y, z);
            for x in 0..nx - 1 {
                let base = row + x;
                let mut case = 0usize;
                for (k, o) in offs.iter().enumerate() {
                    case |= usize::from(values[base + o] < 0.0) << k;
                }
                if case == 0 || case == 255 {
                    continue;
                }
                for lp in &table[case].loops {
                    tris += if lp.len() <= 4 { lp.len() - 2 } else { lp.len() };
                    // Edges owned by this cell: those leaving corner 0 (one per axis).
                    verts += lp.iter().filter(|&&e| EDGE_CORNERS[e as usize].0 == 0).count();
                }
            }
        }
    }
    (tris, verts)
}
