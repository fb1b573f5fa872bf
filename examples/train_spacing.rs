//! Measures the median point spacing of the training clouds in the model frame (the constant
//! `pipeline::plan::TRAIN_MEDIAN_SPACING` that scales tiles to the density the model saw) and
//! their point counts (the encoder sees a fixed-size subsample of each).
//!
//! `cargo run --release --example train_spacing [COUNT]`

use ppsurf_stream::pipeline::plan::median_spacing;
use ppsurf_stream::synth::{generate, scanner::ScanConfig};

fn main() {
    let count: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(64);
    let cfg = ScanConfig::default();
    let mut counts: Vec<usize> = Vec::new();
    let mut med: Vec<f64> = (0..count)
        .map(|i| {
            let g = generate(42, i, &cfg, 16);
            counts.push(g.num_points);
            let pts: Vec<[f64; 3]> = g.sample.points.iter().map(|p| p.map(f64::from)).collect();
            median_spacing(&pts)
        })
        .filter(|m| m.is_finite())
        .collect();
    counts.sort_unstable();
    // The encoder sees a fixed-size subsample of each cloud; this ratio is the density it was
    // trained at, relative to the cloud's own (what tiles are thinned to).
    println!(
        "points per cloud: median {} (p10 {}, p90 {})",
        counts[counts.len() / 2],
        counts[counts.len() / 10],
        counts[counts.len() * 9 / 10]
    );
    med.sort_by(f64::total_cmp);
    let q = |f: f64| med[((med.len() - 1) as f64 * f).round() as usize];
    println!("samples {} median spacing: median {:.5} (p10 {:.5}, p90 {:.5})", med.len(), q(0.5), q(0.1), q(0.9));
}
