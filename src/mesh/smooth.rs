//! A Gaussian low-pass of the field over the lattice (`mesh.smooth_sigma`, `recon`): each
//! lattice value becomes the weighted mean of the raw field over the (2r + 1)³ lattice points
//! around it.
//!
//! Why: the learned field is rough at the scale of the input's point spacing (its decoder and
//! patch neighbour sets switch as a query moves), and near the surface those wiggles cross zero:
//! bubbles of a few lattice points and small handles (BENCHMARKS.md, Meshing, session 38). A
//! low-pass over a point spacing or so removes them and moves the surface little (on the salted
//! sphere of `tests/mesh.rs`, 0.2 voxel at most). The raw field is evaluated once per lattice point (a cache), the
//! smoothed value of a point only when region growing asks for it, so the cost stays
//! proportional to the area: the band the growth visits, widened by r on each side.

use super::grid::{CellSet, SparseField};
use super::grow::{LatticeEval, OUTSIDE, evaluate_with};
use crate::error::MeshError;

/// Smoothed lattice values over a cache of raw ones.
pub struct LatticeSmoothing {
    /// Normalised weights of the offsets `-r ..= r` (the same along each axis).
    weights: Vec<f64>,
    /// The raw field's values, each lattice point evaluated once.
    raw: SparseField,
    domain: Option<([i64; 3], [i64; 3])>,
}

impl LatticeSmoothing {
    /// A low-pass of standard deviation `sigma_voxels` (in lattice steps), truncated at 2σ (at
    /// least one step); `None` when `sigma_voxels` is not positive. Points outside `domain`
    /// count as [`OUTSIDE`], as they do for the growth.
    pub fn new(sigma_voxels: f64, domain: Option<([i64; 3], [i64; 3])>) -> Option<LatticeSmoothing> {
        if !(sigma_voxels > 0.0 && sigma_voxels.is_finite()) {
            return None;
        }
        let r = (2.0 * sigma_voxels).ceil().max(1.0) as i64;
        let w: Vec<f64> = (-r..=r).map(|o| (-((o * o) as f64) / (2.0 * sigma_voxels * sigma_voxels)).exp()).collect();
        let sum: f64 = w.iter().sum();
        Some(LatticeSmoothing { weights: w.iter().map(|v| v / sum).collect(), raw: SparseField::default(), domain })
    }

    /// Raw field evaluations made so far (each lattice point at most once).
    pub fn raw_evaluations(&self) -> u64 {
        self.raw.len() as u64
    }

    /// The stencil's half-width r in lattice steps.
    pub fn radius(&self) -> i64 {
        (self.weights.len() / 2) as i64
    }

    fn in_domain(&self, p: [i64; 3]) -> bool {
        self.domain.is_none_or(|(lo, hi)| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]))
    }

    /// Every point of `pts` moved by `-r ..= r` along `axis`, sorted, without repeats.
    fn dilate(&self, pts: &[[i64; 3]], axis: usize) -> Vec<[i64; 3]> {
        let r = self.radius();
        // A bit set, not a vector of every shifted copy: the copies overlap almost entirely.
        let mut set = CellSet::default();
        for &p in pts {
            for o in -r..=r {
                let mut q = p;
                q[axis] += o;
                set.insert(q);
            }
        }
        set.sorted()
    }

    /// The weighted sum along `axis` around `p` of the values `get` gives.
    fn sum_along(&self, p: [i64; 3], axis: usize, get: &impl Fn([i64; 3]) -> f64) -> f32 {
        let r = self.radius();
        let mut s = 0.0;
        for (k, w) in self.weights.iter().enumerate() {
            let mut q = p;
            q[axis] += k as i64 - r;
            s += w * get(q);
        }
        s as f32
    }

    /// One pass along `axis`: the weighted sums at `at` of the values `get` gives.
    fn pass(&self, at: &[[i64; 3]], axis: usize, get: impl Fn([i64; 3]) -> f64) -> SparseField {
        let mut out = SparseField::default();
        for &p in at {
            out.set(p, self.sum_along(p, axis, &get));
        }
        out
    }

    /// The smoothed values of `pts` (appended to the cleared `out`, in `pts`' order). Raw values
    /// not cached yet are evaluated first through `raw_eval`, sorted, in batches of `batch`.
    /// Each value depends only on the raw field around its point, not on the batch.
    pub fn eval(&mut self, pts: &[[i64; 3]], raw_eval: &mut LatticeEval<'_>, batch: usize, out: &mut Vec<f32>) -> Result<(), MeshError> {
        out.clear();
        // Passes run x, then y, then z; each needs the previous one's values on a wider set.
        let s1 = self.dilate(pts, 2);
        let s2 = self.dilate(&s1, 1);
        let s3 = self.dilate(&s2, 0);
        let mut pending: Vec<[i64; 3]> = s3.into_iter().filter(|&p| self.in_domain(p) && self.raw.get(p).is_none()).collect();
        evaluate_with(&mut pending, raw_eval, &mut self.raw, batch)?;
        let raw = |p: [i64; 3]| if self.in_domain(p) { self.raw.get(p).map_or(OUTSIDE as f64, f64::from) } else { OUTSIDE as f64 };
        let t1 = self.pass(&s2, 0, raw);
        let t2 = self.pass(&s1, 1, |p| t1.get(p).map_or(OUTSIDE as f64, f64::from));
        let t2 = |p| t2.get(p).map_or(OUTSIDE as f64, f64::from);
        out.extend(pts.iter().map(|&p| self.sum_along(p, 2, &t2)));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The smoothed value of a point equals the direct (2r + 1)³ weighted sum, whatever the
    /// batches, and every raw point is evaluated once.
    #[test]
    fn separable_passes_equal_the_direct_sum_and_raw_points_are_evaluated_once() {
        let f = |p: [i64; 3]| ((p[0] * 7 + p[1] * 13 + p[2] * 29) % 17) as f32 - 8.0 + 0.1 * p[0] as f32;
        let mut s = LatticeSmoothing::new(0.8, Some(([-20; 3], [20; 3]))).unwrap();
        assert_eq!(s.radius(), 2);
        let mut seen = std::collections::HashSet::new();
        let mut twice = 0;
        let mut raw_eval = |pts: &[[i64; 3]], out: &mut Vec<f32>| {
            out.clear();
            for &p in pts {
                twice += usize::from(!seen.insert(p));
                out.push(f(p));
            }
            Ok(())
        };
        let a: Vec<[i64; 3]> = (0..40).map(|i| [i % 7 - 3, i / 7 - 2, 18 + i % 3]).collect();
        let b: Vec<[i64; 3]> = (0..40).map(|i| [i % 5, i % 7, 17 + i % 4]).collect();
        let mut va = Vec::new();
        let mut vb = Vec::new();
        s.eval(&a, &mut raw_eval, 7, &mut va).unwrap();
        s.eval(&b, &mut raw_eval, 1000, &mut vb).unwrap();
        let w = s.weights.clone();
        let direct = |p: [i64; 3]| {
            let mut sum = 0.0f64;
            for (i, wi) in w.iter().enumerate() {
                for (j, wj) in w.iter().enumerate() {
                    for (k, wk) in w.iter().enumerate() {
                        let q = [p[0] + i as i64 - 2, p[1] + j as i64 - 2, p[2] + k as i64 - 2];
                        let v = if q.iter().all(|&c| (-20..=20).contains(&c)) { f(q) as f64 } else { OUTSIDE as f64 };
                        sum += wi * wj * wk * v;
                    }
                }
            }
            sum
        };
        for (p, v) in a.iter().zip(&va).chain(b.iter().zip(&vb)) {
            assert!((*v as f64 - direct(*p)).abs() < 1e-4, "{p:?}: {v} against {}", direct(*p));
        }
        // The same point asked again, alone, gives the same bits.
        let mut again = Vec::new();
        s.eval(&a[..1], &mut raw_eval, 3, &mut again).unwrap();
        assert_eq!(again[0].to_bits(), va[0].to_bits());
        assert_eq!(twice, 0, "a raw point evaluated twice");
        assert_eq!(s.raw_evaluations() as usize, seen.len());
    }

    #[test]
    fn no_smoothing_without_a_positive_sigma() {
        assert!(LatticeSmoothing::new(0.0, None).is_none());
        assert!(LatticeSmoothing::new(f64::NAN, None).is_none());
        assert_eq!(LatticeSmoothing::new(0.3, None).unwrap().radius(), 1);
    }
}
