//! The paper's metrics (reference/ppsurf.md §4): Chamfer distance ×100 (100k area-uniform
//! samples per mesh, mean of nearest-neighbour distances over both directions), volumetric IoU
//! and F1 (100k uniform points in [−0.5, 0.5]³ with seed 42, robust inside test), normal error
//! (mean angle in radians between each reconstruction sample's face normal and its nearest GT
//! sample's, orientation-sensitive), plus topology from the validator.

use rayon::prelude::*;
use serde::Serialize;

use crate::mesh::TriMesh;
use crate::mesh::validate::{InsideTester, validate};
use crate::model::knn::{Knn, Rng};

/// Metric results.
#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    /// Chamfer distance × 100 (−1 for an empty mesh).
    pub chamfer_x100: f64,
    /// Volumetric IoU.
    pub iou: f64,
    /// Volumetric F1 (positive = inside), no distance threshold.
    pub f1: f64,
    /// Mean normal angle (radians).
    pub normal_error: f64,
    /// Reconstruction closed.
    pub closed: bool,
    /// Reconstruction edge- and vertex-manifold.
    pub manifold: bool,
    /// Components.
    pub components: usize,
    /// Genus (closed meshes).
    pub genus: Option<i64>,
}

/// Area-uniform samples with their face normals.
pub fn sample_surface(mesh: &TriMesh, n: usize, seed: u64) -> (Vec<[f32; 3]>, Vec<[f64; 3]>) {
    let mut cum = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0;
    let mut normals = Vec::with_capacity(mesh.triangles.len());
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|v| mesh.positions[v as usize]);
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let w = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let cr = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
        let len = (cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]).sqrt();
        total += 0.5 * len;
        cum.push(total);
        normals.push(if len > 0.0 { cr.map(|x| x / len) } else { [0.0; 3] });
    }
    let mut rng = Rng(seed);
    let mut pts = Vec::with_capacity(n);
    let mut nrm = Vec::with_capacity(n);
    if total <= 0.0 {
        return (pts, nrm);
    }
    for _ in 0..n {
        let r = rng.f64() * total;
        let f = cum.partition_point(|&c| c < r).min(cum.len() - 1);
        let [a, b, c] = mesh.triangles[f].map(|v| mesh.positions[v as usize]);
        let (mut s, mut t) = (rng.f64(), rng.f64());
        if s + t > 1.0 {
            s = 1.0 - s;
            t = 1.0 - t;
        }
        pts.push([0, 1, 2].map(|k| (a[k] + s * (b[k] - a[k]) + t * (c[k] - a[k])) as f32));
        nrm.push(normals[f]);
    }
    (pts, nrm)
}

fn nearest(from: &[[f32; 3]], to: &[[f32; 3]]) -> (Vec<f64>, Vec<u32>) {
    let tree = Knn::new(to);
    let mut idx = Vec::new();
    tree.knn(from, 1, &mut idx);
    let d = from.par_iter().zip(idx.par_iter()).map(|(p, &i)| {
        let q = to[i as usize];
        (((p[0] - q[0]) as f64).powi(2) + ((p[1] - q[1]) as f64).powi(2) + ((p[2] - q[2]) as f64).powi(2)).sqrt()
    });
    (d.collect(), idx)
}

/// All metrics of `rec` against `gt` with `n` samples (100,000 in the paper's tables).
pub fn evaluate(rec: &TriMesh, gt: &TriMesh, n: usize) -> Metrics {
    let report = validate(rec);
    let (ps_rec, n_rec) = sample_surface(rec, n, 1);
    let (ps_gt, n_gt) = sample_surface(gt, n, 2);
    let (chamfer_x100, normal_error) = if ps_rec.is_empty() || ps_gt.is_empty() {
        (-1.0, std::f64::consts::PI)
    } else {
        let (d1, idx) = nearest(&ps_rec, &ps_gt);
        let (d2, _) = nearest(&ps_gt, &ps_rec);
        let cd = (d1.iter().sum::<f64>() + d2.iter().sum::<f64>()) / (d1.len() + d2.len()) as f64;
        let ne = n_rec.iter().zip(&idx).map(|(a, &i)| {
            let b = n_gt[i as usize];
            (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).clamp(-1.0, 1.0).acos()
        });
        (cd * 100.0, ne.sum::<f64>() / n_rec.len() as f64)
    };
    // Volumetric points: uniform in the unit cube, fixed seed.
    let mut rng = Rng(42);
    let vol: Vec<[f64; 3]> = (0..n).map(|_| [rng.f64() - 0.5, rng.f64() - 0.5, rng.f64() - 0.5]).collect();
    let (tr, tg) = (InsideTester::new(rec), InsideTester::new(gt));
    let labels: Vec<(bool, bool)> = vol.par_iter().map(|&p| (tr.inside(p), tg.inside(p))).collect();
    let (mut tp, mut fp, mut fn_) = (0usize, 0usize, 0usize);
    for &(r, g) in &labels {
        match (r, g) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fn_ += 1,
            _ => {}
        }
    }
    let union = tp + fp + fn_;
    let iou = if union == 0 { 0.0 } else { tp as f64 / union as f64 };
    let f1 = if tp == 0 { 0.0 } else { 2.0 * tp as f64 / (2 * tp + fp + fn_) as f64 };
    Metrics {
        chamfer_x100,
        iou,
        f1,
        normal_error,
        closed: report.closed,
        manifold: report.edge_manifold && report.vertex_manifold,
        components: report.components,
        genus: report.genus,
    }
}
