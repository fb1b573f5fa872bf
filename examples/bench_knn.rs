//! Grid kNN cost per query in the two regimes the pipeline runs: the encoder's self-queries
//! (every point of a pass asks for its `k_conv` = 16 nearest) and the query path's lattice
//! points near the surface (32 nearest thinned points), on a sphere shell sorted by position
//! as a tiled run's blocks are. A third set has the lattice points one to six voxels off the
//! surface, which the growth reaches too (`max_distance_voxels` = 6).
//!
//! `cargo run --release --example bench_knn [-- POINTS]` (default 200,000 points: a keyed pass).

use std::time::Instant;

use ppsurf_stream::model::knn::{Knn, Rng};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let points: usize = std::env::args().nth(1).and_then(|v| v.parse().ok()).unwrap_or(200_000);
    let mut rng = Rng(3);
    let mut cloud: Vec<[f32; 3]> = (0..points)
        .map(|_| {
            let v = [rng.normal(), rng.normal(), rng.normal()];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            v.map(|c| (0.4 * c / n) as f32)
        })
        .collect();
    cloud.sort_by(|p, q| p[0].total_cmp(&q[0]).then(p[1].total_cmp(&q[1])).then(p[2].total_cmp(&q[2])));
    // Median spacing of a uniform shell: about sqrt(area / n); lattice points at 2 × that
    // (h = 4 × the input spacing, thinned to h / 2), within one h of the surface.
    let spacing = (4.0 * std::f64::consts::PI * 0.16 / points as f64).sqrt();
    let h = 2.0 * spacing;
    let n_side = ((0.4 + 6.0 * h) / h).ceil() as i64 + 1;
    let (mut lattice, mut far) = (Vec::new(), Vec::new());
    for i in -n_side..=n_side {
        for j in -n_side..=n_side {
            for k in -n_side..=n_side {
                let p = [i as f64 * h, j as f64 * h, k as f64 * h];
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                let off = (r - 0.4).abs();
                if off <= h {
                    lattice.push(p.map(|c| c as f32));
                } else if off <= 6.0 * h {
                    far.push(p.map(|c| c as f32));
                }
            }
        }
    }
    println!(
        "{points} points on a sphere shell, {} lattice queries within h of it, {} from h to 6 h (h = {h:.5})",
        lattice.len(),
        far.len()
    );
    let mut out = Vec::new();
    for (name, queries, k) in [("self, k 16", &cloud, 16usize), ("lattice, k 32", &lattice, 32), ("lattice 1-6 h off, k 32", &far, 32)] {
        let (mut build, mut search) = (Vec::new(), Vec::new());
        for _ in 0..5 {
            let t = Instant::now();
            let tree = Knn::new(&cloud);
            build.push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            tree.knn(queries, k, &mut out);
            search.push(t.elapsed().as_secs_f64());
        }
        let s = median(search);
        println!(
            "{name}: build {:.1} ms, search {:.1} ms = {:.0} ns per query (medians of 5; wall, all threads)",
            median(build) * 1e3,
            s * 1e3,
            s * 1e9 / queries.len() as f64
        );
    }
}
