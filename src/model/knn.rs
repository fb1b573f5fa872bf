//! Neighbour searches (kiddo k-d tree, rayon-parallel) and grid subsampling for the encoder.

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// A k-d tree over f32 points in the model frame.
pub struct Knn {
    tree: ImmutableKdTree<f32, 3>,
    len: usize,
}

impl Knn {
    /// Builds the tree.
    pub fn new(points: &[[f32; 3]]) -> Knn {
        // An empty slice cannot build a tree; callers never search an empty cloud, but keep a
        // one-point dummy so construction itself never fails.
        let tree =
            if points.is_empty() { ImmutableKdTree::new_from_slice(&[[0.0f32; 3]]) } else { ImmutableKdTree::new_from_slice(points) };
        Knn { tree: tree.expect("k-d tree construction from finite points"), len: points.len() }
    }

    /// The `k` nearest points of each query (nearest first), `k` clamped to the cloud size and
    /// padded by repeating the last neighbour when the cloud is smaller. Row-major `[q, k]`.
    pub fn knn(&self, queries: &[[f32; 3]], k: usize, out: &mut Vec<u32>) {
        out.clear();
        out.resize(queries.len() * k, 0);
        if self.len == 0 || k == 0 {
            return;
        }
        let kk = k.min(self.len);
        out.par_chunks_mut(k).zip(queries.par_iter()).for_each(|(row, q)| {
            let res = self.tree.query(q).nearest_n::<SquaredEuclidean<f32>>(NonZero::new(kk).expect("k > 0")).execute();
            for (j, r) in res.iter().enumerate() {
                row[j] = r.item;
            }
            let last = row[kk - 1];
            for v in row.iter_mut().skip(kk) {
                *v = last;
            }
        });
    }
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
            d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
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
    let n = points.len();
    let target = target.min(n).max(1.min(n));
    if target == n {
        return (0..n as u32).collect();
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let diag = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt().max(1e-12);
    let voxel = diag / (target as f32).sqrt();
    let mut order: Vec<u32> = (0..n as u32).collect();
    rng.shuffle(&mut order);
    let mut seen = rustc_hash::FxHashSet::default();
    let mut chosen = Vec::with_capacity(target);
    let mut rest = Vec::new();
    for &i in &order {
        let p = points[i as usize];
        let key = [0, 1, 2].map(|a| ((p[a] - lo[a]) / voxel) as i32);
        if seen.insert(key) { chosen.push(i) } else { rest.push(i) }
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
