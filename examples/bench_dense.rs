//! The query path's speed on this CPU: its dense layers' kernels (`Dense::forward_rows`, on the
//! calling thread) at the layer shapes of the cpu profile plus a large product, best of 15
//! repeats, and the whole query path (`FusedNet::evaluate` on 4096 queries over 73k stored rows,
//! an untrained network: the cost does not depend on the weights) with each query's decoder
//! neighbours drawn from 64, 2048 or all rows. Parallel over rayon's threads:
//! `RAYON_NUM_THREADS=1 cargo run --release --example bench_dense` for one thread.

use std::time::Instant;

use burn::tensor::Device;
use ppsurf_stream::model::fused::{Dense, FusedNet};
use ppsurf_stream::model::net::{NetConfig, PpsurfNet};

fn main() {
    let mut seed = 1u64;
    let mut rnd = move || {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    };
    for (rows, k, n) in [(512usize, 64usize, 64usize), (512, 16, 16), (512, 64, 16), (32, 16, 16), (512, 16, 64), (4096, 256, 256)] {
        let d = Dense::new(k, n, (0..k * n).map(|_| rnd()).collect(), (0..n).map(|_| rnd()).collect());
        let x: Vec<f32> = (0..rows * k).map(|_| rnd()).collect();
        let mut y = vec![0f32; rows * n];
        let reps = (200_000_000 / (rows * k * n)).max(3);
        let mut best = f64::MAX;
        for _ in 0..15 {
            let t = Instant::now();
            for _ in 0..reps {
                d.forward_rows(std::hint::black_box(&x), rows, &mut y);
            }
            best = best.min(t.elapsed().as_secs_f64() / reps as f64);
        }
        println!("{rows}x{k}x{n}: {:.2} us, {:.1} GFLOP/s", best * 1e6, 2.0 * (rows * k * n) as f64 / best / 1e9);
    }
    let cfg = NetConfig::cpu();
    let net = PpsurfNet::new(&cfg, &Device::flex());
    let fused = FusedNet::new(&net, &cfg);
    let (nrows, q) = (73_000usize, 4096usize);
    let rows: Vec<f32> = (0..nrows * cfg.latent).map(|_| rnd()).collect();
    for spread in [64usize, 2048, nrows] {
        let idx: Vec<u32> =
            (0..q * cfg.k_decoder).map(|i| ((i / cfg.k_decoder * 16 + ((rnd() + 0.5) * spread as f32) as usize) % nrows) as u32).collect();
        let off: Vec<[f32; 3]> = (0..q * cfg.k_decoder).map(|_| [rnd(), rnd(), rnd()]).collect();
        let pat: Vec<[f32; 3]> = (0..q * cfg.k_patch).map(|_| [rnd(), rnd(), rnd()]).collect();
        let mut out = vec![0f32; q];
        let mut best = f64::MAX;
        for _ in 0..15 {
            let t = Instant::now();
            fused.evaluate(&rows, &idx, &off, &pat, &mut out);
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!(
            "query path, neighbour spread {spread}: {:.2} us a query, {:.1} GFLOP/s executed",
            best * 1e6 / q as f64,
            q as f64 * fused.mflop_per_query() / 1e3 / best
        );
    }
}
