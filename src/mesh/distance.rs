//! Exact distance from points to a triangle mesh: the closest point on the nearest triangle,
//! found through a uniform grid of the triangles (the input-to-mesh check of real scans; mesh
//! samples were too sparse for it at 10M points).

use rustc_hash::FxHashMap;

use super::TriMesh;

type V = [f64; 3];

fn sub(a: V, b: V) -> V {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: V, b: V) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn add_scaled(a: V, b: V, s: f64) -> V {
    [a[0] + b[0] * s, a[1] + b[1] * s, a[2] + b[2] * s]
}

/// Squared distance from `p` to triangle `abc` (closest point by Voronoi regions, Ericson,
/// *Real-Time Collision Detection* §5.1.5).
pub fn dist2_triangle(p: V, a: V, b: V, c: V) -> f64 {
    let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(p, a));
    let (d1, d2) = (dot(ab, ap), dot(ac, ap));
    let q = if d1 <= 0.0 && d2 <= 0.0 {
        a
    } else {
        let bp = sub(p, b);
        let (d3, d4) = (dot(ab, bp), dot(ac, bp));
        let cp = sub(p, c);
        let (d5, d6) = (dot(ab, cp), dot(ac, cp));
        let (vc, vb, va) = (d1 * d4 - d3 * d2, d5 * d2 - d1 * d6, d3 * d6 - d5 * d4);
        if d3 >= 0.0 && d4 <= d3 {
            b
        } else if d6 >= 0.0 && d5 <= d6 {
            c
        } else if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
            add_scaled(a, ab, d1 / (d1 - d3))
        } else if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
            add_scaled(a, ac, d2 / (d2 - d6))
        } else if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
            add_scaled(b, sub(c, b), (d4 - d3) / ((d4 - d3) + (d5 - d6)))
        } else {
            let denom = 1.0 / (va + vb + vc);
            add_scaled(add_scaled(a, ab, vb * denom), ac, vc * denom)
        }
    };
    let d = sub(p, q);
    dot(d, d)
}

/// Triangles binned by the grid cells their bounding boxes touch.
pub struct MeshDistance {
    /// The mesh relative to its first vertex (world coordinates keep their precision).
    origin: V,
    pos: Vec<V>,
    tris: Vec<[u32; 3]>,
    cell: f64,
    cells: FxHashMap<[i64; 3], Vec<u32>>,
}

impl MeshDistance {
    /// The grid of `mesh` (cells of twice its median edge: a triangle touches a few cells, a
    /// cell holds a few triangles).
    pub fn new(mesh: &TriMesh) -> MeshDistance {
        let origin = mesh.positions.first().copied().unwrap_or_default();
        let pos: Vec<V> = mesh.positions.iter().map(|p| sub(*p, origin)).collect();
        let tris = mesh.triangles.clone();
        let mut edges: Vec<f64> = tris
            .iter()
            .step_by(tris.len().div_ceil(100_000).max(1))
            .map(|t| {
                let d = sub(pos[t[1] as usize], pos[t[0] as usize]);
                dot(d, d).sqrt()
            })
            .collect();
        edges.sort_by(f64::total_cmp);
        let cell = 2.0 * edges.get(edges.len() / 2).copied().unwrap_or(1.0).max(1e-9);
        let mut g = MeshDistance { origin, pos, tris, cell, cells: FxHashMap::default() };
        for ti in 0..g.tris.len() {
            let v = g.tris[ti].map(|i| g.pos[i as usize]);
            let lo = g.key([0, 1, 2].map(|ax| v[0][ax].min(v[1][ax]).min(v[2][ax])));
            let hi = g.key([0, 1, 2].map(|ax| v[0][ax].max(v[1][ax]).max(v[2][ax])));
            for i in lo[0]..=hi[0] {
                for j in lo[1]..=hi[1] {
                    for k in lo[2]..=hi[2] {
                        g.cells.entry([i, j, k]).or_default().push(ti as u32);
                    }
                }
            }
        }
        g
    }

    /// The grid's cell edge (twice the median triangle edge).
    pub fn cell(&self) -> f64 {
        self.cell
    }

    fn key(&self, p: V) -> [i64; 3] {
        p.map(|v| (v / self.cell).floor() as i64)
    }

    /// Distance from `p` to the nearest triangle: shells of cells around `p`'s cell until no
    /// unvisited cell can hold a nearer one (a triangle not met in shells `0..=r` is at least
    /// `r·cell` away), the nearest met so far past `max_shell` shells (`None`: none met).
    pub fn distance(&self, p: V, max_shell: i64) -> Option<f64> {
        let p = sub(p, self.origin);
        let c = self.key(p);
        let mut best = f64::INFINITY;
        for r in 0..=max_shell {
            for i in -r..=r {
                for j in -r..=r {
                    for k in -r..=r {
                        if i.abs().max(j.abs()).max(k.abs()) != r {
                            continue;
                        }
                        if let Some(ts) = self.cells.get(&[c[0] + i, c[1] + j, c[2] + k]) {
                            for &t in ts {
                                let [a, b, cc] = self.tris[t as usize].map(|v| self.pos[v as usize]);
                                best = best.min(dist2_triangle(p, a, b, cc));
                            }
                        }
                    }
                }
            }
            // Every cell within Chebyshev distance r of p's cell is visited, so any other
            // triangle lies wholly outside a cube whose faces are ≥ r·cell from p.
            if best.sqrt() <= r as f64 * self.cell {
                return Some(best.sqrt());
            }
        }
        best.is_finite().then(|| best.sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::knn::Rng;

    #[test]
    fn grid_distances_are_the_nearest_triangles_exactly() {
        // A coarse closed mesh (an octahedron subdivided once onto the unit sphere) and points
        // inside, on, near and far from it: the grid's answer is the brute-force minimum.
        let mut pos: Vec<V> = vec![[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]];
        let faces = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]];
        let mut tris = Vec::new();
        for f in faces {
            let m: Vec<u32> = (0..3)
                .map(|e| {
                    let (a, b) = (pos[f[e] as usize], pos[f[(e + 1) % 3] as usize]);
                    let mid = [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2])];
                    let n = dot(mid, mid).sqrt();
                    pos.push(mid.map(|v| v / n + 100.0));
                    (pos.len() - 1) as u32
                })
                .collect();
            tris.extend([[f[0], m[0], m[2]], [m[0], f[1], m[1]], [m[2], m[1], f[2]], [m[0], m[1], m[2]]]);
        }
        // The octahedron's corners shifted as the midpoints were: far from the origin, as
        // world coordinates are.
        for p in pos.iter_mut().take(6) {
            *p = p.map(|v| v + 100.0);
        }
        let mesh = TriMesh { positions: pos.clone(), triangles: tris.clone() };
        let g = MeshDistance::new(&mesh);
        let mut rng = Rng(7);
        let mut u = || rng.next_u64() as f64 / u64::MAX as f64;
        for i in 0..2000 {
            let s = [0.2, 1.0, 1.02, 3.0][i % 4];
            let p = [0, 1, 2].map(|_| 100.0 + s * (2.0 * u() - 1.0));
            let brute = tris
                .iter()
                .map(|t| dist2_triangle(p, pos[t[0] as usize], pos[t[1] as usize], pos[t[2] as usize]))
                .fold(f64::INFINITY, f64::min)
                .sqrt();
            let got = g.distance(p, 64).expect("a triangle within 64 cells");
            assert!((got - brute).abs() <= 1e-9 * (1.0 + brute), "point {p:?}: grid {got}, brute force {brute}");
        }
        // A vertex is at distance 0; beyond the shell limit the nearest met so far (none: None).
        assert_eq!(g.distance(pos[7], 64), Some(0.0));
        assert_eq!(g.distance([1e6, 0.0, 0.0], 2), None);
    }
}
