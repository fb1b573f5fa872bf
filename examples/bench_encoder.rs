//! Encoder cost per pass (one `subsample`-point input): level hierarchy and kNN preparation,
//! the burn forward (1, 2 and 4 subsamples per call) and the fused CPU encoder, same run.
//!
//! `cargo run --release --example bench_encoder [-- cpu|paper [fused-only]]`

use std::time::Instant;

use burn::module::Module;
use burn::tensor::Device;
use ppsurf_stream::model::batch::{encoder_batch, prepare_encoder};
use ppsurf_stream::model::fused_encoder::FusedEncoder;
use ppsurf_stream::model::knn::Rng;
use ppsurf_stream::model::net::{NetConfig, PpsurfNet};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let profile = std::env::args().nth(1).unwrap_or_else(|| "cpu".into());
    let cfg = NetConfig::by_name(&profile).expect("profile: cpu, paper or tiny");
    let device = Device::flex();
    let model = PpsurfNet::new(&cfg, &device).valid();
    let mut rng = Rng(3);
    // A unit sphere of the subsample's size: the cost does not depend on the shape.
    let cloud = |rng: &mut Rng| -> Vec<[f32; 3]> {
        (0..cfg.subsample)
            .map(|_| {
                let v = [rng.normal(), rng.normal(), rng.normal()];
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                v.map(|c| (0.4 * c / n) as f32)
            })
            .collect()
    };
    println!("profile {profile}, {} points per pass", cfg.subsample);
    let fused = FusedEncoder::new(&model, &cfg);
    let mut fused_s = Vec::new();
    for _ in 0..7 {
        let prep = prepare_encoder(cloud(&mut rng), &cfg, &mut rng);
        let t = Instant::now();
        let v = fused.forward(&prep);
        fused_s.push(t.elapsed().as_secs_f64());
        assert_eq!(v.len(), cfg.subsample * cfg.latent);
    }
    let fused_ms = median(fused_s) * 1e3;
    println!("fused: forward {fused_ms:.1} ms / pass (median of 7)");
    if std::env::args().nth(2).as_deref() == Some("fused-only") {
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
        let burn_ms = median(fwd_s) * 1e3;
        println!(
            "burn, {b} per forward: prepare {:.1} ms / pass, forward {burn_ms:.1} ms / pass (medians of 5), fused {:.1}× faster",
            median(prep_s) * 1e3,
            burn_ms / fused_ms
        );
    }
}
