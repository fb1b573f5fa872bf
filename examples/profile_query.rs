//! Where a query batch spends its time (cpu profile, 20k-point cloud, 5,000 queries):
//! neighbour searches, local branch, decoder, head.

use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use ppsurf_stream::model::batch::{Knn, decoder_neighbours, patches};
use ppsurf_stream::model::knn::Rng;
use ppsurf_stream::model::net::{NetConfig, PpsurfNet};

fn main() {
    let d = Device::flex();
    let cfg = NetConfig::cpu();
    let net = PpsurfNet::new(&cfg, &d).valid();
    let mut rng = Rng(1);
    let pts: Vec<[f32; 3]> = (0..20_000).map(|_| [rng.f64() as f32 - 0.5, rng.f64() as f32 - 0.5, rng.f64() as f32 * 0.1]).collect();
    let qs: Vec<[f32; 3]> = (0..5000).map(|_| [rng.f64() as f32 - 0.5, rng.f64() as f32 - 0.5, rng.f64() as f32 * 0.1]).collect();
    let tree = Knn::new(&pts);
    for _ in 0..2 {
        let t = Instant::now();
        let (mut idx, mut off, mut pat) = (Vec::new(), Vec::new(), Vec::new());
        decoder_neighbours(&tree, &pts, &qs, cfg.k_decoder, &mut idx, &mut off);
        patches(&tree, &pts, &qs, cfg.k_patch, &mut pat);
        let t_knn = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let p = Tensor::<3>::from_data(
            TensorData::new(pat.iter().flat_map(|v| v.iter().copied()).collect::<Vec<_>>(), [5000, cfg.k_patch, 3]),
            &d,
        );
        let local = net.local.forward(p);
        let _ = local.to_data();
        let t_local = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let first = Tensor::<3>::ones([5000, cfg.k_decoder, cfg.latent], &d);
        let global = net.decoder.forward_from_first(first);
        let _ = global.to_data();
        let t_dec = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let _ = net.merge(global, local).into_data();
        let t_head = t.elapsed().as_secs_f64();
        println!(
            "5000 queries: kNN+patches {:.3} s, local {:.3} s, decoder (from first layer) {:.3} s, head {:.3} s",
            t_knn, t_local, t_dec, t_head
        );
    }
}
