//! Encoder cost per pass (the profile's `subsample` points, or POINTS): level hierarchy and kNN preparation,
//! the burn forward (1, 2 and 4 subsamples per call) and the fused CPU encoder, same run.
//!
//! `cargo run --release --example bench_encoder [-- cpu|paper [fused-only [POINTS [BUDGET_BYTES]]]]`:
//! POINTS sets the points per pass (a tiled run's keyed passes hold a third of a block, about
//! 200k), BUDGET_BYTES the conv workspace (a run's is `--memory` / 32).

use std::time::Instant;

use burn::module::Module;
use burn::tensor::Device;
use ppsurf_stream::model::batch::{encoder_batch, prepare_encoder};
use ppsurf_stream::model::fused_encoder::{FusedEncoder, Workspace};
use ppsurf_stream::model::knn::Rng;
use ppsurf_stream::model::net::{NetConfig, PpsurfNet};

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// This process's user + system CPU seconds (from `/proc/self/stat`, in the kernel's fixed
/// user-visible ticks of 1/100 s; 0 where it is missing).
fn cpu_secs() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the command name (which may hold spaces): utime and stime are the 12th and 13th.
    let rest = s.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest.split_whitespace().skip(11).take(2).filter_map(|v| v.parse().ok()).collect();
    f.iter().sum::<f64>() / 100.0
}

fn main() {
    let profile = std::env::args().nth(1).unwrap_or_else(|| "cpu".into());
    let cfg = NetConfig::by_name(&profile).expect("profile: cpu, paper or tiny");
    let device = Device::flex();
    let model = PpsurfNet::new(&cfg, &device).valid();
    let mut rng = Rng(3);
    let args: Vec<String> = std::env::args().collect();
    let points: usize = args.get(3).and_then(|v| v.parse().ok()).unwrap_or(cfg.subsample);
    let budget: usize = args.get(4).and_then(|v| v.parse().ok()).unwrap_or(0);
    // A sphere of the pass's size: the cost does not depend on the shape, but the gathers do
    // depend on the order, so the points are sorted by position as a tiled run's blocks are
    // (`Spill::gather`): random order made every neighbour a cache miss.
    let cloud = |rng: &mut Rng| -> Vec<[f32; 3]> {
        let mut v: Vec<[f32; 3]> = (0..points)
            .map(|_| {
                let v = [rng.normal(), rng.normal(), rng.normal()];
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                v.map(|c| (0.4 * c / n) as f32)
            })
            .collect();
        v.sort_by(|p, q| p[0].total_cmp(&q[0]).then(p[1].total_cmp(&q[1])).then(p[2].total_cmp(&q[2])));
        v
    };
    println!("profile {profile}, {points} points per pass, conv workspace budget {budget} bytes (0: unbounded)");
    let fused = FusedEncoder::new(&model, &cfg);
    let mut ws = Workspace::with_budget(budget);
    let (mut prep_s, mut fused_s) = (Vec::new(), Vec::new());
    let (mut prep_cpu, mut fused_cpu) = (0.0, 0.0);
    let reps = if points > 50_000 { 3 } else { 7 };
    for _ in 0..reps {
        let c = cloud(&mut rng);
        let (t, c0) = (Instant::now(), cpu_secs());
        let prep = prepare_encoder(c, &cfg, &mut rng);
        prep_s.push(t.elapsed().as_secs_f64());
        let (t, c1) = (Instant::now(), cpu_secs());
        prep_cpu += c1 - c0;
        let v = fused.forward_in(&prep, &mut ws);
        fused_s.push(t.elapsed().as_secs_f64());
        fused_cpu += cpu_secs() - c1;
        assert_eq!(v.len(), points * cfg.latent);
    }
    let fused_ms = median(&fused_s) * 1e3;
    println!(
        "fused: prepare {:.1} ms, forward {fused_ms:.1} ms / pass (medians of {reps}); {:.0} points/s through the forward",
        median(&prep_s) * 1e3,
        points as f64 / (fused_ms * 1e-3)
    );
    println!(
        "CPU use (all passes; {} threads): prepare {:.0} %, forward {:.0} %",
        rayon::current_num_threads(),
        100.0 * prep_cpu / prep_s.iter().sum::<f64>(),
        100.0 * fused_cpu / fused_s.iter().sum::<f64>()
    );
    if args.get(2).map(String::as_str) == Some("fused-only") {
        return;
    }
    for b in [1usize, 2, 4] {
        let (mut prep_s, mut fwd_s) = (Vec::new(), Vec::new());
        for _ in 0..5 {
            let t = Instant::now();
            let preps: Vec<_> = (0..b).map(|_| prepare_encoder(cloud(&mut rng), &cfg, &mut rng)).collect();
            prep_s.push(t.elapsed().as_secs_f64() / b as f64);
            let t = Instant::now();
            let refs: Vec<_> = preps.iter().collect();
            let lat = model.encoder.forward(&encoder_batch(&refs, &device));
            let _v: Vec<f32> = lat.into_data().try_to_vec::<f32>().unwrap_or_default();
            fwd_s.push(t.elapsed().as_secs_f64() / b as f64);
        }
        let burn_ms = median(&fwd_s) * 1e3;
        println!(
            "burn, {b} per forward: prepare {:.1} ms / pass, forward {burn_ms:.1} ms / pass (medians of 5), fused {:.1}× faster",
            median(&prep_s) * 1e3,
            burn_ms / fused_ms
        );
    }
}
