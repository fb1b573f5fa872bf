//! Study of the learned field on a dense lattice against a ground truth: where the sign is wrong
//! and what a filter of the lattice values does to the mesh's topology (issue 5's genus check).
//!
//! `field_study dump SCAN GT RES OUT [WEIGHTS]`: normalises SCAN as `recon` does, evaluates the
//! field at every point of the (RES+1)³ lattice over [−0.5, 0.5]³ and writes `OUT.f32` (values,
//! x fastest) and `OUT.gt` (one byte per point: 1 inside the ground truth mesh GT, which is in
//! SCAN's coordinates, as `scan --normalized-mesh` writes it).
//!
//! `field_study mesh SCAN GRID RES OUT`: meshes the lattice values in GRID (`.f32` as above)
//! with region growing from SCAN's points and the default cleanup, writes OUT (model frame) and
//! prints components and genus.

use std::path::Path;

use ppsurf_stream::io::{ReadOptions, read_all};
use ppsurf_stream::mesh::grow::{GrowConfig, reconstruct};
use ppsurf_stream::mesh::validate::{InsideTester, validate};
use ppsurf_stream::mesh::{Lattice, Occupancy};

fn normalised(scan: &Path) -> (Vec<[f32; 3]>, [f64; 3], f64) {
    let (_, b, _) = read_all(scan, &ReadOptions::default()).expect("scan");
    ppsurf_stream::recon::normalise(&b.positions)
}

struct GridField {
    vals: Vec<f32>,
    n: usize,
    lattice: Lattice,
}

impl Occupancy for GridField {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), ppsurf_stream::error::MeshError> {
        out.clear();
        for p in points {
            let i = [0, 1, 2].map(|a| ((p[a] - self.lattice.origin[a]) / self.lattice.h).round() as i64);
            let inside = i.iter().all(|&c| c >= 0 && (c as usize) < self.n);
            out.push(if inside { self.vals[(i[2] as usize * self.n + i[1] as usize) * self.n + i[0] as usize] } else { 1.0 });
        }
        Ok(())
    }
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let res: usize = a.get(4).and_then(|s| s.parse().ok()).expect("usage: field_study dump|mesh SCAN GT|GRID RES OUT [WEIGHTS]");
    let n = res + 1;
    let h = 1.0 / res as f64;
    let lattice = Lattice { origin: [-0.5; 3], h };
    let (pts, centre, scale) = normalised(Path::new(&a[2]));
    match a[1].as_str() {
        "dump" => {
            let gt = ppsurf_stream::mesh::meshio::read_mesh(Path::new(&a[3])).expect("gt");
            let mut gtm = gt.clone();
            for p in &mut gtm.positions {
                *p = [0, 1, 2].map(|k| (p[k] - centre[k]) / scale);
            }
            let tester = InsideTester::new(&gtm);
            let wpath = a.get(6).map(std::path::PathBuf::from).unwrap_or_else(|| ppsurf_stream::recon::default_weights().expect("weights"));
            let (model, header) = ppsurf_stream::model::weights::load(&wpath, None, &burn::tensor::Device::flex()).expect("weights");
            let mut engine = ppsurf_stream::model::engine::Engine::new(&model, &header.net, pts, 10, 0);
            let mut q = Vec::with_capacity(n * n * n);
            for k in 0..n {
                for j in 0..n {
                    for i in 0..n {
                        q.push(lattice.world([i as i64, j as i64, k as i64]));
                    }
                }
            }
            use rayon::prelude::*;
            let inside: Vec<u8> = q.par_iter().map(|p| tester.inside(*p) as u8).collect();
            let qf: Vec<[f32; 3]> = q.iter().map(|p| p.map(|c| c as f32)).collect();
            let mut vals = Vec::new();
            engine.occupancy(&qf, &mut vals, 65536);
            let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
            std::fs::write(format!("{}.f32", a[5]), bytes).unwrap();
            std::fs::write(format!("{}.gt", a[5]), inside).unwrap();
        }
        "mesh" => {
            let b = std::fs::read(&a[3]).expect("grid");
            let vals: Vec<f32> = b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            assert_eq!(vals.len(), n * n * n, "grid size");
            let mut f = GridField { vals, n, lattice };
            // Off-lattice queries (refinement) would find no value: none.
            let gcfg =
                GrowConfig { refine_iterations: 0, batch_queries: 65536, domain: Some(([0; 3], [res as i64; 3])), ..Default::default() };
            let seeds: Vec<[f64; 3]> = pts.iter().map(|p| p.map(f64::from)).collect();
            let (mesh, gs) = reconstruct(lattice, &seeds, &mut f, &gcfg).expect("mesh");
            let r = validate(&mesh);
            println!(
                "faces {} components {} genus {:?} valid {} lattice_evaluations {}",
                mesh.triangles.len(),
                r.components,
                r.genus,
                r.is_valid(),
                gs.lattice_evaluations
            );
            mesh.write_ply(Path::new(&a[5]), Default::default()).unwrap();
        }
        m => panic!("unknown mode {m}"),
    }
}
