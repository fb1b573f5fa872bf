//! Metrics on known pairs: a mesh against itself, and a sphere against a sphere 5 % larger
//! (analytic Chamfer 0.05 r per direction, IoU (1/1.05)³).

use ppsurf_stream::eval::evaluate;
use ppsurf_stream::mesh::Lattice;
use ppsurf_stream::mesh::analytic::{AnalyticOccupancy, Shape};
use ppsurf_stream::mesh::grow::{GrowConfig, reconstruct};

fn sphere_mesh(r: f64) -> ppsurf_stream::mesh::TriMesh {
    let shape = Shape::Sphere { centre: [0.0; 3], radius: r };
    let lat = Lattice { origin: [-0.6137, -0.6071, -0.6029], h: 1.2 / 160.0 };
    let mut occ = AnalyticOccupancy::new(shape);
    reconstruct(lat, &[[r, 0.0, 0.0]], &mut occ, &GrowConfig::default()).unwrap().0
}

#[test]
fn mesh_against_itself() {
    let m = sphere_mesh(0.3);
    let e = evaluate(&m, &m, 100_000);
    assert_eq!(e.iou, 1.0);
    assert_eq!(e.f1, 1.0);
    assert!(e.chamfer_x100 < 0.2, "{e:?}");
    assert!(e.normal_error < 0.02, "{e:?}");
    assert!(e.closed && e.manifold && e.components == 1 && e.genus == Some(0));
}

#[test]
fn sphere_against_a_sphere_five_percent_larger() {
    let (a, b) = (sphere_mesh(0.3), sphere_mesh(0.315));
    let e = evaluate(&a, &b, 100_000);
    let want_cd = 0.015 * 100.0; // 0.05 r in both directions
    assert!((e.chamfer_x100 - want_cd).abs() <= 0.02 * want_cd, "chamfer {} vs {want_cd}", e.chamfer_x100);
    let want_iou = (1.0f64 / 1.05).powi(3);
    assert!((e.iou - want_iou).abs() <= 0.01, "iou {} vs {want_iou}", e.iou);
    let want_f1 = 2.0 * want_iou / (1.0 + want_iou);
    assert!((e.f1 - want_f1).abs() <= 0.01, "f1 {} vs {want_f1}", e.f1);
    assert!(e.normal_error < 0.03, "{e:?}");
}
