//! The grid kNN equals brute force; grid subsampling gives exact counts.

use ppsurf_stream::model::knn::{Knn, Rng, grid_subsample, knn_brute};

/// Exact equality with brute force, order and ties included (ties go to the lower index), on
/// volume, surface (a sphere shell, a thin plate), duplicated and outlier-stretched clouds,
/// with queries inside, near and far from the points.
#[test]
fn knn_equals_brute_force() {
    let mut rng = Rng(3);
    let mut r = move || rng.f64() as f32;
    let mut clouds: Vec<(&str, Vec<[f32; 3]>)> = Vec::new();
    for n in [1usize, 5, 100, 3000] {
        clouds.push(("cube", (0..n).map(|_| [r(), r(), r()]).collect()));
    }
    let sphere: Vec<[f32; 3]> = (0..4000)
        .map(|_| {
            let v = [r() - 0.5, r() - 0.5, r() - 0.5];
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-6);
            v.map(|c| 3.0 * c / l + 10.0)
        })
        .collect();
    clouds.push(("sphere", sphere));
    clouds.push(("plate", (0..3000).map(|_| [r() * 4.0, r() * 4.0, r() * 0.01]).collect()));
    // Every point four times (exact distance ties) plus two far outliers.
    let mut dup: Vec<[f32; 3]> = (0..500).map(|_| [r(), r(), r()]).flat_map(|p| [p; 4]).collect();
    dup.push([1e4, -3e3, 7.0]);
    dup.push([-2e4, 5e3, -1e3]);
    clouds.push(("duplicates+outliers", dup));
    // A lattice: many equal distances.
    let lattice: Vec<[f32; 3]> = (0..1000).map(|i| [(i % 10) as f32, ((i / 10) % 10) as f32, (i / 100) as f32].map(|c| c * 0.25)).collect();
    clouds.push(("lattice", lattice));
    for (name, pts) in &clouds {
        let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
        for p in pts {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        // Queries over the box and up to its size beyond it, plus the points themselves and
        // lattice nodes (ties).
        let mut qs: Vec<[f32; 3]> = (0..150).map(|_| [0, 1, 2].map(|a| lo[a] + (hi[a] - lo[a] + 1.0) * (3.0 * r() - 1.0))).collect();
        // Many queries per grid cell (the encoder's self-queries, lattice points near the
        // surface): the block search bounds each by the previous query of its cell.
        qs.extend(pts.iter().take(400));
        qs.extend(pts.iter().take(200).map(|p| p.map(|c| c + 0.02 * (r() - 0.5))));
        qs.extend((0..20).map(|i| [0.125 * i as f32, 0.5, 0.25]));
        let tree = Knn::new(pts);
        for k in [1usize, 3, 16, 32, 50, 64] {
            let mut got = Vec::new();
            tree.knn(&qs, k, &mut got);
            let want = knn_brute(pts, &qs, k);
            for (qi, w) in want.iter().enumerate() {
                let row = &got[qi * k..(qi + 1) * k];
                let ids: Vec<u32> = w.iter().map(|e| e.1).collect();
                assert_eq!(&row[..ids.len()], &ids[..], "{name}: n {} k {k} query {qi} {:?}", pts.len(), qs[qi]);
                // Fewer points than k: padded with the last neighbour.
                assert!(row[ids.len()..].iter().all(|&v| v == *ids.last().unwrap()), "{name}: padding");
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

/// The encoder's down and up neighbours, read off the same-level rows, equal the searched
/// ones on clouds with ties (a lattice, duplicated points), fewer points than `k` at the top
/// levels, and a sphere shell; for both profiles' `k`.
#[test]
fn encoder_neighbours_read_off_equal_the_searched_ones() {
    use ppsurf_stream::model::batch::prepare_encoder;
    use ppsurf_stream::model::net::NetConfig;
    let mut rng = Rng(19);
    let mut r = move || rng.f64() as f32;
    let mut clouds: Vec<(&str, Vec<[f32; 3]>)> = Vec::new();
    clouds.push((
        "sphere",
        (0..6000)
            .map(|_| {
                let v = [r() - 0.5, r() - 0.5, r() - 0.5];
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-6);
                v.map(|c| 0.4 * c / l)
            })
            .collect(),
    ));
    clouds.push(("lattice", (0..4096).map(|i| [(i % 16) as f32, ((i / 16) % 16) as f32, (i / 256) as f32].map(|c| c * 0.05)).collect()));
    clouds.push(("duplicates", (0..700).map(|_| [r(), r(), r() * 0.1]).flat_map(|p| [p; 3]).collect()));
    clouds.push(("small", (0..40).map(|_| [r(), r(), r()]).collect()));
    let mut rows_checked = 0usize;
    for cfg in [NetConfig::cpu(), NetConfig::paper()] {
        for (name, pts) in &clouds {
            for seed in [1u64, 2] {
                let a = prepare_encoder(pts.clone(), &cfg, &mut Rng(seed));
                // Every set searched on the same levels: the definition.
                let trees: Vec<Knn> = a.levels.iter().map(|l| Knn::new(l)).collect();
                let search = |l: usize, q: &[[f32; 3]], k: usize| {
                    let mut v = Vec::new();
                    trees[l].knn(q, k, &mut v);
                    v
                };
                for l in 0..a.levels.len() {
                    assert_eq!(a.same[l], search(l, &a.levels[l], cfg.k_conv), "{name}: same-level neighbours, level {l}");
                    if l > 0 {
                        assert_eq!(a.down[l - 1], search(l - 1, &a.levels[l], cfg.k_conv), "{name}: down neighbours, level {l}");
                        assert_eq!(a.up[l - 1], search(l, &a.levels[l - 1], 1), "{name}: up neighbours, level {l}");
                    }
                }
                rows_checked += a.up.iter().map(Vec::len).sum::<usize>();
            }
        }
    }
    assert!(rows_checked > 10_000, "{rows_checked} up rows");
}
