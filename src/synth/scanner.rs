//! Virtual time-of-flight scanner after the Points2Surf/BlenSor recipe (DESIGN.md §4):
//! 176×144 rays over 43.6°×34.6°, 5–30 scans from random poses about 4 units away, Gaussian
//! range noise σ·L. Rays are sphere-traced against the solid's signed-distance bound.

use super::shapes::{Solid, random_rotation};
use crate::model::knn::Rng;

/// Scanner settings.
#[derive(Debug, Clone)]
pub struct ScanConfig {
    /// Rays per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Horizontal field of view (degrees).
    pub fov_x_deg: f64,
    /// Vertical field of view (degrees).
    pub fov_y_deg: f64,
    /// Scans per object, inclusive range.
    pub scans: (usize, usize),
    /// Range noise σ in object units, uniform in this range per object.
    pub noise: (f64, f64),
    /// Camera distance, uniform in this range.
    pub distance: (f64, f64),
}

impl Default for ScanConfig {
    fn default() -> Self {
        ScanConfig { width: 176, height: 144, fov_x_deg: 43.6, fov_y_deg: 34.6, scans: (5, 30), noise: (0.0, 0.05), distance: (3.0, 5.0) }
    }
}

fn norm(v: [f64; 3]) -> [f64; 3] {
    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-300);
    v.map(|c| c / l)
}

/// First hit of the ray `o + t·d` (unit d) with the solid inside the ball of radius `bound`.
pub fn trace(s: &Solid, o: [f64; 3], d: [f64; 3], bound: f64, max_t: f64) -> Option<f64> {
    // Entry into the bounding ball.
    let b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2];
    let c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - bound * bound;
    let disc = b * b - c;
    if disc < 0.0 {
        return None;
    }
    let (t0, t1) = (-b - disc.sqrt(), -b + disc.sqrt());
    let mut t = t0.max(0.0);
    let end = t1.min(max_t);
    for _ in 0..256 {
        if t > end {
            return None;
        }
        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        let dist = s.sdf(p);
        if dist < 1e-6 {
            return Some(t);
        }
        t += dist.max(1e-5) * 0.95;
    }
    None
}

/// Scans the solid (assumed within the ball of radius `bound` around the origin). Returns noisy
/// hits and their noise-free positions.
pub fn scan(s: &Solid, bound: f64, cfg: &ScanConfig, rng: &mut Rng) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    scan_with(|o, d| trace(s, o, d, bound, 10.0), cfg, rng)
}

/// The scanner over any ray caster `hit(origin, unit direction) -> distance` (an object near the
/// origin, about unit size).
pub fn scan_with(
    hit: impl Fn([f64; 3], [f64; 3]) -> Option<f64> + Sync,
    cfg: &ScanConfig,
    rng: &mut Rng,
) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let n_scans = cfg.scans.0 + rng.below(cfg.scans.1 - cfg.scans.0 + 1);
    let sigma = cfg.noise.0 + (cfg.noise.1 - cfg.noise.0) * rng.f64();
    let mut noisy = Vec::new();
    let mut clean = Vec::new();
    let (tx, ty) = ((cfg.fov_x_deg.to_radians() / 2.0).tan(), (cfg.fov_y_deg.to_radians() / 2.0).tan());
    for _ in 0..n_scans {
        let rot = random_rotation(rng);
        let dist = cfg.distance.0 + (cfg.distance.1 - cfg.distance.0) * rng.f64();
        // Camera frame: forward = -z of the rotation's third column, looking at a point near 0.
        let fwd = rot[2].map(|v| -v);
        let eye = rot[2].map(|v| v * dist);
        let aim = [(rng.f64() - 0.5) * 0.2, (rng.f64() - 0.5) * 0.2, (rng.f64() - 0.5) * 0.2];
        let fwd = norm([aim[0] - eye[0] + fwd[0] * 0.0, aim[1] - eye[1], aim[2] - eye[2]]);
        let right = norm(cross(fwd, rot[1]));
        let up = cross(right, fwd);
        for j in 0..cfg.height {
            let v = (2.0 * (j as f64 + 0.5) / cfg.height as f64 - 1.0) * ty;
            for i in 0..cfg.width {
                let u = (2.0 * (i as f64 + 0.5) / cfg.width as f64 - 1.0) * tx;
                let d = norm([fwd[0] + u * right[0] + v * up[0], fwd[1] + u * right[1] + v * up[1], fwd[2] + u * right[2] + v * up[2]]);
                if let Some(t) = hit(eye, d).filter(|&t| t <= 10.0) {
                    let tn = t + sigma * rng.normal();
                    clean.push([eye[0] + t * d[0], eye[1] + t * d[1], eye[2] + t * d[2]]);
                    noisy.push([eye[0] + tn * d[0], eye[1] + tn * d[1], eye[2] + tn * d[2]]);
                }
            }
        }
    }
    (noisy, clean)
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
