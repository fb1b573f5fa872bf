//! Occupancy throughput (kNN included) per profile and batch size, through the fused CPU kernels
//! and through burn op by op, next to a plain f32 matmul (4096×256 · 256×256) measured in the
//! same run, both with burn-flex and with the fused path's own kernel.
//!
//! `cargo run --release --example bench_model [-- cpu|paper]`

use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use ppsurf_stream::model::batch::{Knn, decoder_neighbours, patches};
use ppsurf_stream::model::engine::Engine;
use ppsurf_stream::model::fused::Dense;
use ppsurf_stream::model::knn::Rng;
use ppsurf_stream::model::net::{NetConfig, PpsurfNet, mflop_per_query};

/// Peak resident memory of this process so far, MiB (`VmHWM`).
fn peak_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let device = Device::flex();
    let (m, k, n) = (4096usize, 256usize, 256usize);
    let gflop = 2.0 * (m * k * n) as f64 / 1e9;
    let a = Tensor::<2>::random([m, k], Distribution::Default, &device);
    let b = Tensor::<2>::random([k, n], Distribution::Default, &device);
    let burn_s = median(
        (0..11)
            .map(|_| {
                let t = Instant::now();
                let _ = a.clone().matmul(b.clone()).into_data();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    );
    let mut rng = Rng(2);
    let x: Vec<f32> = (0..m * k).map(|_| rng.f64() as f32).collect();
    let dense = Dense::new(k, n, (0..k * n).map(|_| rng.f64() as f32).collect(), vec![0.0; n]);
    let mut y = vec![0f32; m * n];
    let own_s = median(
        (0..11)
            .map(|_| {
                let t = Instant::now();
                dense.forward(&x, m, &mut y);
                t.elapsed().as_secs_f64()
            })
            .collect(),
    );
    let (matmul, own) = (gflop / burn_s, gflop / own_s);
    println!("matmul {m}x{k}x{n}: burn-flex median of 11 {:.2} ms = {matmul:.1} GFLOP/s", burn_s * 1e3);
    println!("matmul {m}x{k}x{n}: fused-path kernel median of 11 {:.2} ms = {:.1} GFLOP/s", own_s * 1e3, gflop / own_s);

    let mut rng = Rng(1);
    let pts: Vec<[f32; 3]> = (0..20_000)
        .map(|_| {
            let v = [rng.normal(), rng.normal(), rng.normal()];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            v.map(|c| (c / n * 0.35) as f32)
        })
        .collect();
    let profiles: Vec<(&str, NetConfig)> = match std::env::args().nth(1).as_deref() {
        Some("paper") => vec![("paper", NetConfig::paper())],
        Some("cpu") => vec![("cpu", NetConfig::cpu())],
        _ => vec![("cpu", NetConfig::cpu()), ("paper", NetConfig::paper())],
    };
    for (name, cfg) in profiles {
        let net = PpsurfNet::new(&cfg, &device);
        // Stored rows stand in for the encoder: the query path's cost does not depend on them.
        let rows: Vec<f32> = (0..pts.len() * cfg.latent).map(|_| rng.f64() as f32 - 0.5).collect();
        let mut eng = Engine::from_projected(&net, &cfg, pts.clone(), rows).expect("rows");
        let exec = eng.fused_mut().mflop_per_query();
        println!("{name}: kernels {}, {exec:.3} MFLOP/query executed (nominal {:.3})", eng.fused_mut().kernels(), mflop_per_query(&cfg));
        let tree = Knn::new(&pts);
        for batch in [1000usize, 5000, 20_000, 50_000] {
            let qs: Vec<[f32; 3]> = (0..batch).map(|_| [rng.f64() as f32 - 0.5, rng.f64() as f32 - 0.5, rng.f64() as f32 - 0.5]).collect();
            let mut out = Vec::new();
            eng.occupancy(&qs[..batch.min(1000)], &mut out, batch); // warm-up
            let reps = (100_000 / batch).clamp(1, 5);
            let t = Instant::now();
            for _ in 0..reps {
                eng.occupancy(&qs, &mut out, batch);
            }
            let dt = t.elapsed().as_secs_f64() / reps as f64;
            let t = Instant::now();
            let (mut idx, mut off, mut pat) = (Vec::new(), Vec::new(), Vec::new());
            decoder_neighbours(&tree, &pts, &qs, cfg.k_decoder, &mut idx, &mut off);
            patches(&tree, &pts, &qs, cfg.k_patch, &mut pat);
            let knn = t.elapsed().as_secs_f64();
            let qps = batch as f64 / dt;
            let kernel_gflops = batch as f64 * exec / 1e3 / (dt - knn).max(1e-9);
            print!(
                "{name}: batch {batch}: {qps:.0} queries/s (kNN {:.0} % of it), effective {:.1} GFLOP/s nominal / {:.1} executed; kernels alone {kernel_gflops:.1} GFLOP/s = {:.0} % of burn matmul, {:.0} % of the own-kernel matmul; peak RSS {:.0} MiB",
                100.0 * knn / dt,
                qps * mflop_per_query(&cfg) / 1e3,
                qps * exec / 1e3,
                100.0 * kernel_gflops / matmul,
                100.0 * kernel_gflops / own,
                peak_rss_mib()
            );
            println!(
                "; batch buffers {:.1} MiB",
                (idx.capacity() * 4 + off.capacity() * 12 + pat.capacity() * 12 + out.capacity() * 4) as f64 / (1 << 20) as f64
            );
        }
        // After the fused runs, so that its big intermediate tensors do not show in their RSS.
        for batch in [1000usize, 5000] {
            let qs: Vec<[f32; 3]> = (0..batch).map(|_| [rng.f64() as f32 - 0.5, rng.f64() as f32 - 0.5, rng.f64() as f32 - 0.5]).collect();
            let mut out = Vec::new();
            let t = Instant::now();
            eng.occupancy_reference(&qs, &mut out, batch);
            let r = t.elapsed().as_secs_f64();
            println!("{name}: batch {batch}: burn op by op {:.0} queries/s; peak RSS {:.0} MiB", batch as f64 / r, peak_rss_mib());
        }
    }
}
