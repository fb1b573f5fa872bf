//! Accuracy of a weights file on abc_minimal GT queries through the inference engine (TTA
//! latents, decoder over the whole cloud): `eval_queries WEIGHTS [test|train] [TTA_ROUNDS]`.

use std::path::Path;

use ppsurf_stream::model::engine::Engine;
use ppsurf_stream::model::trainloop::load_validation;
use ppsurf_stream::model::weights;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let w = Path::new(&args[1]);
    let split = args.get(2).map_or("test", String::as_str);
    let rounds: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(10);
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/abc_minimal");
    // load_validation reads trainset.txt; for the test split point it at a copy with testset.txt.
    let tmp = tempfile::tempdir().unwrap();
    let use_dir = if split == "test" {
        for sub in ["04_pts_vis", "05_query_pts", "05_query_dist"] {
            std::os::unix::fs::symlink(dir.join(sub), tmp.path().join(sub)).unwrap();
        }
        std::fs::copy(dir.join("testset.txt"), tmp.path().join("trainset.txt")).unwrap();
        tmp.path().to_path_buf()
    } else {
        dir.clone()
    };
    let shapes = load_validation(&use_dir).unwrap();
    let (model, header) = weights::load(w, None, &burn::tensor::Device::flex()).unwrap();
    let mut accs = Vec::new();
    for s in &shapes {
        let t = std::time::Instant::now();
        let mut e = Engine::new(&model, &header.net, s.points.clone(), rounds, 42);
        let mut out = Vec::new();
        e.occupancy(&s.queries, &mut out, 4096);
        let right = out.iter().zip(&s.labels).filter(|&(&f, &l)| u8::from(f < 0.0) == l).count();
        let acc = right as f64 / s.labels.len() as f64;
        println!("{} points: accuracy {acc:.4} ({:.1} s)", s.points.len(), t.elapsed().as_secs_f64());
        accs.push(acc);
    }
    println!("{split} split mean accuracy {:.4} over {} shapes", accs.iter().sum::<f64>() / accs.len() as f64, accs.len());
}
