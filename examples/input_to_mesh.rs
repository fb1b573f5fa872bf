//! Distance from every input point to a reconstructed mesh (approximated by its nearest
//! sample among 2 million uniform surface samples): the real-data check of the pipeline issue
//! ("90th percentile of input-point-to-mesh distance ≤ 2 h").
//!
//! `cargo run --release --example input_to_mesh -- INPUT MESH [H]`

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use ppsurf_stream::io::{ReadOptions, read_all};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 3 {
        eprintln!("usage: input_to_mesh INPUT MESH [H]");
        std::process::exit(64);
    }
    let (_, pts, _) = read_all(std::path::Path::new(&a[1]), &ReadOptions::default()).expect("input");
    let mesh = ppsurf_stream::mesh::meshio::read_mesh(std::path::Path::new(&a[2])).expect("mesh");
    // Samples relative to the first vertex, so f64 world coordinates keep their precision.
    let o = mesh.positions[0];
    let local = ppsurf_stream::mesh::TriMesh {
        positions: mesh.positions.iter().map(|p| [p[0] - o[0], p[1] - o[1], p[2] - o[2]]).collect(),
        triangles: mesh.triangles.clone(),
    };
    let (samples, _) = ppsurf_stream::eval::sample_surface(&local, 2_000_000, 42);
    let samples: Vec<[f64; 3]> = samples.iter().map(|p| p.map(f64::from)).collect();
    let tree = ImmutableKdTree::<f64, 3>::new_from_slice(&samples).expect("tree");
    let mut d: Vec<f64> = pts
        .positions
        .iter()
        .map(|p| tree.query(&[p[0] - o[0], p[1] - o[1], p[2] - o[2]]).nearest_one::<SquaredEuclidean<f64>>().execute().distance.sqrt())
        .collect();
    d.sort_by(f64::total_cmp);
    let q = |f: f64| d[((d.len() - 1) as f64 * f) as usize];
    let h: Option<f64> = a.get(3).and_then(|s| s.parse().ok());
    print!("points {} distance to mesh: median {:.4} p90 {:.4} p99 {:.4}", d.len(), q(0.5), q(0.9), q(0.99));
    if let Some(h) = h {
        print!(" (p90 = {:.2} h)", q(0.9) / h);
    }
    println!();
}
