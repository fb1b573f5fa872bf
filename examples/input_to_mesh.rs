//! Distance from every input point to a reconstructed mesh, exact (closest point on the
//! nearest triangle, found through a uniform grid of the triangles): the real-data check of the
//! pipeline issue ("90th percentile of input-point-to-mesh distance ≤ 2 h").
//!
//! `cargo run --release --example input_to_mesh -- INPUT MESH [H] [EVERY]` (`EVERY`: measure
//! every n-th input point only, for a quick figure on a 50M scan).
//!
//! It measured to the nearest of 2 million surface samples before: at 10M input points the
//! samples were ~2 cm apart, as far as the distances it reported (p90 1.39 h there against
//! 0.50 h on the 1M scan of the same block).

use rayon::prelude::*;

use ppsurf_stream::io::{ReadOptions, read_all};
use ppsurf_stream::mesh::distance::MeshDistance;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 3 {
        eprintln!("usage: input_to_mesh INPUT MESH [H] [EVERY]");
        std::process::exit(64);
    }
    let (_, pts, _) = read_all(std::path::Path::new(&a[1]), &ReadOptions::default()).expect("input");
    let mesh = ppsurf_stream::mesh::meshio::read_mesh(std::path::Path::new(&a[2])).expect("mesh");
    let grid = MeshDistance::new(&mesh);
    // Points farther than 64 cells (~128 edges) count as that far: outliers, not the mesh.
    let max_shell = 64;
    let far = max_shell as f64 * grid.cell();
    let every: usize = a.get(4).and_then(|s| s.parse().ok()).unwrap_or(1).max(1);
    let mut d: Vec<f64> =
        pts.positions.par_iter().step_by(every).map(|p| grid.distance(*p, max_shell).map_or(far, |d| d.min(far))).collect();
    d.sort_by(f64::total_cmp);
    let q = |f: f64| d[((d.len() - 1) as f64 * f) as usize];
    let h: Option<f64> = a.get(3).and_then(|s| s.parse().ok());
    print!("points {} distance to mesh: median {:.4} p90 {:.4} p99 {:.4}", d.len(), q(0.5), q(0.9), q(0.99));
    if let Some(h) = h {
        print!(" (p90 = {:.2} h)", q(0.9) / h);
    }
    println!();
}
