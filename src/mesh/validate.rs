//! Mesh validator: closed, edge- and vertex-manifold, consistently and outward oriented, no
//! degenerate or duplicate faces, no two vertices at one position, no self-intersections
//! (BVH-accelerated). Reports offending ids (the first few of each kind).

use std::path::Path;

use rayon::prelude::*;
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
    validate_impl(mesh, None)
}

/// Validates the part of a window of a larger mesh that its `core` faces make: only problems
/// that involve a core face are reported (edges, vertices and intersecting pairs with at least
/// one core face), so the window's cut-off rim is not an open boundary as long as the window
/// holds every face next to a core face. Components, genus and orientation are global
/// properties and are left to the caller (`outward` is reported true, `genus` none).
pub fn validate_window(mesh: &TriMesh, core: &[bool]) -> Report {
    validate_impl(mesh, Some(core))
}

fn validate_impl(mesh: &TriMesh, core: Option<&[bool]>) -> Report {
    let is_core = |f: usize| core.is_none_or(|c| c[f]);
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
    // Degenerate and duplicate faces (duplicates: sorted vertex triples, the later face listed).
    {
        let mut keyed: Vec<([u32; 3], u32)> = Vec::with_capacity(mesh.triangles.len());
        for (i, t) in mesh.triangles.iter().enumerate() {
            let [a, b, c] = t.map(|v| mesh.positions[v as usize]);
            let n = cross(sub(b, a), sub(c, a));
            if is_core(i) && (t[0] == t[1] || t[1] == t[2] || t[0] == t[2] || dot(n, n) == 0.0) {
                push(&mut r.degenerate_faces, i as u32);
            }
            let mut k = *t;
            k.sort_unstable();
            keyed.push((k, i as u32));
        }
        keyed.par_sort_unstable();
        let mut dups: Vec<u32> = keyed
            .windows(2)
            .filter(|w| w[0].0 == w[1].0 && (is_core(w[0].1 as usize) || is_core(w[1].1 as usize)))
            .map(|w| w[1].1)
            .collect();
        dups.sort_unstable();
        for d in dups {
            push(&mut r.duplicate_faces, d);
        }
    }
    // Duplicate positions among referenced vertices (the first index of each position kept).
    let mut used = vec![false; nv];
    // Vertices of core faces (all used vertices when there is no window).
    let mut core_used = vec![false; nv];
    for (i, t) in mesh.triangles.iter().enumerate() {
        for &v in t {
            used[v as usize] = true;
            core_used[v as usize] |= is_core(i);
        }
    }
    {
        let mut keyed: Vec<([u64; 3], u32)> =
            (0..nv).filter(|&i| used[i]).map(|i| (mesh.positions[i].map(|c| if c == 0.0 { 0 } else { c.to_bits() }), i as u32)).collect();
        keyed.par_sort_unstable();
        let mut dups: Vec<[u32; 2]> = Vec::new();
        let mut k = 0;
        while k < keyed.len() {
            let mut e = k + 1;
            while e < keyed.len() && keyed[e].0 == keyed[k].0 {
                if core_used[keyed[k].1 as usize] || core_used[keyed[e].1 as usize] {
                    dups.push([keyed[k].1, keyed[e].1]);
                }
                e += 1;
            }
            k = e;
        }
        dups.sort_unstable_by_key(|d| d[1]);
        for d in dups {
            push(&mut r.duplicate_vertices, d);
        }
    }
    // Components by shared vertices (needed for the per-component Euler characteristic).
    let comps = mesh.triangle_components();
    r.components = comps.iter().copied().max().map_or(0, |m| m as usize + 1);
    let mut vcomp = vec![u32::MAX; nv];
    for (i, t) in mesh.triangles.iter().enumerate() {
        for &v in t {
            vcomp[v as usize] = comps[i];
        }
    }
    // Edges: undirected count and direction balance, from the sorted directed edges (8 bytes per
    // half-edge instead of a hash map: this is the validator's largest structure).
    let mut chi = vec![0i64; r.components];
    let mut num_edges = 0i64;
    // A window reports only the edges of its core faces.
    let core_edges: Option<rustc_hash::FxHashSet<(u32, u32)>> = core.map(|_| {
        let mut s = rustc_hash::FxHashSet::default();
        for (i, t) in mesh.triangles.iter().enumerate() {
            if is_core(i) {
                for k in 0..3 {
                    let (a, b) = (t[k], t[(k + 1) % 3]);
                    s.insert((a.min(b), a.max(b)));
                }
            }
        }
        s
    });
    {
        let packed = nv < (1 << 31);
        let mut half: Vec<u64> = Vec::with_capacity(if packed { mesh.triangles.len() * 3 } else { 0 });
        let mut wide: Vec<(u32, u32, bool)> = Vec::new();
        for t in &mesh.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                let (lo, hi, fwd) = (a.min(b), a.max(b), a < b);
                if packed {
                    half.push((lo as u64) << 32 | (hi as u64) << 1 | fwd as u64);
                } else {
                    wide.push((lo, hi, fwd));
                }
            }
        }
        let mut visit = |lo: u32, hi: u32, count: u32, bal: i32, r: &mut Report| {
            if core_edges.as_ref().is_some_and(|s| !s.contains(&(lo, hi))) {
                return;
            }
            num_edges += 1;
            if let Some(c) = chi.get_mut(vcomp[lo as usize] as usize) {
                *c -= 1;
            }
            match count {
                1 => {
                    r.num_boundary_edges += 1;
                    push(&mut r.boundary_edges, [lo, hi]);
                }
                2 if bal != 0 => push(&mut r.misoriented_edges, [lo, hi]),
                2 => {}
                _ => push(&mut r.non_manifold_edges, [lo, hi]),
            }
        };
        if packed {
            half.par_sort_unstable();
            // Key: lo (bits 32..63), hi (bits 1..31), direction (bit 0), so both directions of an
            // edge sort next to each other.
            let mut k = 0;
            while k < half.len() {
                let key = half[k] >> 1;
                let (mut count, mut bal) = (0u32, 0i32);
                while k < half.len() && half[k] >> 1 == key {
                    count += 1;
                    bal += if half[k] & 1 == 1 { 1 } else { -1 };
                    k += 1;
                }
                visit((key >> 31) as u32, (key & 0x7fff_ffff) as u32, count, bal, &mut r);
            }
        } else {
            wide.par_sort_unstable();
            for e in wide.chunk_by(|a, b| (a.0, a.1) == (b.0, b.1)) {
                visit(e[0].0, e[0].1, e.len() as u32, e.iter().map(|x| if x.2 { 1 } else { -1 }).sum(), &mut r);
            }
        }
    }
    r.closed = r.num_boundary_edges == 0;
    r.edge_manifold = r.non_manifold_edges.is_empty();
    r.oriented = r.misoriented_edges.is_empty();
    // Vertex manifoldness: the link of each vertex is one cycle (or one path on a boundary).
    // Vertex → faces as compressed rows (no allocation per vertex).
    {
        let mut start = vec![0u32; nv + 1];
        for t in &mesh.triangles {
            for &v in t {
                start[v as usize + 1] += 1;
            }
        }
        for v in 0..nv {
            start[v + 1] += start[v];
        }
        let mut fill = start.clone();
        let mut vf = vec![0u32; mesh.triangles.len() * 3];
        for (i, t) in mesh.triangles.iter().enumerate() {
            for &v in t {
                vf[fill[v as usize] as usize] = i as u32;
                fill[v as usize] += 1;
            }
        }
        drop(fill);
        let bad: Vec<u32> = (0..nv)
            .into_par_iter()
            .filter(|&v| core_used[v])
            .filter(|&v| {
                let faces = &vf[start[v] as usize..start[v + 1] as usize];
                // Link edges (a, b) opposite v; the link is one component (union-find on the
                // few link vertices).
                let mut ids: Vec<u32> = Vec::with_capacity(2 * faces.len());
                let mut links: Vec<(u32, u32)> = Vec::with_capacity(faces.len());
                for &f in faces {
                    let t = mesh.triangles[f as usize];
                    let mut o = t.iter().copied().filter(|&u| u as usize != v);
                    let (Some(a), Some(b), None) = (o.next(), o.next(), o.next()) else { continue };
                    ids.push(a);
                    ids.push(b);
                    links.push((a, b));
                }
                ids.sort_unstable();
                ids.dedup();
                let mut parent: Vec<usize> = (0..ids.len()).collect();
                fn find(p: &mut [usize], mut x: usize) -> usize {
                    while p[x] != x {
                        p[x] = p[p[x]];
                        x = p[x];
                    }
                    x
                }
                let mut roots = ids.len();
                for (a, b) in links {
                    let ia = ids.binary_search(&a).expect("link vertex listed");
                    let ib = ids.binary_search(&b).expect("link vertex listed");
                    let (ra, rb) = (find(&mut parent, ia), find(&mut parent, ib));
                    if ra != rb {
                        parent[ra] = rb;
                        roots -= 1;
                    }
                }
                roots > 1
            })
            .map(|v| v as u32)
            .collect();
        for v in bad {
            push(&mut r.non_manifold_vertices, v);
        }
    }
    r.vertex_manifold = r.non_manifold_vertices.is_empty();
    // Euler characteristic, genus.
    r.euler_characteristic = used.iter().filter(|&&u| u).count() as i64 - num_edges + mesh.triangles.len() as i64;
    r.volume = mesh.signed_volume();
    if core.is_some() {
        // Global properties: the caller decides them over the whole mesh.
        r.outward = true;
    } else if r.closed && r.oriented && r.edge_manifold {
        for c in &comps {
            chi[*c as usize] += 1; // F
        }
        for v in 0..nv {
            if used[v] {
                chi[vcomp[v] as usize] += 1; // V
            }
        }
        r.genus = Some(chi.iter().map(|c| (2 - c) / 2).sum());
        r.outward = outward(mesh, &comps, r.components);
    } else {
        r.outward = r.volume > 0.0;
    }
    r.self_intersections = self_intersections(mesh, &is_core);
    r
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
    for (i, &c) in comps.iter().enumerate() {
        faces[c as usize].push(i as u32);
    }
    let vol = mesh.component_volumes(comps, n);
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
    super::bounds(mesh.triangles[f as usize].iter().map(|&v| &mesh.positions[v as usize]))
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

    /// The faces whose own box (in `boxes`, the ones the hierarchy was built from) meets the
    /// closed box `[lo, hi]`. Testing each leaf face's box, not only the leaf's, drops
    /// candidates before the pair test (a leaf holds up to 8 faces; the self-intersection test
    /// was 30 % of the stitch's CPU samples at 10M, and the window checks of the 1M mesh took
    /// 0.74× the time with this, `bench_validate`). `stack` is scratch.
    fn query(&self, boxes: &[(V3, V3)], lo: V3, hi: V3, out: &mut Vec<u32>, stack: &mut Vec<u32>) {
        out.clear();
        stack.clear();
        if self.nodes.is_empty() {
            return;
        }
        let apart = |l: &V3, h: &V3| (0..3).any(|a| h[a] < lo[a] || l[a] > hi[a]);
        stack.push(0);
        while let Some(i) = stack.pop() {
            let n = &self.nodes[i as usize];
            if apart(&n.lo, &n.hi) {
                continue;
            }
            if n.leaf {
                out.extend(self.order[n.a as usize..(n.a + n.b) as usize].iter().filter(|&&f| {
                    let (l, h) = &boxes[f as usize];
                    !apart(l, h)
                }));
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

/// Segment (p, q) properly crosses triangle `t`, given the orientations `sp`, `sq` of its ends
/// against `t`'s plane (`orient(t₀, t₁, t₂, ·)`): its ends strictly on opposite sides of the
/// plane and the crossing strictly inside the triangle. Orientation tests with a tolerance
/// relative to the size cubed; coplanar and touching configurations are not counted (they are
/// degenerate cases the other checks catch, or contacts at shared vertices and edges).
fn segment_crosses(p: V3, q: V3, (sp, sq): (f64, f64), t: &[V3; 3], tol: f64) -> bool {
    if !((sp > tol && sq < -tol) || (sp < -tol && sq > tol)) {
        return false;
    }
    let s1 = orient(p, q, t[0], t[1]);
    let s2 = orient(p, q, t[1], t[2]);
    let s3 = orient(p, q, t[2], t[0]);
    (s1 > tol && s2 > tol && s3 > tol) || (s1 < -tol && s2 < -tol && s3 < -tol)
}

/// Whether two triangles (as positions) properly cross: an edge of one through the other's
/// interior. Contacts at shared vertices or edges do not count.
pub fn triangles_cross(pf: &[V3; 3], pg: &[V3; 3]) -> bool {
    let (lo, hi) = super::bounds(pf.iter().chain(pg));
    let size = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    let tol = 1e-9 * size * size * size;
    // Each vertex's side of the other triangle's plane, once: every edge test starts with its
    // two ends' sides, and most candidate pairs of the validator stop there (each end was
    // computed twice, once per edge it bounds).
    let side_f = pf.map(|p| orient(pg[0], pg[1], pg[2], p));
    // A triangle strictly on one side of the other's plane crosses nothing: none of its edges
    // meets that plane, and an edge of the other would meet it at a point of the plane. Such a
    // pair ends here, before the second triangle's sides.
    let one_side = |s: &[f64; 3]| s.iter().all(|&x| x > tol) || s.iter().all(|&x| x < -tol);
    if one_side(&side_f) {
        return false;
    }
    let side_g = pg.map(|p| orient(pf[0], pf[1], pf[2], p));
    if one_side(&side_g) {
        return false;
    }
    (0..3).any(|k| {
        let n = (k + 1) % 3;
        segment_crosses(pf[k], pf[n], (side_f[k], side_f[n]), pg, tol) || segment_crosses(pg[k], pg[n], (side_g[k], side_g[n]), pf, tol)
    })
}

/// Faces `f` and `g` properly cross; faces sharing an edge never do (see [`triangles_cross`]
/// for contacts at a shared vertex).
fn faces_intersect(mesh: &TriMesh, f: u32, g: u32) -> bool {
    let tf = mesh.triangles[f as usize];
    let tg = mesh.triangles[g as usize];
    let shared = tf.iter().filter(|v| tg.contains(v)).count();
    if shared >= 2 {
        return false;
    }
    // Edges touching a shared vertex only count if they cross the other triangle away from
    // that vertex, which the open-interval test does.
    triangles_cross(&tf.map(|v| mesh.positions[v as usize]), &tg.map(|v| mesh.positions[v as usize]))
}

fn self_intersections(mesh: &TriMesh, is_core: &(dyn Fn(usize) -> bool + Sync)) -> Vec<[u32; 2]> {
    let boxes: Vec<(V3, V3)> = (0..mesh.triangles.len() as u32).map(|f| tri_box(mesh, f)).collect();
    let bvh = Bvh::build(mesh, &boxes);
    // Each pair once: from its core face (the lower one when both are).
    let mut found: Vec<[u32; 2]> = (0..mesh.triangles.len() as u32)
        .into_par_iter()
        .filter(|&f| is_core(f as usize))
        .map_init(
            || (Vec::new(), Vec::new()),
            |(cand, stack), f| {
                let (lo, hi) = boxes[f as usize];
                bvh.query(&boxes, lo, hi, cand, stack);
                cand.iter()
                    .filter(|&&g| g != f && (g > f || !is_core(g as usize)) && faces_intersect(mesh, f, g))
                    .map(|&g| [f.min(g), f.max(g)])
                    .take(MAX_LISTED)
                    .collect::<Vec<_>>()
            },
        )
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The per-edge test as it was before the sides were shared (each edge computing its ends'
    /// sides itself): the reference of `shared_sides_give_the_per_edge_answers`.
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

    fn cross_per_edge(pf: &[V3; 3], pg: &[V3; 3]) -> bool {
        let all: Vec<V3> = pf.iter().chain(pg).copied().collect();
        let size = (0..3)
            .map(|a| all.iter().map(|p| p[a]).fold(f64::NEG_INFINITY, f64::max) - all.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min))
            .fold(0.0, f64::max);
        let tol = 1e-9 * size * size * size;
        (0..3).any(|k| {
            segment_hits(pf[k], pf[(k + 1) % 3], pg[0], pg[1], pg[2], tol) || segment_hits(pg[k], pg[(k + 1) % 3], pf[0], pf[1], pf[2], tol)
        })
    }

    #[test]
    fn a_box_query_returns_exactly_the_faces_whose_boxes_meet_it() {
        let mut rng = crate::model::knn::Rng(11);
        let mut r = move || rng.f64();
        // A soup of small triangles, some touching the query boxes only at a face of the box.
        let mut mesh = TriMesh::default();
        for i in 0..3000u32 {
            let c = [r(), r(), r()];
            for _ in 0..3 {
                mesh.positions.push(c.map(|x| x + 0.03 * r()));
            }
            mesh.triangles.push([3 * i, 3 * i + 1, 3 * i + 2]);
        }
        let boxes: Vec<(V3, V3)> = (0..mesh.triangles.len() as u32).map(|f| tri_box(&mesh, f)).collect();
        let bvh = Bvh::build(&mesh, &boxes);
        let (mut out, mut stack, mut met) = (Vec::new(), Vec::new(), 0);
        for q in 0..400 {
            let (lo, hi) = if q % 2 == 0 {
                let c = [r(), r(), r()];
                (c, c.map(|x| x + 0.2 * r()))
            } else {
                // Exactly a face's box: its own box meets it on every side.
                boxes[q * 7]
            };
            bvh.query(&boxes, lo, hi, &mut out, &mut stack);
            out.sort_unstable();
            let want: Vec<u32> = (0..boxes.len() as u32)
                .filter(|&f| (0..3).all(|a| boxes[f as usize].1[a] >= lo[a] && boxes[f as usize].0[a] <= hi[a]))
                .collect();
            assert_eq!(out, want, "query {q}");
            met += want.len();
        }
        assert!(met > 400, "{met} faces met");
    }

    #[test]
    fn shared_sides_give_the_per_edge_answers() {
        let mut rng = crate::model::knn::Rng(5);
        let mut r = move || rng.f64();
        let (mut crossing, mut total) = (0, 0);
        for case in 0..60_000 {
            let f: [V3; 3] = std::array::from_fn(|_| [r(), r(), r()]);
            let mut g: [V3; 3] = std::array::from_fn(|_| [r(), r(), r()]);
            match case % 4 {
                // A shared vertex, a vertex on f's plane, a nearly coplanar triangle.
                1 => g[0] = f[1],
                2 => g[1] = [0.5 * (f[0][0] + f[2][0]), 0.5 * (f[0][1] + f[2][1]), 0.5 * (f[0][2] + f[2][2])],
                3 => g = std::array::from_fn(|i| f[i].map(|c| c + 1e-7 * (r() - 0.5))),
                _ => {}
            }
            let want = cross_per_edge(&f, &g);
            assert_eq!(triangles_cross(&f, &g), want, "case {case}: {f:?} {g:?}");
            crossing += usize::from(want);
            total += 1;
        }
        assert!(crossing > 1000 && crossing < total - 1000, "{crossing} of {total} cross");
    }

    /// A closed, outward tetrahedron at `o` with edge `s`.
    fn tetra(o: V3, s: f64) -> TriMesh {
        let p = vec![o, [o[0] + s, o[1], o[2]], [o[0], o[1] + s, o[2]], [o[0], o[1], o[2] + s]];
        TriMesh { positions: p, triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]] }
    }

    fn join(a: &TriMesh, b: &TriMesh) -> TriMesh {
        let mut m = a.clone();
        let n = m.positions.len() as u32;
        m.positions.extend_from_slice(&b.positions);
        m.triangles.extend(b.triangles.iter().map(|t| t.map(|v| v + n)));
        m
    }

    /// A closed, outward octahedron; faces by octant, (+,+,+) first and (−,−,−) last.
    fn octahedron() -> TriMesh {
        let p = vec![[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]];
        let mut triangles = Vec::new();
        for sx in [0u32, 1] {
            for sy in [0u32, 1] {
                for sz in [0u32, 1] {
                    let (a, b, c) = (sx, 2 + sy, 4 + sz);
                    triangles.push(if (sx + sy + sz) % 2 == 0 { [a, b, c] } else { [a, c, b] });
                }
            }
        }
        TriMesh { positions: p, triangles }
    }

    #[test]
    fn a_window_reports_only_what_touches_its_core() {
        let mut m = octahedron();
        assert!(validate(&m).is_valid(), "{}", validate(&m).failures());
        assert!(validate_window(&m, &[true; 8]).is_valid());
        // A hole at (+,+,+): the window's rim, unless a core face borders it.
        m.triangles.remove(0);
        let far: Vec<bool> = (0..7).map(|i| i == 6).collect();
        let r = validate_window(&m, &far);
        assert!(r.is_valid() && r.num_boundary_edges == 0, "{}", r.failures());
        let near: Vec<bool> = (0..7).map(|i| i == 0).collect();
        let r = validate_window(&m, &near);
        assert!(!r.closed && r.num_boundary_edges == 1, "{}", r.failures());
        // Other defects are found in core faces only.
        let mut flipped = octahedron();
        flipped.triangles[7].swap(1, 2);
        let core: Vec<bool> = (0..8).map(|i| i == 0).collect();
        assert!(validate_window(&flipped, &core).is_valid());
        let core: Vec<bool> = (0..8).map(|i| i == 7).collect();
        assert!(!validate_window(&flipped, &core).oriented);
    }

    #[test]
    fn a_tetrahedron_is_valid_genus_0_and_two_are_two_components() {
        let r = validate(&tetra([0.0; 3], 1.0));
        assert!(r.is_valid(), "{}", r.failures());
        assert_eq!((r.components, r.genus, r.euler_characteristic), (1, Some(0), 2));
        let r = validate(&join(&tetra([0.0; 3], 1.0), &tetra([5.0, 0.0, 0.0], 1.0)));
        assert!(r.is_valid(), "{}", r.failures());
        assert_eq!((r.components, r.genus), (2, Some(0)));
    }

    #[test]
    fn each_defect_is_found() {
        let mut open = tetra([0.0; 3], 1.0);
        open.triangles.pop();
        let r = validate(&open);
        assert!(!r.closed && r.num_boundary_edges == 3, "{}", r.failures());

        let mut flipped = tetra([0.0; 3], 1.0);
        flipped.triangles[3] = [1, 3, 2];
        let r = validate(&flipped);
        assert!(!r.oriented && r.misoriented_edges.len() == 3, "{}", r.failures());

        let mut inward = tetra([0.0; 3], 1.0);
        for t in &mut inward.triangles {
            t.swap(1, 2);
        }
        let r = validate(&inward);
        assert!(r.oriented && !r.outward, "{}", r.failures());

        let mut dup = tetra([0.0; 3], 1.0);
        dup.triangles.push([2, 3, 1]);
        let r = validate(&dup);
        assert_eq!(r.duplicate_faces, vec![4]);
        assert!(!r.edge_manifold);

        let mut twin = tetra([0.0; 3], 1.0);
        twin.positions.push([1.0, 0.0, 0.0]); // same position as vertex 1
        twin.triangles.push([4, 2, 3]);
        let r = validate(&twin);
        assert_eq!(r.duplicate_vertices, vec![[1, 4]]);

        // Two tetrahedra sharing one vertex: closed and edge-manifold, not vertex-manifold.
        let mut bow = join(&tetra([0.0; 3], 1.0), &tetra([-1.0, -1.0, -1.0], 1.0));
        for t in &mut bow.triangles {
            for v in t.iter_mut() {
                if *v == 7 {
                    *v = 0; // the second tetra's apex (-1,-1,0)... moved onto the first's corner
                }
            }
        }
        bow.positions[7] = [9.0, 9.0, 9.0]; // now unreferenced
        let r = validate(&bow);
        assert!(r.edge_manifold && !r.vertex_manifold && r.non_manifold_vertices == vec![0], "{}", r.failures());

        // Interpenetrating tetrahedra.
        let r = validate(&join(&tetra([0.0; 3], 1.0), &tetra([0.2, 0.2, 0.2], 1.0)));
        assert!(!r.self_intersections.is_empty(), "{}", r.failures());
    }
}
