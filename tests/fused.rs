//! The fused CPU query kernels against the same network run op by op through burn.

use std::path::Path;

use burn::tensor::Device;
use ppsurf_stream::model::engine::Engine;
use ppsurf_stream::model::knn::Rng;
use ppsurf_stream::model::net::{NetConfig, PpsurfNet};
use ppsurf_stream::model::weights;

/// A noisy sphere of radius 0.4 and query points around it.
fn sphere(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut r = Rng(seed);
    (0..n)
        .map(|_| {
            let v = [r.f64() - 0.5, r.f64() - 0.5, r.f64() - 0.5];
            let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-9);
            let rad = 0.4 + (r.f64() - 0.5) * 0.01;
            [(v[0] / len * rad) as f32, (v[1] / len * rad) as f32, (v[2] / len * rad) as f32]
        })
        .collect()
}

fn queries(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut r = Rng(seed);
    (0..n).map(|_| [(r.f64() - 0.5) as f32, (r.f64() - 0.5) as f32, (r.f64() - 0.5) as f32]).collect()
}

/// Asserts that the fused values (SIMD where the CPU has it, and portable) equal burn's within
/// `rel · (|v| + spread)`: rounding differs (folded layers, summation order), a wrong fold is far
/// larger. Returns the worst SIMD difference.
fn assert_close(fused: &[f32], portable: &[f32], reference: &[f32], rel: f32, what: &str) -> f32 {
    let spread = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(spread > 1e-3, "{what}: reference is flat ({spread}); the comparison would be empty");
    let mut worst = 0f32;
    for (i, ((f, p), r)) in fused.iter().zip(portable).zip(reference).enumerate() {
        let tol = rel * (r.abs() + spread);
        assert!((f - r).abs() <= tol, "{what} {i}: fused {f} vs burn {r} (spread {spread})");
        assert!((p - r).abs() <= tol, "{what} {i}: portable {p} vs burn {r}");
        worst = worst.max((f - r).abs());
    }
    eprintln!("{what}: worst |fused − burn| {worst:.3e}, spread {spread:.3e}");
    worst
}

/// Compares fused (SIMD where the CPU has it, and portable) with the burn reference.
fn compare(engine: &mut Engine, qs: &[[f32; 3]], what: &str) {
    let (mut fused, mut portable, mut reference) = (Vec::new(), Vec::new(), Vec::new());
    engine.occupancy_reference(qs, &mut reference, 97);
    engine.occupancy(qs, &mut fused, 97);
    engine.fused_mut().force_portable(true);
    engine.occupancy(qs, &mut portable, 1000);
    engine.fused_mut().force_portable(false);
    assert_eq!(fused.len(), qs.len());
    assert_eq!(portable.len(), qs.len());
    let worst = assert_close(&fused, &portable, &reference, 1e-5, &format!("{what}: query"));
    // Same sign wherever the reference is clearly away from the surface.
    let flips = fused.iter().zip(&reference).filter(|(f, r)| r.abs() > 1e-2 && f.signum() != r.signum()).count();
    assert_eq!(flips, 0, "{what}: inside/outside flips (worst difference {worst})");
}

#[test]
fn fused_kernels_match_burn_on_the_shipped_model() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.ppsw");
    let (net, header) = weights::load(&path, None, &Device::flex()).expect("shipped model");
    // Trained batch-norm statistics and real weights: the folds are exercised for real.
    let cfg = header.net;
    let pts = sphere(3000, 1);
    let mut e = Engine::new(&net, &cfg, pts, 1, 7);
    compare(&mut e, &queries(300, 2), "shipped");
}

#[test]
fn fused_kernels_match_burn_on_random_weights_of_every_profile() {
    for name in ["tiny", "cpu", "paper"] {
        let cfg = NetConfig::by_name(name).unwrap();
        let qs = queries(37, 4);
        // Random weights can give an almost constant field (the deep paper profile now and
        // then does), which would compare nothing: seeded draws until one varies.
        let mut engine = None;
        for attempt in 0..8u64 {
            let device = Device::flex();
            device.seed(1000 + attempt);
            let net = PpsurfNet::new(&cfg, &device);
            let pts = sphere(1500, 3);
            // Stored rows of a plausible scale stand in for the encoder (not what is tested here).
            let mut r = Rng(5);
            let rows: Vec<f32> = (0..pts.len() * cfg.latent).map(|_| (r.f64() as f32 - 0.5) * 2.0).collect();
            let mut e = Engine::from_projected(&net, &cfg, pts, rows).expect("rows fit");
            let mut reference = Vec::new();
            e.occupancy_reference(&qs, &mut reference, 97);
            if reference.iter().fold(0f32, |m, v| m.max(v.abs())) > 1e-3 {
                engine = Some(e);
                break;
            }
        }
        let mut e = engine.unwrap_or_else(|| panic!("{name}: eight random draws gave a flat field"));
        // 37 queries: a partial last block of 16 and of the row-blocking.
        compare(&mut e, &qs, name);
    }
}

#[test]
fn fused_output_is_independent_of_the_batch_split() {
    let cfg = NetConfig::by_name("tiny").unwrap();
    let net = PpsurfNet::new(&cfg, &Device::flex());
    let pts = sphere(800, 8);
    let mut r = Rng(9);
    let rows: Vec<f32> = (0..pts.len() * cfg.latent).map(|_| r.f64() as f32 - 0.5).collect();
    let mut e = Engine::from_projected(&net, &cfg, pts, rows).unwrap();
    let qs = queries(101, 10);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    e.occupancy(&qs, &mut a, 7);
    e.occupancy(&qs, &mut b, 1000);
    // Each query's result depends on its own neighbourhood only: bit-identical.
    assert_eq!(a, b);
}

/// The fused encoder against burn's on one prepared input.
fn compare_encoder(net: &PpsurfNet, cfg: &NetConfig, n: usize, what: &str) {
    compare_encoder_within(net, cfg, n, 3e-5, what);
}

/// [`compare_encoder`] within `rel` (burn sums an instance norm's rows in f32, so its rounding
/// grows with the rows).
fn compare_encoder_within(net: &PpsurfNet, cfg: &NetConfig, n: usize, rel: f32, what: &str) {
    use ppsurf_stream::model::batch::{encoder_batch, prepare_encoder};
    use ppsurf_stream::model::fused_encoder::FusedEncoder;
    let device = Device::flex();
    let net = burn::module::Module::valid(net);
    let mut rng = Rng(9);
    let prep = prepare_encoder(sphere(n, 11), cfg, &mut rng);
    let reference: Vec<f32> = net.encoder.forward(&encoder_batch(&[&prep], &device)).into_data().try_to_vec::<f32>().unwrap();
    let mut fe = FusedEncoder::new(&net, cfg);
    let fused = fe.forward(&prep);
    fe.force_portable(true);
    let portable = fe.forward(&prep);
    assert_eq!(fused.len(), reference.len(), "{what}: latent shape");
    assert_close(&fused, &portable, &reference, rel, &format!("{what}: encoder latent"));
}

#[test]
fn fused_encoder_matches_burn_on_the_shipped_model() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.ppsw");
    let (net, header) = weights::load(&path, None, &Device::flex()).expect("shipped model");
    compare_encoder(&net, &header.net, header.net.subsample, "shipped");
}

#[test]
fn fused_encoder_matches_burn_on_random_weights_of_every_profile() {
    for name in ["tiny", "cpu", "paper"] {
        let cfg = NetConfig::by_name(name).unwrap();
        let net = PpsurfNet::new(&cfg, &Device::flex());
        // 1,000 points: small enough for burn's paper encoder in the suite, and the paper's
        // coarsest level (3 points) has fewer points than neighbours.
        compare_encoder(&net, &cfg, 1000, name);
    }
}

#[test]
fn encoder_latents_handed_out_in_slabs_match_burn() {
    // 40,000 points: the latents leave the encoder in three slabs of whole 64-row chunks
    // (`forward_each`); in order, complete, and equal to burn's encoder on the whole input.
    use ppsurf_stream::model::batch::prepare_encoder;
    use ppsurf_stream::model::fused_encoder::{FusedEncoder, Workspace};
    let cfg = NetConfig::by_name("tiny").unwrap();
    let device = Device::flex();
    device.seed(40);
    let net = PpsurfNet::new(&cfg, &device);
    // 1e-4 of the spread: burn's f32 norm sums over 320k rows round at about 4e-5 (a slab out
    // of place or a row lost would be off by the spread itself).
    compare_encoder_within(&net, &cfg, 40_000, 1e-4, "tiny, 40k points");
    let prep = prepare_encoder(sphere(40_000, 11), &cfg, &mut Rng(9));
    let fe = FusedEncoder::new(&burn::module::Module::valid(&net), &cfg);
    let mut starts = Vec::new();
    let mut rows = Vec::new();
    fe.forward_each(&prep, &mut Workspace::default(), |first, v| {
        starts.push(first);
        rows.extend_from_slice(v);
    });
    assert!(starts.len() >= 2 && starts[0] == 0, "slabs start at {starts:?}");
    assert!(starts.windows(2).all(|w| w[1] > w[0] && w[1] % 64 == 0), "slabs start at {starts:?}");
    assert_eq!(rows.len(), 40_000 * cfg.latent, "every point's latent, once");
}

/// A random tiny network, `n` sphere points and their stable keys: the keyed-encoder tests' set-up.
fn keyed_setup(n: usize, seed: u64) -> (NetConfig, PpsurfNet, Vec<[f32; 3]>, Vec<u64>) {
    let cfg = NetConfig::by_name("tiny").unwrap();
    let net = PpsurfNet::new(&cfg, &Device::flex());
    let pts = sphere(n, seed);
    let keys: Vec<u64> = (0..pts.len() as u64).map(|i| i.wrapping_mul(0x9e37_79b9_7f4a_7c15)).collect();
    (cfg, net, pts, keys)
}

#[test]
fn block_rows_are_the_engines_rows_of_the_kept_points() {
    let (cfg, net, pts, keys) = keyed_setup(1200, 12);
    let e = Engine::new_keyed(&net, &cfg, pts.clone(), &keys, 2, 2, 5);
    let all = e.projected_rows();
    // A block keeps its core's rows only; the halo points are context.
    let keep: Vec<usize> = (0..pts.len()).filter(|i| i % 3 != 1).collect();
    let rows = Engine::keyed_rows(&net, &cfg, &pts, &keep, &keys, 2, 2, 5, 0);
    let l = cfg.latent;
    let want: Vec<f32> = keep.iter().flat_map(|&i| all[i * l..(i + 1) * l].iter().copied()).collect();
    assert_eq!(rows, want);
}

#[test]
fn a_bounded_encoder_budget_gives_the_same_rows() {
    // A budget of one byte runs every conv one chunk of support points at a time, recomputing
    // the earlier passes: the rows must be the same bits as with unbounded buffers.
    let (cfg, net, pts, keys) = keyed_setup(1500, 31);
    let keep: Vec<usize> = (0..pts.len()).filter(|i| i % 4 != 0).collect();
    let free = Engine::keyed_rows(&net, &cfg, &pts, &keep, &keys, 1, 2, 9, 0);
    let small = Engine::keyed_rows(&net, &cfg, &pts, &keep, &keys, 1, 2, 9, 1);
    let medium = Engine::keyed_rows(&net, &cfg, &pts, &keep, &keys, 1, 2, 9, 200_000);
    assert_eq!(free.len(), keep.len() * cfg.latent);
    assert!(free.iter().all(|v| v.is_finite()));
    assert!(free == small, "one-chunk groups changed the rows");
    assert!(free == medium, "a few groups changed the rows");
}

#[test]
fn spilled_round_sums_give_the_in_memory_rows() {
    // A budget far under `keep × L × 4` bytes sends each round's latents to a file of the
    // spill folder (one per round while the rows are handed out, none after); the rows must be
    // the in-memory sums' bits, with one pass a round and with several.
    let (cfg, net, pts, keys) = keyed_setup(1500, 33);
    let keep: Vec<usize> = (0..pts.len()).filter(|i| i % 5 != 2).collect();
    let dir = tempfile::tempdir().unwrap();
    let files = || std::fs::read_dir(dir.path()).unwrap().count();
    for (classes, rounds) in [(1, 3), (3, 2)] {
        let budget = 4096;
        let want = Engine::keyed_rows(&net, &cfg, &pts, &keep, &keys, classes, rounds, 7, budget);
        let (mut got, mut seen) = (Vec::new(), Vec::new());
        Engine::keyed_rows_each(&net, &cfg, &pts, &keep, &keys, classes, rounds, 7, budget, Some(dir.path()), &mut |v| {
            got.extend_from_slice(v);
            seen.push(files());
            Ok(())
        })
        .unwrap();
        assert_eq!(seen, vec![rounds], "one slab, read from one file per round");
        assert_eq!(files(), 0, "the round files are removed");
        assert!(got == want, "{classes} classes, {rounds} rounds: spilled sums changed the rows");
    }
    // An unbounded budget, or a `keep` out of order, sums in memory: no file.
    let mut shuffled = keep.clone();
    shuffled.swap(3, 40);
    for (k, budget) in [(&keep, 0), (&shuffled, 4096)] {
        let want = Engine::keyed_rows(&net, &cfg, &pts, k, &keys, 2, 2, 8, budget);
        let mut got = Vec::new();
        Engine::keyed_rows_each(&net, &cfg, &pts, k, &keys, 2, 2, 8, budget, Some(dir.path()), &mut |v| {
            assert_eq!(files(), 0, "summed in memory");
            got.extend_from_slice(v);
            Ok(())
        })
        .unwrap();
        assert!(got == want);
    }
}

#[test]
fn stored_rows_are_the_latents_projected_by_the_decoders_first_layer() {
    use ppsurf_stream::model::batch::prepare_encoder;
    use ppsurf_stream::model::fused_encoder::FusedEncoder;
    let cfg = NetConfig::by_name("tiny").unwrap();
    let net = burn::module::Module::valid(&PpsurfNet::new(&cfg, &Device::flex()));
    // One round of random passes over exactly one subsample: each point's latent is the
    // encoder's output for it in that pass (same seed, same draw).
    let pts = sphere(cfg.subsample, 13);
    let e = Engine::new(&net, &cfg, pts.clone(), 1, 21);
    let mut rng = Rng(21);
    let mut pool: Vec<u32> = (0..pts.len() as u32).collect();
    rng.shuffle(&mut pool);
    let sub: Vec<[f32; 3]> = pool.iter().map(|&i| pts[i as usize]).collect();
    let z = FusedEncoder::new(&net, &cfg).forward(&prepare_encoder(sub, &cfg, &mut rng));
    let l = cfg.latent;
    let w: Vec<f32> = net.decoder.fc1.weight.val().into_data().try_to_vec::<f32>().unwrap(); // [L + 3, L]
    let b: Vec<f32> = net.decoder.fc1.bias.as_ref().unwrap().val().into_data().try_to_vec::<f32>().unwrap();
    let rows = e.projected_rows();
    let mut worst = 0f32;
    for (k, &i) in pool.iter().enumerate() {
        for c in 0..l {
            let want: f32 = b[c] + (0..l).map(|j| z[k * l + j] * w[j * l + c]).sum::<f32>();
            worst = worst.max((rows[i as usize * l + c] - want).abs() / (1.0 + want.abs()));
        }
    }
    assert!(worst < 1e-5, "projection differs by {worst}");
}

#[test]
fn rotation_ensemble_is_the_mean_of_its_rotated_members_and_of_one_is_the_engine() {
    use ppsurf_stream::model::engine::Ensemble;
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.ppsw");
    let (net, header) = weights::load(&path, None, &Device::flex()).expect("shipped model");
    let cfg = header.net;
    let (pts, qs) = (sphere(2000, 3), queries(200, 4));
    let (mut want, mut got) = (Vec::new(), Vec::new());
    // One rotation: the plain engine, bit for bit (recon's default is unchanged by the ensemble).
    Engine::new(&net, &cfg, pts.clone(), 3, 9).occupancy(&qs, &mut want, 64);
    Ensemble::new(&net, &cfg, &pts, 1, 3, 9).occupancy(&qs, &mut got, 64);
    assert!(want == got, "one-member ensemble differs from the engine");
    // Three rotations: identity first, then proper rotations, all different; the value is the
    // mean of engines built on the rotated cloud (rounds shared out: ceil(5 / 3) = 2 each, seed
    // + member) and queried at the rotated queries.
    let mut ens = Ensemble::new(&net, &cfg, &pts, 3, 5, 9);
    let rots = ens.rotations();
    assert_eq!(rots.len(), 3);
    assert_eq!(rots[0], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
    for m in &rots[1..] {
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        assert!((det - 1.0).abs() < 1e-9, "not a rotation: det {det}");
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
                assert!((dot - f64::from(u8::from(i == j))).abs() < 1e-9, "not orthonormal");
            }
        }
    }
    assert!(rots[1] != rots[2]);
    let rot = |m: &[[f64; 3]; 3], p: [f32; 3]| {
        [0, 1, 2].map(|r| (m[r][0] * f64::from(p[0]) + m[r][1] * f64::from(p[1]) + m[r][2] * f64::from(p[2])) as f32)
    };
    let mut mean = vec![0f32; qs.len()];
    let mut member = Vec::new();
    for (r, m) in rots.iter().enumerate() {
        let rp: Vec<[f32; 3]> = pts.iter().map(|&p| rot(m, p)).collect();
        let rq: Vec<[f32; 3]> = qs.iter().map(|&q| rot(m, q)).collect();
        Engine::new(&net, &cfg, rp, 2, 9 + r as u64).occupancy(&rq, &mut member, 64);
        for (a, v) in mean.iter_mut().zip(&member) {
            *a += v / 3.0;
        }
    }
    ens.occupancy(&qs, &mut got, 64);
    assert_eq!(ens.evaluations(), 3 * qs.len() as u64);
    let spread = mean.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(spread > 1e-2, "flat field");
    for (i, (g, w)) in got.iter().zip(&mean).enumerate() {
        assert!((g - w).abs() <= 1e-5 * (1.0 + spread), "query {i}: ensemble {g} vs mean of members {w}");
    }
    // The members differ (else the ensemble would average nothing).
    assert!(want.iter().zip(&member).any(|(a, b)| (a - b).abs() > 1e-3));
}
