//! Occupancy throughput (kNN included) per profile and batch size, next to a plain f32 matmul
//! (4096×256 · 256×256) measured in the same run on the same backend.

use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use ppsurf_stream::model::engine::Engine;
use ppsurf_stream::model::knn::Rng;
use ppsurf_stream::model::net::{NetConfig, PpsurfNet, mflop_per_query};

fn main() {
    let device = Device::flex();
    let a = Tensor::<2>::random([4096, 256], Distribution::Default, &device);
    let b = Tensor::<2>::random([256, 256], Distribution::Default, &device);
    let mut best = f64::INFINITY;
    for _ in 0..10 {
        let t = Instant::now();
        let c = a.clone().matmul(b.clone());
        let _ = c.into_data();
        best = best.min(t.elapsed().as_secs_f64());
    }
    let gflop = 2.0 * 4096.0 * 256.0 * 256.0 / 1e9;
    println!("matmul 4096x256x256 (burn flex): best of 10 {:.2} ms = {:.1} GFLOP/s", best * 1e3, gflop / best);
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
        let t = Instant::now();
        let mut eng = Engine::new(&net, &cfg, pts.clone(), 1, 3);
        println!("{name}: encode 20k points, 1 TTA round: {:.2} s", t.elapsed().as_secs_f64());
        for batch in [1000usize, 5000, 20_000, 50_000] {
            let qs: Vec<[f32; 3]> = (0..batch).map(|_| [rng.f64() as f32 - 0.5, rng.f64() as f32 - 0.5, rng.f64() as f32 - 0.5]).collect();
            let mut out = Vec::new();
            let t = Instant::now();
            eng.occupancy(&qs, &mut out, batch);
            let dt = t.elapsed().as_secs_f64();
            let qps = batch as f64 / dt;
            println!(
                "{name}: batch {batch}: {qps:.0} queries/s, {:.1} effective GFLOP/s ({:.2} MFLOP/query)",
                qps * mflop_per_query(&cfg) / 1e3,
                mflop_per_query(&cfg)
            );
        }
    }
}
