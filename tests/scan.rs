//! The virtual scanner on a mesh: noise-free scans lie on the surface, noisy ones scatter with
//! the variant's σ, and the same seed gives the same points.

use ppsurf_stream::mesh::Lattice;
use ppsurf_stream::mesh::analytic::{AnalyticOccupancy, Shape};
use ppsurf_stream::mesh::grow::{GrowConfig, reconstruct};
use ppsurf_stream::synth::{scan_mesh, variant};

#[test]
fn scans_of_a_sphere_mesh() {
    let shape = Shape::Sphere { centre: [0.0; 3], radius: 0.4 };
    let lat = Lattice { origin: [-0.6137, -0.6071, -0.6029], h: 1.2 / 128.0 };
    let (mesh, _) = reconstruct(lat, &[[0.4, 0.0, 0.0]], &mut AnalyticOccupancy::new(shape), &GrowConfig::default()).unwrap();
    // Normalised: diameter 1 → radius 0.5.
    let dev = |pts: &[[f64; 3]]| {
        pts.iter().map(|p| ((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 0.5).abs()).sum::<f64>() / pts.len() as f64
    };
    let (none, _) = scan_mesh(&mesh, &variant("none").unwrap(), 1);
    assert!(none.len() > 5000, "{} points", none.len());
    assert!(dev(&none) < 1e-3, "noise-free deviation {}", dev(&none));
    let (high, norm) = scan_mesh(&mesh, &variant("high").unwrap(), 1);
    // Range noise σ = 0.05 along rays: mean |radial deviation| ≈ σ·√(2/π)·(cos of incidence) ≈ 0.02–0.04.
    let d = dev(&high);
    assert!((0.015..0.05).contains(&d), "noisy deviation {d}");
    assert_eq!(scan_mesh(&mesh, &variant("sparse").unwrap(), 7).0, scan_mesh(&mesh, &variant("sparse").unwrap(), 7).0);
    assert!(scan_mesh(&mesh, &variant("sparse").unwrap(), 7).0.len() < scan_mesh(&mesh, &variant("dense").unwrap(), 7).0.len());
    assert_eq!(norm.triangles.len(), mesh.triangles.len());
}
