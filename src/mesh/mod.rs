//! Meshing: the global lattice, region growing over an occupancy field, marching cubes with
//! edge-keyed vertices, edge refinement, component cleanup, validation, mesh files, point-to-mesh
//! distances.
//!
//! Sign rule everywhere: a field value `f ≥ 0` is outside, `f < 0` inside (PPSurf's logit
//! difference `logit_out − logit_in`), so exact zeros are never ambiguous.

pub mod analytic;
pub mod distance;
pub mod grid;
pub mod grow;
pub mod meshio;
pub mod smooth;
pub mod support;
pub mod tables;
pub mod topology;
pub mod validate;
pub mod visibility;

use crate::error::MeshError;

/// A triangle mesh in world coordinates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub positions: Vec<[f64; 3]>,
    /// Triangles, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

/// A scalar field to mesh: `f ≥ 0` outside. Implementations evaluate whole batches, because each
/// evaluation of the learned model is a network pass and batching is what makes it affordable.
pub trait Occupancy {
    /// Evaluates the field at `points` (world coordinates), appending one value per point to `out`
    /// (cleared first).
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError>;
}

/// The global lattice: point `(i, j, k)` sits at `origin + h · (i, j, k)`. Integer indices are
/// `i64`, so every tile of a run shares one lattice and seams are exact.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Lattice {
    /// World position of lattice point (0, 0, 0).
    pub origin: [f64; 3],
    /// Voxel size.
    pub h: f64,
}

impl Lattice {
    /// World position of a lattice point.
    #[inline]
    pub fn world(&self, p: [i64; 3]) -> [f64; 3] {
        [self.origin[0] + self.h * p[0] as f64, self.origin[1] + self.h * p[1] as f64, self.origin[2] + self.h * p[2] as f64]
    }

    /// The cell containing a world point (cell `c` spans lattice points `c ..= c + 1`).
    #[inline]
    pub fn cell_of(&self, w: [f64; 3]) -> [i64; 3] {
        [0, 1, 2].map(|a| ((w[a] - self.origin[a]) / self.h).floor() as i64)
    }
}

/// Lowest and highest coordinate per axis of `points` (infinities for none).
#[inline]
pub fn bounds<'a>(points: impl IntoIterator<Item = &'a [f64; 3]>) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// Signed volume of the tetrahedron of triangle `t` and apex `o` (summed over a closed mesh: its
/// volume, the same for any `o`; `o` near the mesh keeps the products exact enough).
pub fn tet_volume(t: [[f64; 3]; 3], o: [f64; 3]) -> f64 {
    let [a, b, c] = t.map(|p| [p[0] - o[0], p[1] - o[1], p[2] - o[2]]);
    (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])) / 6.0
}

impl TriMesh {
    /// Writes the mesh as binary PLY (atomic).
    pub fn write_ply(&self, path: &std::path::Path, opts: crate::io::ply_writer::PlyWriteOptions) -> Result<(), crate::error::WriteError> {
        self.write_ply_colored(path, opts, None)
    }

    /// Writes the mesh as binary PLY (atomic), with one colour per vertex when given.
    pub fn write_ply_colored(
        &self,
        path: &std::path::Path,
        mut opts: crate::io::ply_writer::PlyWriteOptions,
        colors: Option<&[[u8; 3]]>,
    ) -> Result<(), crate::error::WriteError> {
        opts.colors = colors.is_some();
        let mut w = crate::io::ply_writer::PlyMeshWriter::create(path, opts)?;
        for (i, p) in self.positions.iter().enumerate() {
            w.push_vertex(*p, colors.and_then(|c| c.get(i).copied()))?;
        }
        for t in &self.triangles {
            w.push_face(*t)?;
        }
        w.finish()
    }

    /// Connected components by shared vertices: one id per triangle, dense from 0 in the order
    /// of each component's first triangle (so the ids are deterministic).
    pub fn triangle_components(&self) -> Vec<u32> {
        let mut parent: Vec<u32> = (0..self.positions.len() as u32).collect();
        fn find(p: &mut [u32], mut x: u32) -> u32 {
            while p[x as usize] != x {
                p[x as usize] = p[p[x as usize] as usize];
                x = p[x as usize];
            }
            x
        }
        for t in &self.triangles {
            for k in 1..3 {
                let (a, b) = (find(&mut parent, t[0]), find(&mut parent, t[k]));
                if a != b {
                    parent[b as usize] = a;
                }
            }
        }
        let mut ids: rustc_hash::FxHashMap<u32, u32> = rustc_hash::FxHashMap::default();
        self.triangles
            .iter()
            .map(|t| {
                let root = find(&mut parent, t[0]);
                let n = ids.len() as u32;
                *ids.entry(root).or_insert(n)
            })
            .collect()
    }

    /// The triangles `keep` selects (by index), with the vertices they use renumbered in
    /// first-use order (deterministic).
    pub fn retain_triangles(self, keep: impl Fn(usize) -> bool) -> TriMesh {
        let mut remap = vec![u32::MAX; self.positions.len()];
        let mut out = TriMesh::default();
        for (i, t) in self.triangles.iter().enumerate() {
            if !keep(i) {
                continue;
            }
            let nt = t.map(|v| {
                if remap[v as usize] == u32::MAX {
                    remap[v as usize] = out.positions.len() as u32;
                    out.positions.push(self.positions[v as usize]);
                }
                remap[v as usize]
            });
            out.triangles.push(nt);
        }
        out
    }

    /// Signed volume of each component (`comps`: the ids of [`TriMesh::triangle_components`],
    /// `n` of them), each summed about the mesh's first vertex.
    pub fn component_volumes(&self, comps: &[u32], n: usize) -> Vec<f64> {
        let o = self.positions.first().copied().unwrap_or([0.0; 3]);
        let mut vol = vec![0f64; n];
        for (t, &c) in self.triangles.iter().zip(comps) {
            vol[c as usize] += tet_volume(t.map(|v| self.positions[v as usize]), o);
        }
        vol
    }

    /// Signed volume (positive for an outward-oriented closed mesh).
    pub fn signed_volume(&self) -> f64 {
        let o = self.positions.first().copied().unwrap_or([0.0; 3]);
        self.triangles.iter().map(|t| tet_volume(t.map(|i| self.positions[i as usize]), o)).sum()
    }
}
