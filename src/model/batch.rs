//! Turning point clouds and queries into network inputs: encoder levels and their neighbour
//! sets, decoder neighbours and local patches (CPU, rayon), then tensors for a batch.

use burn::tensor::{Device, Int, Tensor, TensorData};
use rayon::prelude::*;

pub use super::knn::Knn;
use super::knn::{Rng, grid_subsample};
use super::net::{EncoderInput, Neigh, NetConfig};

/// One shape (or tile) with its queries, in the model frame.
#[derive(Debug, Clone, Default)]
pub struct Sample {
    /// The full cloud (patches come from it).
    pub points: Vec<[f32; 3]>,
    /// Query points.
    pub queries: Vec<[f32; 3]>,
    /// 1 = inside, 0 = outside (training only).
    pub labels: Vec<u8>,
}

/// Encoder structure of one cloud subsample (local indices).
#[derive(Debug, Clone)]
pub struct EncoderPrep {
    /// Points per level.
    pub levels: Vec<Vec<[f32; 3]>>,
    /// Same-level neighbours `[N_l · k]`.
    pub same: Vec<Vec<u32>>,
    /// Down neighbours into level l-1, `[N_l · k]`.
    pub down: Vec<Vec<u32>>,
    /// Nearest level-l point of each level-(l-1) point.
    pub up: Vec<Vec<u32>>,
}

/// Indices of exactly `n` points: a grid subsample, or all points plus random repeats.
pub fn subsample_exact(points: &[[f32; 3]], n: usize, rng: &mut Rng) -> Vec<u32> {
    if points.len() >= n {
        grid_subsample(points, n, rng)
    } else {
        let mut v: Vec<u32> = (0..points.len() as u32).collect();
        while v.len() < n {
            v.push(rng.below(points.len()) as u32);
        }
        v
    }
}

/// Builds the level hierarchy and neighbour sets for one encoder input of `sub` points.
///
/// Each level is a subset of the one below it (`grid_subsample` picks indices, ascending), and
/// a search's answer depends only on the tree and the query's position (the `k` nearest by
/// (squared distance, index)), so two of the three searches per level are read off the
/// same-level neighbours below instead of searched (they were 35–40 % of the preparation of a
/// 65k-point pass, `bench_encoder`):
/// - down: the `k` nearest in level l-1 of a level-l point are that point's own row of level
///   l-1's same-level neighbours (the same query on the same tree);
/// - up: the nearest level-l point of a level-(l-1) point is the first level-l member of its
///   same-level row (any nearer level-l point, or one as near with a smaller index, would be
///   a level-(l-1) point ahead of it in that row); a row without one (rare: a quarter of the
///   points are members) is searched as before.
///
/// The result is the same as searching each set (`tests/knn.rs` compares them).
pub fn prepare_encoder(sub: Vec<[f32; 3]>, cfg: &NetConfig, rng: &mut Rng) -> EncoderPrep {
    let sizes = cfg.level_sizes(sub.len());
    let mut levels = vec![sub];
    // Per level above 0: the indices into the level below of its points (ascending).
    let mut picks = Vec::with_capacity(sizes.len().saturating_sub(1));
    for &s in &sizes[1..] {
        let prev = levels.last().expect("level 0 exists");
        let idx = grid_subsample(prev, s, rng);
        levels.push(idx.iter().map(|&i| prev[i as usize]).collect());
        picks.push(idx);
    }
    let trees: Vec<Knn> = levels.iter().map(|l| Knn::new(l)).collect();
    let k = cfg.k_conv;
    let mut same = Vec::with_capacity(levels.len());
    let mut down = Vec::with_capacity(picks.len());
    let mut up = Vec::with_capacity(picks.len());
    for l in 0..levels.len() {
        let mut v = Vec::new();
        trees[l].knn(&levels[l], k, &mut v);
        same.push(v);
        if l > 0 {
            let below: &[u32] = &same[l - 1];
            let row = |i: usize| &below[i * k..(i + 1) * k];
            let pick = &picks[l - 1];
            down.push(pick.iter().flat_map(|&i| row(i as usize)).copied().collect());
            // Rank in level l of each level-(l-1) point (u32::MAX: not a member).
            let mut rank = vec![u32::MAX; levels[l - 1].len()];
            for (r, &i) in pick.iter().enumerate() {
                rank[i as usize] = r as u32;
            }
            let mut u: Vec<u32> = (0..rank.len())
                .into_par_iter()
                .map(|i| row(i).iter().map(|&j| rank[j as usize]).find(|&r| r != u32::MAX).unwrap_or(u32::MAX))
                .collect();
            let missing: Vec<usize> = (0..u.len()).filter(|&i| u[i] == u32::MAX).collect();
            if !missing.is_empty() {
                let q: Vec<[f32; 3]> = missing.iter().map(|&i| levels[l - 1][i]).collect();
                let mut found = Vec::new();
                trees[l].knn(&q, 1, &mut found);
                for (&i, &f) in missing.iter().zip(&found) {
                    u[i] = f;
                }
            }
            up.push(u);
        }
    }
    EncoderPrep { levels, same, down, up }
}

/// Decoder neighbours and local patches of a set of queries.
#[derive(Debug, Clone, Default)]
pub struct QueryPrep {
    /// Decoder neighbour rows into the encoded points `[Q · k_decoder]`.
    pub dec_idx: Vec<u32>,
    /// Query − neighbour `[Q · k_decoder]`.
    pub dec_off: Vec<[f32; 3]>,
    /// Normalised patch points `[Q · k_patch]` (centred on the query, farthest at radius 1).
    pub patches: Vec<[f32; 3]>,
}

/// Normalised 50-NN (k_patch) patches of `queries` in the full cloud.
pub fn patches(tree: &Knn, cloud: &[[f32; 3]], queries: &[[f32; 3]], k: usize, out: &mut Vec<[f32; 3]>) {
    let mut idx = Vec::new();
    tree.knn(queries, k, &mut idx);
    out.clear();
    out.resize(queries.len() * k, [0.0; 3]);
    out.par_chunks_mut(k).zip(idx.par_chunks(k)).zip(queries.par_iter()).for_each(|((row, ids), q)| {
        let mut r2 = 0f32;
        for (o, &i) in row.iter_mut().zip(ids) {
            let p = cloud[i as usize];
            *o = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
            r2 = r2.max(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]);
        }
        let r = r2.sqrt();
        let s = if r > 0.0 { 1.0 / r } else { 1.0 };
        for o in row.iter_mut() {
            *o = o.map(|c| c * s);
        }
    });
}

/// Decoder neighbours of `queries` among `encoded` points.
pub fn decoder_neighbours(tree: &Knn, encoded: &[[f32; 3]], queries: &[[f32; 3]], k: usize, idx: &mut Vec<u32>, off: &mut Vec<[f32; 3]>) {
    tree.knn(queries, k, idx);
    off.clear();
    off.resize(queries.len() * k, [0.0; 3]);
    off.par_chunks_mut(k).zip(idx.par_chunks(k)).zip(queries.par_iter()).for_each(|((row, ids), q)| {
        for (o, &i) in row.iter_mut().zip(ids) {
            let p = encoded[i as usize];
            *o = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
        }
    });
}

/// Decoder neighbours and normalised patches of `queries` in one cloud from a single search of
/// `max(kd, kp)` neighbours: both sets are nearest-first prefixes of it, so this equals
/// [`decoder_neighbours`] followed by [`patches`] on the same tree at half the search cost
/// (inference takes both from the full cloud; the CPU profile has `kd == kp`).
pub fn query_inputs(tree: &Knn, cloud: &[[f32; 3]], queries: &[[f32; 3]], (kd, kp): (usize, usize), all: &mut Vec<u32>, q: &mut QueryPrep) {
    let k = kd.max(kp);
    tree.knn(queries, k, all);
    q.dec_idx.clear();
    q.dec_idx.resize(queries.len() * kd, 0);
    q.dec_off.clear();
    q.dec_off.resize(queries.len() * kd, [0.0; 3]);
    q.patches.clear();
    q.patches.resize(queries.len() * kp, [0.0; 3]);
    if k == 0 {
        return;
    }
    q.dec_idx
        .par_chunks_mut(kd.max(1))
        .zip(q.dec_off.par_chunks_mut(kd.max(1)))
        .zip(q.patches.par_chunks_mut(kp.max(1)))
        .zip(all.par_chunks(k))
        .zip(queries.par_iter())
        .for_each(|((((di, doff), pat), ids), qp)| {
            for ((d, o), &i) in di.iter_mut().zip(doff.iter_mut()).zip(&ids[..kd]) {
                let p = cloud[i as usize];
                *d = i;
                *o = [qp[0] - p[0], qp[1] - p[1], qp[2] - p[2]];
            }
            let mut r2 = 0f32;
            for (o, &i) in pat.iter_mut().zip(&ids[..kp]) {
                let p = cloud[i as usize];
                *o = [p[0] - qp[0], p[1] - qp[1], p[2] - qp[2]];
                r2 = r2.max(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]);
            }
            let r = r2.sqrt();
            let s = if r > 0.0 { 1.0 / r } else { 1.0 };
            for o in pat.iter_mut() {
                *o = o.map(|c| c * s);
            }
        });
}

/// A training item: the encoder subsample and the query inputs (decoder neighbours among the
/// subsample, as the reference trains).
pub fn prepare_training(sample: &Sample, cfg: &NetConfig, seed: u64) -> (EncoderPrep, QueryPrep) {
    let mut rng = Rng(seed);
    let idx = subsample_exact(&sample.points, cfg.subsample, &mut rng);
    let sub: Vec<[f32; 3]> = idx.iter().map(|&i| sample.points[i as usize]).collect();
    let enc = prepare_encoder(sub, cfg, &mut rng);
    let mut q = QueryPrep::default();
    let sub_tree = Knn::new(&enc.levels[0]);
    decoder_neighbours(&sub_tree, &enc.levels[0], &sample.queries, cfg.k_decoder, &mut q.dec_idx, &mut q.dec_off);
    let full_tree = Knn::new(&sample.points);
    patches(&full_tree, &sample.points, &sample.queries, cfg.k_patch, &mut q.patches);
    (enc, q)
}

fn f3(v: &[[f32; 3]], shape: [usize; 3], device: &Device) -> Tensor<3> {
    let flat: Vec<f32> = v.iter().flat_map(|p| p.iter().copied()).collect();
    Tensor::from_data(TensorData::new(flat, shape), device)
}

fn ints(v: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}

/// Stacks encoder inputs of equal sizes into one batch (global row indices).
pub fn encoder_batch(preps: &[&EncoderPrep], device: &Device) -> EncoderInput {
    let b = preps.len();
    let nl = preps[0].levels.len();
    let sizes: Vec<usize> = preps[0].levels.iter().map(Vec::len).collect();
    let mut points = Vec::new();
    let mut same = Vec::new();
    let mut down = Vec::new();
    let mut up = Vec::new();
    for l in 0..nl {
        let all: Vec<[f32; 3]> = preps.iter().flat_map(|p| p.levels[l].iter().copied()).collect();
        let pts = f3(&all, [b, sizes[l], 3], device);
        let (nl_cur, nl_prev) = (sizes[l], if l > 0 { sizes[l - 1] } else { 0 });
        let k = preps[0].same[l].len() / nl_cur;
        let idx: Vec<i64> =
            preps.iter().enumerate().flat_map(|(bi, p)| p.same[l].iter().map(move |&i| (bi * nl_cur) as i64 + i as i64)).collect();
        same.push(Neigh { support: pts.clone(), idx: ints(idx, device), k });
        if l > 0 {
            let idx: Vec<i64> =
                preps.iter().enumerate().flat_map(|(bi, p)| p.down[l - 1].iter().map(move |&i| (bi * nl_prev) as i64 + i as i64)).collect();
            down.push(Neigh { support: pts.clone(), idx: ints(idx, device), k });
            let idx: Vec<i64> =
                preps.iter().enumerate().flat_map(|(bi, p)| p.up[l - 1].iter().map(move |&i| (bi * nl_cur) as i64 + i as i64)).collect();
            up.push(ints(idx, device));
        }
        points.push(pts);
    }
    EncoderInput { points, same, down, up }
}

/// Query tensors of a batch: decoder rows (global into `[B · N0]`), offsets, patches.
pub fn query_batch(queries: &[&QueryPrep], n0: usize, cfg: &NetConfig, device: &Device) -> (Tensor<1, Int>, Tensor<3>, Tensor<3>) {
    let idx: Vec<i64> =
        queries.iter().enumerate().flat_map(|(bi, q)| q.dec_idx.iter().map(move |&i| (bi * n0) as i64 + i as i64)).collect();
    let nq: usize = queries.iter().map(|q| q.dec_idx.len() / cfg.k_decoder).sum();
    let off: Vec<[f32; 3]> = queries.iter().flat_map(|q| q.dec_off.iter().copied()).collect();
    let pat: Vec<[f32; 3]> = queries.iter().flat_map(|q| q.patches.iter().copied()).collect();
    (ints(idx, device), f3(&off, [nq, cfg.k_decoder, 3], device), f3(&pat, [nq, cfg.k_patch, 3], device))
}
