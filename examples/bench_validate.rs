//! Validator benchmark: the checks the stitch runs on each window (every face a core face, so
//! no outward test) and the whole `validate`, on a mesh file; medians of a few runs.

use std::time::Instant;

use ppsurf_stream::mesh::meshio::read_mesh;
use ppsurf_stream::mesh::validate::{validate, validate_window};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let Some(path) = args.get(1) else {
        eprintln!("usage: bench_validate MESH.ply [RUNS]");
        std::process::exit(64);
    };
    let runs: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let mesh = read_mesh(std::path::Path::new(path)).expect("readable mesh");
    let core = vec![true; mesh.triangles.len()];
    let mut window = Vec::new();
    let mut report = None;
    for _ in 0..runs {
        let t = Instant::now();
        report = Some(validate_window(&mesh, &core));
        window.push(t.elapsed().as_secs_f64());
    }
    let t = Instant::now();
    let full = validate(&mesh);
    let full_secs = t.elapsed().as_secs_f64();
    let r = report.expect("one run");
    println!(
        "{} faces: window checks median {:.3} s over {runs} runs {:?}; validate {:.3} s ({}; self-intersections {})",
        mesh.triangles.len(),
        median(window.clone()),
        window.iter().map(|s| (s * 1000.0).round() / 1000.0).collect::<Vec<_>>(),
        full_secs,
        if full.is_valid() { "valid" } else { "invalid" },
        r.self_intersections.len()
    );
}
