//! Times sample generation (scanner + queries) per shape.
use ppsurf_stream::synth::{generate, scanner::ScanConfig};
fn main() {
    let cfg = ScanConfig::default();
    let t = std::time::Instant::now();
    let mut pts = 0;
    for i in 0..8 {
        pts += generate(42, i, &cfg, 1000).num_points;
    }
    println!("8 shapes: {:.2} s per shape (one thread), {} points per shape", t.elapsed().as_secs_f64() / 8.0, pts / 8);
}
