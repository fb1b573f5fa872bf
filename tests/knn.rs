//! kiddo kNN equals brute force; grid subsampling gives exact counts.

use ppsurf_stream::model::knn::{Knn, Rng, grid_subsample, knn_brute};

#[test]
fn kiddo_knn_equals_brute_force() {
    let mut rng = Rng(3);
    for (n, k) in [(1usize, 1usize), (5, 3), (100, 16), (3000, 50), (2000, 64)] {
        let pts: Vec<[f32; 3]> = (0..n).map(|_| [rng.f64() as f32, rng.f64() as f32, rng.f64() as f32]).collect();
        let qs: Vec<[f32; 3]> = (0..200).map(|_| [rng.f64() as f32, rng.f64() as f32, rng.f64() as f32]).collect();
        let tree = Knn::new(&pts);
        let mut got = Vec::new();
        tree.knn(&qs, k, &mut got);
        let want = knn_brute(&pts, &qs, k);
        for (qi, w) in want.iter().enumerate() {
            let row = &got[qi * k..(qi + 1) * k];
            for (j, &(d, _)) in w.iter().enumerate() {
                let p = pts[row[j] as usize];
                let q = qs[qi];
                let dg = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                assert!((dg - d).abs() <= 1e-6, "n {n} k {k} query {qi} rank {j}: {dg} vs {d}");
            }
        }
    }
}

#[test]
fn grid_subsample_is_exact_and_unique() {
    let mut rng = Rng(4);
    let pts: Vec<[f32; 3]> = (0..10_000).map(|_| [rng.f64() as f32, rng.f64() as f32, (rng.f64() * 0.1) as f32]).collect();
    for target in [1usize, 39, 156, 2500, 9999, 10_000] {
        let idx = grid_subsample(&pts, target, &mut Rng(5));
        assert_eq!(idx.len(), target);
        let mut s = idx.clone();
        s.dedup();
        assert_eq!(s.len(), target, "duplicates at target {target}");
    }
}

/// One search of max(kd, kp) neighbours gives the decoder rows and patches that two searches give
/// (the inference path uses the single search). Distinct distances, so ranks cannot tie.
#[test]
fn query_inputs_equal_two_searches() {
    use ppsurf_stream::model::batch::{QueryPrep, decoder_neighbours, patches, query_inputs};
    let mut rng = Rng(9);
    let pts: Vec<[f32; 3]> = (0..4000).map(|_| [rng.f64() as f32, rng.f64() as f32, rng.f64() as f32]).collect();
    let qs: Vec<[f32; 3]> = (0..300).map(|_| [rng.f64() as f32, rng.f64() as f32, rng.f64() as f32]).collect();
    let tree = Knn::new(&pts);
    for (kd, kp) in [(32usize, 32usize), (64, 50), (16, 40), (1, 1)] {
        let (mut idx, mut off, mut pat) = (Vec::new(), Vec::new(), Vec::new());
        decoder_neighbours(&tree, &pts, &qs, kd, &mut idx, &mut off);
        patches(&tree, &pts, &qs, kp, &mut pat);
        let (mut all, mut q) = (Vec::new(), QueryPrep::default());
        query_inputs(&tree, &pts, &qs, (kd, kp), &mut all, &mut q);
        assert_eq!(q.dec_idx, idx, "decoder rows, kd {kd} kp {kp}");
        assert_eq!(q.dec_off, off, "decoder offsets, kd {kd} kp {kp}");
        assert_eq!(q.patches, pat, "patches, kd {kd} kp {kp}");
    }
}
