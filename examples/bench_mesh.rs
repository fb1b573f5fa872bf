//! Meshing benchmark: marching cubes over a dense cached field (cells/s, one thread), and the
//! evaluation counts and accuracy of region growing on an analytic sphere.

use std::time::Instant;

use ppsurf_stream::mesh::Lattice;
use ppsurf_stream::mesh::analytic::{AnalyticOccupancy, Shape};
use ppsurf_stream::mesh::grow::{GrowConfig, extract_dense_counts, reconstruct};

fn main() {
    let n = 256usize;
    let sphere = Shape::Sphere { centre: [0.01, 0.02, 0.03], radius: 0.35 };
    let h = 1.2 / (n - 1) as f64;
    let mut values = vec![0f32; n * n * n];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let p = [-0.6 + x as f64 * h, -0.6 + y as f64 * h, -0.6 + z as f64 * h];
                values[x + n * (y + n * z)] = sphere.sdf(p) as f32;
            }
        }
    }
    let cells = ((n - 1) * (n - 1) * (n - 1)) as f64;
    let mut rates = Vec::new();
    let mut tris = 0;
    for _ in 0..5 {
        let t = Instant::now();
        let (nt, _) = extract_dense_counts(&values, [n, n, n]);
        tris = nt;
        rates.push(cells / t.elapsed().as_secs_f64() / 1e6);
    }
    rates.sort_by(f64::total_cmp);
    println!("dense MC {n}^3 points ({cells:.0} cells, {tris} triangles): median {:.1} M cells/s over 5 runs {:?}", rates[2], rates);
    // Region growing on the sphere.
    let seeds = vec![[0.36, 0.02, 0.03]];
    let mut prev = 0.0;
    for res in [64u32, 128, 256, 512] {
        let lat = Lattice { origin: [-0.6137, -0.6071, -0.6029], h: 1.2 / res as f64 };
        for refine in [0u32, 1, 2, 3] {
            let mut occ = AnalyticOccupancy::new(sphere.clone());
            let t = Instant::now();
            let (m, st) = reconstruct(lat, &seeds, &mut occ, &GrowConfig { refine_iterations: refine, ..Default::default() }).unwrap();
            let dt = t.elapsed().as_secs_f64();
            let errs: Vec<f64> = m.positions.iter().map(|&p| sphere.sdf(p).abs() / lat.h).collect();
            let max = errs.iter().copied().fold(0.0, f64::max);
            let mean = errs.iter().sum::<f64>() / errs.len() as f64;
            let ratio =
                if refine == 0 && prev > 0.0 { format!(", growth x{:.2}", st.lattice_evaluations as f64 / prev) } else { String::new() };
            if refine == 0 {
                prev = st.lattice_evaluations as f64;
            }
            println!(
                "sphere res {res} refine {refine}: lattice evals {}, refine evals {}, {} faces, max |d| {max:.4} h, mean {mean:.5} h, {dt:.2} s{ratio}",
                st.lattice_evaluations,
                st.refine_evaluations,
                m.triangles.len()
            );
        }
    }
}
