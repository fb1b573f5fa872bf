//! Network structure: parameter counts from the built modules.

use burn::tensor::Device;
use ppsurf_stream::model::net::{NetConfig, PpsurfNet};

#[test]
fn paper_profile_has_the_published_parameter_counts() {
    let net = PpsurfNet::new(&NetConfig::paper(), &Device::flex());
    let c = net.param_counts();
    assert_eq!(c.encoder, 12_798_516, "encoder");
    assert_eq!(c.decoder, 346_176, "decoder");
    assert_eq!(c.local, 471_297, "local");
    assert_eq!(c.head, 133_122, "head");
    assert_eq!(c.total, 13_749_111);
}

mod model_io {
    use burn::module::Module;
    use burn::tensor::{Device, Tensor, TensorData};
    use ppsurf_stream::model::batch::{Knn, patches as make_patches};
    use ppsurf_stream::model::knn::Rng;
    use ppsurf_stream::model::net::{NetConfig, PpsurfNet};
    use ppsurf_stream::model::weights;

    fn tiny() -> NetConfig {
        // The shared test profile, with a subsample equal to the test clouds' 300 points.
        NetConfig { subsample: 300, ..NetConfig::by_name("tiny").unwrap() }
    }

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut r = Rng(seed);
        (0..n).map(|_| [r.f64() as f32 - 0.5, r.f64() as f32 - 0.5, r.f64() as f32 * 0.1]).collect()
    }

    fn t3(v: &[[f32; 3]], shape: [usize; 3], d: &Device) -> Tensor<3> {
        Tensor::from_data(TensorData::new(v.iter().flat_map(|p| p.iter().copied()).collect::<Vec<_>>(), shape), d)
    }

    fn vec2(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn local_and_decoder_are_invariant_to_neighbour_order_and_shapes_are_right() {
        let d = Device::flex();
        let cfg = tiny();
        let net = PpsurfNet::new(&cfg, &d).valid();
        let pts = cloud(400, 1);
        let qs = cloud(5, 2);
        let tree = Knn::new(&pts);
        let mut p = Vec::new();
        make_patches(&tree, &pts, &qs, cfg.k_patch, &mut p);
        let a = net.local.forward(t3(&p, [5, cfg.k_patch, 3], &d));
        assert_eq!(a.dims(), [5, cfg.latent]);
        let mut rev = p.clone();
        for row in rev.chunks_mut(cfg.k_patch) {
            row.reverse();
        }
        let b = net.local.forward(t3(&rev, [5, cfg.k_patch, 3], &d));
        for (x, y) in vec2(a).iter().zip(vec2(b)) {
            assert!((x - y).abs() <= 1e-4 * x.abs().max(1.0), "local {x} vs {y}");
        }
        let z: Vec<f32> = (0..5 * cfg.k_decoder * cfg.latent).map(|i| ((i * 7919) % 113) as f32 / 113.0).collect();
        let off: Vec<[f32; 3]> = (0..5 * cfg.k_decoder).map(|i| [i as f32 * 0.01, 0.02, -0.01]).collect();
        let zt = |z: &[f32]| Tensor::<3>::from_data(TensorData::new(z.to_vec(), [5, cfg.k_decoder, cfg.latent]), &d);
        let g = net.decoder.forward(zt(&z), t3(&off, [5, cfg.k_decoder, 3], &d));
        assert_eq!(g.dims(), [5, cfg.latent]);
        // Reverse neighbours within each query.
        let mut zr = Vec::new();
        let mut or = Vec::new();
        for q in 0..5 {
            for k in (0..cfg.k_decoder).rev() {
                let r = q * cfg.k_decoder + k;
                zr.extend_from_slice(&z[r * cfg.latent..(r + 1) * cfg.latent]);
                or.push(off[r]);
            }
        }
        let g2 = net.decoder.forward(zt(&zr), t3(&or, [5, cfg.k_decoder, 3], &d));
        for (x, y) in vec2(g.clone()).iter().zip(vec2(g2)) {
            assert!((x - y).abs() <= 1e-4 * x.abs().max(1.0), "decoder {x} vs {y}");
        }
        let logits = net.merge(g, net.local.forward(t3(&p, [5, cfg.k_patch, 3], &d)));
        assert_eq!(logits.dims(), [5, 2]);
    }

    #[test]
    fn save_load_gives_identical_outputs_and_wrong_shapes_fail_clearly() {
        let d = Device::flex();
        let cfg = tiny();
        let net = PpsurfNet::new(&cfg, &d);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.ppsw");
        let header =
            weights::WeightsHeader { format_version: 0, profile: "tiny".into(), net: cfg.clone(), parameters: 0, note: "test".into() };
        weights::save(&path, &net, header).unwrap();
        let (back, h) = weights::load(&path, None, &d).unwrap();
        assert_eq!(h.net, cfg);
        let pts = cloud(400, 3);
        let qs = cloud(7, 4);
        let tree = Knn::new(&pts);
        let mut p = Vec::new();
        make_patches(&tree, &pts, &qs, cfg.k_patch, &mut p);
        let a = vec2(net.valid().local.forward(t3(&p, [7, cfg.k_patch, 3], &d)));
        let b = vec2(back.valid().local.forward(t3(&p, [7, cfg.k_patch, 3], &d)));
        assert_eq!(a, b);
        let wrong = NetConfig { latent: 24, ..cfg };
        let e = weights::load(&path, Some(&wrong), &d).unwrap_err().to_string();
        assert!(e.contains("shape") && e.contains('[') && e.contains("w.ppsw"), "{e}");
        std::fs::write(&path, b"garbage").unwrap();
        assert!(weights::load(&path, None, &d).unwrap_err().to_string().contains("bad magic"));
    }

    /// Training's first network (`Trainer::new`: seeded device) saved twice, in two networks
    /// built one after the other: the same bytes (burn's random parameter ids made them differ).
    #[test]
    fn one_seed_gives_one_weights_file() {
        let cfg = tiny();
        let dir = tempfile::tempdir().unwrap();
        let header =
            weights::WeightsHeader { format_version: 0, profile: "tiny".into(), net: cfg.clone(), parameters: 0, note: "t".into() };
        let file = |name: &str, seed: u64| {
            let t = ppsurf_stream::model::train::Trainer::new(cfg.clone(), seed);
            let path = dir.path().join(name);
            weights::save(&path, &t.model, header.clone()).unwrap();
            std::fs::read(&path).unwrap()
        };
        let (a, b, c) = (file("a.ppsw", 7), file("b.ppsw", 7), file("c.ppsw", 8));
        assert!(a == b, "one seed, two files");
        assert!(a != c, "another seed, other weights");
    }

    /// `model average`: the parameter-wise mean of checkpoints; a file of other sizes fails
    /// naming that file.
    #[test]
    fn averaged_weights_are_the_parameter_wise_mean() {
        let d = Device::flex();
        let cfg = tiny();
        let dir = tempfile::tempdir().unwrap();
        let header =
            weights::WeightsHeader { format_version: 0, profile: "tiny".into(), net: cfg.clone(), parameters: 0, note: "t".into() };
        let (a, b) = (PpsurfNet::new(&cfg, &d), PpsurfNet::new(&cfg, &d));
        let (pa, pb) = (dir.path().join("a.ppsw"), dir.path().join("b.ppsw"));
        weights::save(&pa, &a, header.clone()).unwrap();
        weights::save(&pb, &b, header.clone()).unwrap();
        let w = |n: &PpsurfNet| n.decoder.fc1.weight.val().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
        assert_ne!(w(&a), w(&b), "two initialisations should differ");
        let (m, h) = weights::average(&[pa.as_path(), pb.as_path()], &d).unwrap();
        assert_eq!(h.net, cfg);
        assert!(h.note.contains("a.ppsw") && h.note.contains("b.ppsw"), "{}", h.note);
        for ((x, y), z) in w(&a).iter().zip(w(&b)).zip(w(&m)) {
            assert!((0.5 * (x + y) - z).abs() <= 1e-6, "{x} {y} -> {z}");
        }
        let (same, _) = weights::average(&[pa.as_path(), pa.as_path(), pa.as_path()], &d).unwrap();
        for (x, z) in w(&a).iter().zip(w(&same)) {
            assert!((x - z).abs() <= 1e-6 * x.abs().max(1.0), "{x} -> {z}");
        }
        let other = NetConfig { latent: 24, ..cfg.clone() };
        let pc = dir.path().join("c.ppsw");
        weights::save(&pc, &PpsurfNet::new(&other, &d), weights::WeightsHeader { net: other, ..header }).unwrap();
        let e = weights::average(&[pa.as_path(), pc.as_path()], &d).unwrap_err().to_string();
        assert!(e.contains("c.ppsw"), "{e}");
    }

    #[test]
    fn moving_points_outside_a_patch_keeps_the_local_feature_and_changes_the_global_one() {
        use ppsurf_stream::model::batch::{Sample, prepare_training};
        let cfg = tiny();
        let pts = cloud(300, 5); // = subsample size: every point is encoded
        let q = vec![[0.0f32, 0.0, 0.05]];
        // The farthest point from the query is outside its patch, the nearest inside.
        let far = (0..pts.len()).max_by(|&a, &b| dist(pts[a], q[0]).total_cmp(&dist(pts[b], q[0]))).unwrap();
        let near = (0..pts.len()).min_by(|&a, &b| dist(pts[a], q[0]).total_cmp(&dist(pts[b], q[0]))).unwrap();
        // Seeded draws of the weights: an unseeded one now and then gave a local branch whose
        // max-pool ignored the nearest point (CI, session 13), so the last check compared
        // nothing. Every draw must pass the first two checks; the last needs one draw that
        // sees the nearest point.
        for attempt in 0..8u64 {
            let d = Device::flex();
            d.seed(300 + attempt);
            let net = PpsurfNet::new(&cfg, &d).valid();
            let feats = |pts: &[[f32; 3]]| {
                let s = Sample { points: pts.to_vec(), queries: q.clone(), labels: vec![0] };
                let (enc, qp) = prepare_training(&s, &cfg, 11);
                let e = ppsurf_stream::model::batch::encoder_batch(&[&enc], &d);
                let lat = net.encoder.forward(&e);
                let [b, n, l] = lat.dims();
                let (idx, off, pat) = ppsurf_stream::model::batch::query_batch(&[&qp], n, &cfg, &d);
                let z = lat.reshape([b * n, l]).select(0, idx).reshape([1, cfg.k_decoder, l]);
                (vec2(net.local.forward(pat)), vec2(net.decoder.forward(z, off)))
            };
            let (l0, g0) = feats(&pts);
            let mut moved = pts.clone();
            moved[far][2] += 0.05;
            let (l1, g1) = feats(&moved);
            assert_eq!(l0, l1, "draw {attempt}: local feature changed although the patch did not");
            assert_ne!(g0, g1, "draw {attempt}: global feature did not see the moved point");
            // Moving a patch point changes the local feature.
            let mut moved = pts.clone();
            moved[near][0] += 0.01;
            if feats(&moved).0 != l0 {
                return;
            }
        }
        panic!("in eight seeded draws the local feature never saw its nearest patch point move");
    }

    fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
        (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
    }
}
