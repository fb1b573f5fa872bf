//! Mesh validator: closed, edge- and vertex-manifold, consistently and outward oriented, no
//! degenerate or duplicate faces, no two vertices at one position, no self-intersections
//! (BVH-accelerated). Reports offending ids (the first few of each kind).

use std::path::Path;

use rayon::prelude::*;
use rustc_hash::{FxHashMap, FxHashSet};
use serde::Serialize;

use super::TriMesh;
use crate::error::{Error, ExitCode, MeshError};

/// How many offending ids of each kind a report lists.
const MAX_LISTED: usize = 20;

/// The validator's findings.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    /// Vertices.
    pub vertices: usize,
    /// Faces.
    pub faces: usize,
    /// Every edge is in exactly two faces.
    pub closed: bool,
    /// No edge is in more than two faces.
    pub edge_manifold: bool,
    /// The faces around every vertex form one fan.
    pub vertex_manifold: bool,
    /// Neighbouring faces traverse their shared edge in opposite directions.
    pub oriented: bool,
    /// Each shell's signed volume has the sign its nesting depth demands (outer shells > 0).
    pub outward: bool,
    /// Connected components (by shared edges).
    pub components: usize,
    /// Euler characteristic V − E + F.
    pub euler_characteristic: i64,
    /// Total genus when closed and oriented: Σ (2 − χᵢ)/2.
    pub genus: Option<i64>,
    /// Edges with one face (first few, as vertex pairs).
    pub boundary_edges: Vec<[u32; 2]>,
    /// Number of boundary edges.
    pub num_boundary_edges: usize,
    /// Edges with more than two faces.
    pub non_manifold_edges: Vec<[u32; 2]>,
    /// Vertices whose faces form more than one fan.
    pub non_manifold_vertices: Vec<u32>,
    /// Edges traversed twice in the same direction.
    pub misoriented_edges: Vec<[u32; 2]>,
    /// Faces with repeated indices or zero area.
    pub degenerate_faces: Vec<u32>,
    /// Faces with the same vertex set as an earlier one.
    pub duplicate_faces: Vec<u32>,
    /// Vertex pairs at the same position.
    pub duplicate_vertices: Vec<[u32; 2]>,
    /// Intersecting face pairs.
    pub self_intersections: Vec<[u32; 2]>,
    /// Faces with out-of-range indices.
    pub bad_indices: Vec<u32>,
    /// Signed volume.
    pub volume: f64,
}

impl Report {
    /// Whether every check passed.
    pub fn is_valid(&self) -> bool {
        self.closed
            && self.edge_manifold
            && self.vertex_manifold
            && self.oriented
            && self.outward
            && self.degenerate_faces.is_empty()
            && self.duplicate_faces.is_empty()
            && self.duplicate_vertices.is_empty()
            && self.self_intersections.is_empty()
            && self.bad_indices.is_empty()
    }

    /// One-line summary of what failed.
    pub fn failures(&self) -> String {
        let mut f = Vec::new();
        if !self.bad_indices.is_empty() {
            f.push(format!("faces with out-of-range indices {:?}", self.bad_indices));
        }
        if !self.closed {
            f.push(format!("open: {} boundary edges, e.g. {:?}", self.num_boundary_edges, &self.boundary_edges));
        }
        if !self.edge_manifold {
            f.push(format!("non-manifold edges {:?}", self.non_manifold_edges));
        }
        if !self.vertex_manifold {
            f.push(format!("non-manifold vertices {:?}", self.non_manifold_vertices));
        }
        if !self.oriented {
            f.push(format!("inconsistently oriented edges {:?}", self.misoriented_edges));
        }
        if !self.outward {
            f.push(format!("not outward oriented (signed volume {:.6e})", self.volume));
        }
        if !self.degenerate_faces.is_empty() {
            f.push(format!("degenerate faces {:?}", self.degenerate_faces));
        }
        if !self.duplicate_faces.is_empty() {
            f.push(format!("duplicate faces {:?}", self.duplicate_faces));
        }
        if !self.duplicate_vertices.is_empty() {
            f.push(format!("vertices at the same position {:?}", self.duplicate_vertices));
        }
        if !self.self_intersections.is_empty() {
            f.push(format!("self-intersecting face pairs {:?}", self.self_intersections));
        }
        if f.is_empty() { "valid".into() } else { f.join("; ") }
    }
}

fn push<T>(v: &mut Vec<T>, x: T) {
    if v.len() < MAX_LISTED {
        v.push(x);
    }
}

type V3 = [f64; 3];
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Validates a mesh.
pub fn validate(mesh: &TriMesh) -> Report {
    let nv = mesh.positions.len();
    let mut r = Report { vertices: nv, faces: mesh.triangles.len(), ..Default::default() };
    for (i, t) in mesh.triangles.iter().enumerate() {
        if t.iter().any(|&v| v as usize >= nv) {
            push(&mut r.bad_indices, i as u32);
        }
    }
    if !r.bad_indices.is_empty() {
        return r;
    }
    // Degenerate and duplicate faces.
    let mut seen: FxHashSet<[u32; 3]> = FxHashSet::default();
    for (i, t) in mesh.triangles.iter().enumerate() {
        let [a, b, c] = t.map(|v| mesh.positions[v as usize]);
        let n = cross(sub(b, a), sub(c, a));
        if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] || dot(n, n) == 0.0 {
            push(&mut r.degenerate_faces, i as u32);
        }
        let mut s = *t;
        s.sort_unstable();
        if !seen.insert(s) {
            push(&mut r.duplicate_faces, i as u32);
        }
    }
    // Duplicate positions among referenced vertices.
    let mut used = vec![false; nv];
    for t in &mesh.triangles {
        for &v in t {
            used[v as usize] = true;
        }
    }
    let mut at: FxHashMap<[u64; 3], u32> = FxHashMap::default();
    for (i, p) in mesh.positions.iter().enumerate() {
        if !used[i] {
            continue;
        }
        let key = p.map(|c| if c == 0.0 { 0 } else { c.to_bits() });
        if let Some(&j) = at.get(&key) {
            push(&mut r.duplicate_vertices, [j, i as u32]);
        } else {
            at.insert(key, i as u32);
        }
    }
    // Edges: undirected count and direction balance.
    let mut edges: FxHashMap<(u32, u32), (u32, i32)> = FxHashMap::default();
    for t in &mesh.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            let key = (a.min(b), a.max(b));
            let e = edges.entry(key).or_insert((0, 0));
            e.0 += 1;
            e.1 += if a < b { 1 } else { -1 };
        }
    }
    let mut sorted_edges: Vec<_> = edges.iter().collect();
    sorted_edges.sort_unstable_by_key(|(k, _)| **k);
    for (&(a, b), &(count, bal)) in sorted_edges {
        match count {
            1 => {
                r.num_boundary_edges += 1;
                push(&mut r.boundary_edges, [a, b]);
            }
            2 if bal != 0 => push(&mut r.misoriented_edges, [a, b]),
            2 => {}
            _ => push(&mut r.non_manifold_edges, [a, b]),
        }
    }
    r.closed = r.num_boundary_edges == 0;
    r.edge_manifold = r.non_manifold_edges.is_empty();
    r.oriented = r.misoriented_edges.is_empty();
    // Vertex manifoldness: the link of each vertex is one cycle (or one path on a boundary).
    let mut vf: Vec<Vec<u32>> = vec![Vec::new(); nv];
    for (i, t) in mesh.triangles.iter().enumerate() {
        for &v in t {
            vf[v as usize].push(i as u32);
        }
    }
    for v in 0..nv {
        if vf[v].is_empty() {
            continue;
        }
        // Link edges (a, b) opposite v; count components of the link graph.
        let mut parent: FxHashMap<u32, u32> = FxHashMap::default();
        fn find(p: &mut FxHashMap<u32, u32>, x: u32) -> u32 {
            let mut x = x;
            while let Some(&q) = p.get(&x) {
                if q == x {
                    break;
                }
                x = q;
            }
            x
        }
        for &f in &vf[v] {
            let t = mesh.triangles[f as usize];
            let others: Vec<u32> = t.iter().copied().filter(|&u| u as usize != v).collect();
            if others.len() != 2 {
                continue;
            }
            for &o in &others {
                parent.entry(o).or_insert(o);
            }
            let (ra, rb) = (find(&mut parent, others[0]), find(&mut parent, others[1]));
            if ra != rb {
                parent.insert(ra, rb);
            }
        }
        let keys: Vec<u32> = parent.keys().copied().collect();
        let roots: FxHashSet<u32> = keys.iter().map(|&k| find(&mut parent, k)).collect();
        if roots.len() > 1 {
            push(&mut r.non_manifold_vertices, v as u32);
        }
    }
    r.vertex_manifold = r.non_manifold_vertices.is_empty();
    // Components by shared edges, Euler characteristic, genus.
    let comps = components(mesh);
    r.components = comps.iter().copied().max().map_or(0, |m| m as usize + 1);
    r.euler_characteristic = used.iter().filter(|&&u| u).count() as i64 - edges.len() as i64 + mesh.triangles.len() as i64;
    r.volume = mesh.signed_volume();
    if r.closed && r.oriented && r.edge_manifold {
        let mut chi = vec![0i64; r.components];
        let mut vcomp: FxHashMap<u32, u32> = FxHashMap::default();
        for (i, t) in mesh.triangles.iter().enumerate() {
            chi[comps[i] as usize] += 1; // F
            for &v in t {
                vcomp.insert(v, comps[i]);
            }
        }
        for &c in vcomp.values() {
            chi[c as usize] += 1; // V
        }
        for &(a, _) in edges.keys() {
            chi[vcomp[&a] as usize] -= 1; // E
        }
        r.genus = Some(chi.iter().map(|c| (2 - c) / 2).sum());
        r.outward = outward(mesh, &comps, r.components);
    } else {
        r.outward = r.volume > 0.0;
    }
    r.self_intersections = self_intersections(mesh);
    r
}

fn components(mesh: &TriMesh) -> Vec<u32> {
    let nv = mesh.positions.len();
    let mut parent: Vec<u32> = (0..nv as u32).collect();
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            p[x as usize] = p[p[x as usize] as usize];
            x = p[x as usize];
        }
        x
    }
    for t in &mesh.triangles {
        for k in 1..3 {
            let (a, b) = (find(&mut parent, t[0]), find(&mut parent, t[k]));
            if a != b {
                parent[b as usize] = a;
            }
        }
    }
    let mut ids: FxHashMap<u32, u32> = FxHashMap::default();
    mesh.triangles
        .iter()
        .map(|t| {
            let root = find(&mut parent, t[0]);
            let n = ids.len() as u32;
            *ids.entry(root).or_insert(n)
        })
        .collect()
}

/// Ray-parity inside test of `p` against the faces of one component (x-directed ray, with a
/// slight tilt so that rays rarely hit edges exactly).
fn inside_component(mesh: &TriMesh, faces: &[u32], p: V3) -> bool {
    let dir = [1.0, 0.000_123_7, 0.000_071_3];
    let mut hits = 0;
    for &f in faces {
        let [a, b, c] = mesh.triangles[f as usize].map(|v| mesh.positions[v as usize]);
        if ray_hits(p, dir, a, b, c) {
            hits += 1;
        }
    }
    hits % 2 == 1
}

fn ray_t(o: V3, d: V3, a: V3, b: V3, c: V3) -> Option<f64> {
    let e1 = sub(b, a);
    let e2 = sub(c, a);
    let pv = cross(d, e2);
    let det = dot(e1, pv);
    if det.abs() < 1e-300 {
        return None;
    }
    let tv = sub(o, a);
    let u = dot(tv, pv) / det;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let qv = cross(tv, e1);
    let v = dot(d, qv) / det;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let t = dot(e2, qv) / det;
    (t > 0.0).then_some(t)
}

fn ray_hits(o: V3, d: V3, a: V3, b: V3, c: V3) -> bool {
    ray_t(o, d, a, b, c).is_some()
}

/// Each shell's signed volume sign must match its nesting parity (cavities are negative).
fn outward(mesh: &TriMesh, comps: &[u32], n: usize) -> bool {
    let mut faces: Vec<Vec<u32>> = vec![Vec::new(); n];
    let mut vol = vec![0f64; n];
    let o = mesh.positions.first().copied().unwrap_or([0.0; 3]);
    for (i, t) in mesh.triangles.iter().enumerate() {
        let c = comps[i] as usize;
        faces[c].push(i as u32);
        let [a, b, cc] = t.map(|v| sub(mesh.positions[v as usize], o));
        vol[c] += dot(a, cross(b, cc)) / 6.0;
    }
    if n > 256 {
        // Too many shells for pairwise tests: fall back to the total.
        return vol.iter().sum::<f64>() > 0.0;
    }
    (0..n).all(|c| {
        let p = mesh.positions[mesh.triangles[faces[c][0] as usize][0] as usize];
        let depth = (0..n).filter(|&d| d != c && inside_component(mesh, &faces[d], p)).count();
        (vol[c] > 0.0) == (depth % 2 == 0)
    })
}

/// Bounding-volume hierarchy over triangle boxes.
struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
}

struct Node {
    lo: V3,
    hi: V3,
    /// Leaf: (start, count) into `order`; inner: children at (left, right) with count 0.
    a: u32,
    b: u32,
    leaf: bool,
}

fn tri_box(mesh: &TriMesh, f: u32) -> (V3, V3) {
    let t = mesh.triangles[f as usize];
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &v in &t {
        let p = mesh.positions[v as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

impl Bvh {
    fn build(mesh: &TriMesh, boxes: &[(V3, V3)]) -> Bvh {
        let mut bvh = Bvh { nodes: Vec::new(), order: (0..mesh.triangles.len() as u32).collect() };
        if !boxes.is_empty() {
            let n = bvh.order.len();
            bvh.node(boxes, 0, n);
        }
        bvh
    }

    fn node(&mut self, boxes: &[(V3, V3)], start: usize, end: usize) -> u32 {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for &f in &self.order[start..end] {
            let (l, h) = boxes[f as usize];
            for a in 0..3 {
                lo[a] = lo[a].min(l[a]);
                hi[a] = hi[a].max(h[a]);
            }
        }
        let id = self.nodes.len() as u32;
        self.nodes.push(Node { lo, hi, a: start as u32, b: (end - start) as u32, leaf: true });
        if end - start <= 8 {
            return id;
        }
        let ext = sub(hi, lo);
        let axis = if ext[0] >= ext[1] && ext[0] >= ext[2] {
            0
        } else if ext[1] >= ext[2] {
            1
        } else {
            2
        };
        let mid = (start + end) / 2;
        let key = |f: &u32| {
            let (l, h) = boxes[*f as usize];
            l[axis] + h[axis]
        };
        self.order[start..end].select_nth_unstable_by(mid - start, |x, y| key(x).total_cmp(&key(y)));
        let l = self.node(boxes, start, mid);
        let r = self.node(boxes, mid, end);
        let n = &mut self.nodes[id as usize];
        n.a = l;
        n.b = r;
        n.leaf = false;
        id
    }

    fn query(&self, lo: V3, hi: V3, out: &mut Vec<u32>) {
        out.clear();
        if self.nodes.is_empty() {
            return;
        }
        let mut stack = vec![0u32];
        while let Some(i) = stack.pop() {
            let n = &self.nodes[i as usize];
            if (0..3).any(|a| n.hi[a] < lo[a] || n.lo[a] > hi[a]) {
                continue;
            }
            if n.leaf {
                out.extend_from_slice(&self.order[n.a as usize..(n.a + n.b) as usize]);
            } else {
                stack.push(n.a);
                stack.push(n.b);
            }
        }
    }
}

fn orient(a: V3, b: V3, c: V3, d: V3) -> f64 {
    dot(sub(b, a), cross(sub(c, a), sub(d, a)))
}

/// Segment (p, q) properly crosses triangle (a, b, c): its ends strictly on opposite sides of
/// the plane and the crossing strictly inside the triangle. Orientation tests with a tolerance
/// relative to the size cubed; coplanar and touching configurations are not counted (they are
/// degenerate cases the other checks catch, or contacts at shared vertices and edges).
fn segment_hits(p: V3, q: V3, a: V3, b: V3, c: V3, tol: f64) -> bool {
    let sp = orient(a, b, c, p);
    let sq = orient(a, b, c, q);
    if !((sp > tol && sq < -tol) || (sp < -tol && sq > tol)) {
        return false;
    }
    let s1 = orient(p, q, a, b);
    let s2 = orient(p, q, b, c);
    let s3 = orient(p, q, c, a);
    (s1 > tol && s2 > tol && s3 > tol) || (s1 < -tol && s2 < -tol && s3 < -tol)
}

/// Whether two triangles (as positions) properly cross: an edge of one through the other's
/// interior. Contacts at shared vertices or edges do not count.
pub fn triangles_cross(pf: &[V3; 3], pg: &[V3; 3]) -> bool {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in pf.iter().chain(pg) {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let size = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    let tol = 1e-9 * size * size * size;
    (0..3).any(|k| {
        segment_hits(pf[k], pf[(k + 1) % 3], pg[0], pg[1], pg[2], tol) || segment_hits(pg[k], pg[(k + 1) % 3], pf[0], pf[1], pf[2], tol)
    })
}

fn faces_intersect(mesh: &TriMesh, f: u32, g: u32) -> bool {
    let tf = mesh.triangles[f as usize];
    let tg = mesh.triangles[g as usize];
    let shared = tf.iter().filter(|v| tg.contains(v)).count();
    if shared >= 2 {
        return false;
    }
    let pf = tf.map(|v| mesh.positions[v as usize]);
    let pg = tg.map(|v| mesh.positions[v as usize]);
    // Edges of one triangle through the other; edges touching a shared vertex only count if
    // they cross the other triangle away from that vertex, which the open-interval test does.
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in pf.iter().chain(&pg) {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let size = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    let tol = 1e-9 * size * size * size;
    for k in 0..3 {
        if segment_hits(pf[k], pf[(k + 1) % 3], pg[0], pg[1], pg[2], tol) || segment_hits(pg[k], pg[(k + 1) % 3], pf[0], pf[1], pf[2], tol)
        {
            return true;
        }
    }
    false
}

fn self_intersections(mesh: &TriMesh) -> Vec<[u32; 2]> {
    let boxes: Vec<(V3, V3)> = (0..mesh.triangles.len() as u32).map(|f| tri_box(mesh, f)).collect();
    let bvh = Bvh::build(mesh, &boxes);
    let mut found: Vec<[u32; 2]> = (0..mesh.triangles.len() as u32)
        .into_par_iter()
        .map_init(Vec::new, |cand, f| {
            let (lo, hi) = boxes[f as usize];
            bvh.query(lo, hi, cand);
            cand.iter().filter(|&&g| g > f && faces_intersect(mesh, f, g)).map(|&g| [f, g]).take(MAX_LISTED).collect::<Vec<_>>()
        })
        .flatten()
        .collect();
    found.sort_unstable();
    found.truncate(MAX_LISTED);
    found
}

/// `ppsurf-stream validate MESH`.
pub fn run_cli(path: &Path, json: bool) -> Result<ExitCode, Error> {
    let mesh = super::meshio::read_mesh(path)?;
    let r = validate(&mesh);
    if json {
        println!("{}", serde_json::to_string(&r).unwrap_or_default());
    } else {
        println!(
            "{}: {} vertices, {} faces, {} components, genus {:?}: {}",
            path.display(),
            r.vertices,
            r.faces,
            r.components,
            r.genus,
            r.failures()
        );
    }
    if r.is_valid() { Ok(ExitCode::Ok) } else { Err(MeshError::Invalid { summary: r.failures() }.into()) }
}

/// Robust inside test against a closed mesh: the majority of ray-parity votes along three
/// skewed directions, accelerated by the BVH.
pub struct InsideTester<'a> {
    mesh: &'a TriMesh,
    bvh: Bvh,
}

impl<'a> InsideTester<'a> {
    /// Builds the hierarchy.
    pub fn new(mesh: &'a TriMesh) -> Self {
        let boxes: Vec<(V3, V3)> = (0..mesh.triangles.len() as u32).map(|f| tri_box(mesh, f)).collect();
        InsideTester { mesh, bvh: Bvh::build(mesh, &boxes) }
    }

    fn parity(&self, o: V3, d: V3, stack: &mut Vec<u32>) -> bool {
        let mut hits = 0u32;
        stack.clear();
        if self.bvh.nodes.is_empty() {
            return false;
        }
        stack.push(0);
        let inv = d.map(|c| 1.0 / c);
        while let Some(i) = stack.pop() {
            let n = &self.bvh.nodes[i as usize];
            // Slab test for t ≥ 0.
            let mut t0 = 0.0f64;
            let mut t1 = f64::INFINITY;
            for a in 0..3 {
                let (ta, tb) = ((n.lo[a] - o[a]) * inv[a], (n.hi[a] - o[a]) * inv[a]);
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
            if t0 > t1 {
                continue;
            }
            if n.leaf {
                for &f in &self.bvh.order[n.a as usize..(n.a + n.b) as usize] {
                    let [a, b, c] = self.mesh.triangles[f as usize].map(|v| self.mesh.positions[v as usize]);
                    if ray_hits(o, d, a, b, c) {
                        hits += 1;
                    }
                }
            } else {
                stack.push(n.a);
                stack.push(n.b);
            }
        }
        hits % 2 == 1
    }

    /// Distance along the unit ray `o + t·d` to the first triangle hit, if any.
    pub fn first_hit(&self, o: V3, d: V3) -> Option<f64> {
        if self.bvh.nodes.is_empty() {
            return None;
        }
        let inv = d.map(|c| 1.0 / c);
        let mut best = f64::INFINITY;
        let mut stack = vec![0u32];
        while let Some(i) = stack.pop() {
            let n = &self.bvh.nodes[i as usize];
            let mut t0 = 0.0f64;
            let mut t1 = best;
            for a in 0..3 {
                let (ta, tb) = ((n.lo[a] - o[a]) * inv[a], (n.hi[a] - o[a]) * inv[a]);
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
            if t0 > t1 {
                continue;
            }
            if n.leaf {
                for &f in &self.bvh.order[n.a as usize..(n.a + n.b) as usize] {
                    let [a, b, c] = self.mesh.triangles[f as usize].map(|v| self.mesh.positions[v as usize]);
                    if let Some(t) = ray_t(o, d, a, b, c) {
                        best = best.min(t);
                    }
                }
            } else {
                stack.push(n.a);
                stack.push(n.b);
            }
        }
        best.is_finite().then_some(best)
    }

    /// Whether `p` is inside (2 of 3 ray votes).
    pub fn inside(&self, p: V3) -> bool {
        let mut stack = Vec::new();
        let dirs = [[1.0, 0.000_123_7, 0.000_071_3], [0.000_091_1, 1.0, 0.000_057_9], [0.000_063_1, 0.000_113_3, 1.0]];
        dirs.iter().filter(|&&d| self.parity(p, d, &mut stack)).count() >= 2
    }
}
