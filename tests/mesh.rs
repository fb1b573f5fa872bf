//! Region growing + marching cubes + validator on analytic fields (no model, no weights).

use ppsurf_stream::error::MeshError;
use ppsurf_stream::mesh::analytic::{AnalyticOccupancy, Shape};
use ppsurf_stream::mesh::grow::{GrowConfig, reconstruct};
use ppsurf_stream::mesh::validate::validate;
use ppsurf_stream::mesh::{Lattice, Occupancy, TriMesh};
use proptest::prelude::*;

/// Points on the zero set, found by bisection along rays from `inside` (one seed per ray).
fn surface_seeds(shape: &Shape, inside: [f64; 3], n: usize) -> Vec<[f64; 3]> {
    let mut out = Vec::new();
    for i in 0..n {
        // Fibonacci sphere directions.
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
        let r = (1.0 - z * z).sqrt();
        let phi = i as f64 * 2.399_963_229_728_653;
        let d = [r * phi.cos(), r * phi.sin(), z];
        let (mut lo, mut hi) = (0.0, 1.0);
        let at = |t: f64| [inside[0] + d[0] * t, inside[1] + d[1] * t, inside[2] + d[2] * t];
        if shape.sdf(at(lo)) >= 0.0 || shape.sdf(at(hi)) < 0.0 {
            continue;
        }
        for _ in 0..50 {
            let m = 0.5 * (lo + hi);
            if shape.sdf(at(m)) < 0.0 { lo = m } else { hi = m }
        }
        out.push(at(lo));
    }
    out
}

fn lattice(res: u32) -> Lattice {
    // Origin off the symmetric positions so lattice points rarely sit on the surface exactly.
    Lattice { origin: [-0.6 - 0.0137, -0.6 - 0.0071, -0.6 - 0.0029], h: 1.2 / res as f64 }
}

fn mesh_shape(shape: &Shape, inside: [f64; 3], res: u32, refine: u32) -> (TriMesh, u64) {
    let seeds = surface_seeds(shape, inside, 400);
    assert!(!seeds.is_empty());
    let mut occ = AnalyticOccupancy::new(shape.clone());
    let cfg = GrowConfig { refine_iterations: refine, ..Default::default() };
    let (mesh, stats) = reconstruct(lattice(res), &seeds, &mut occ, &cfg).expect("reconstruct");
    (mesh, stats.lattice_evaluations)
}

fn assert_valid(mesh: &TriMesh, what: &str) {
    let r = validate(mesh);
    assert!(r.is_valid(), "{what}: {}", r.failures());
}

fn max_abs_sdf(shape: &Shape, mesh: &TriMesh) -> f64 {
    mesh.positions.iter().map(|&p| shape.sdf(p).abs()).fold(0.0, f64::max)
}

fn sphere() -> Shape {
    Shape::Sphere { centre: [0.01, 0.02, 0.03], radius: 0.35 }
}

fn torus() -> Shape {
    Shape::Torus { centre: [0.0, 0.01, 0.0], major: 0.3, minor: 0.12 }
}

#[test]
fn sphere_and_torus_are_closed_with_right_genus_and_accuracy() {
    for res in [16, 32, 64, 128] {
        let h = 1.2 / res as f64;
        for (shape, inside, genus) in [(sphere(), [0.01, 0.02, 0.03], 0), (torus(), [0.3, 0.01, 0.0], 1)] {
            let (m0, _) = mesh_shape(&shape, inside, res, 0);
            assert_valid(&m0, &format!("{shape:?} res {res} no refinement"));
            assert_eq!(validate(&m0).genus, Some(genus), "{shape:?} res {res}");
            let e0 = max_abs_sdf(&shape, &m0);
            assert!(e0 <= 0.5 * h, "{shape:?} res {res}: max distance {e0} > 0.5 h");
            let (m3, _) = mesh_shape(&shape, inside, res, 3);
            assert_valid(&m3, &format!("{shape:?} res {res} refined"));
            let e3 = max_abs_sdf(&shape, &m3);
            assert!(e3 <= 0.05 * h, "{shape:?} res {res}: refined max distance {e3} = {} h > 0.05 h", e3 / h);
        }
    }
}

#[test]
fn rounded_box_two_spheres_plate_and_genus_three() {
    for res in [24, 48, 96] {
        let h = 1.2 / res as f64;
        let rbox = Shape::RoundedBox { centre: [0.0; 3], half: [0.3, 0.25, 0.2], radius: 0.06 };
        // Two spheres whose surfaces are 2 h apart.
        let r = 0.2;
        let two = Shape::Union(vec![
            Shape::Sphere { centre: [-(r + h), 0.0, 0.0], radius: r },
            Shape::Sphere { centre: [r + h, 0.0, 0.0], radius: r },
        ]);
        // A plate 3 h thick.
        let plate = Shape::RoundedBox { centre: [0.0; 3], half: [0.35, 0.35, 1.5 * h], radius: 0.0 };
        let g3 = Shape::genus_three();
        let cases: Vec<(Shape, Vec<[f64; 3]>, i64, usize)> = vec![
            (rbox.clone(), vec![[0.0; 3]], 0, 1),
            (two.clone(), vec![[-(r + h), 0.0, 0.0], [r + h, 0.0, 0.0]], 0, 2),
            (plate.clone(), vec![[0.0; 3]], 0, 1),
            (g3.clone(), vec![[-0.4, 0.0, 0.0], [0.0, 0.12, 0.0]], 3, 1),
        ];
        for (shape, insides, genus, comps) in cases {
            let mut seeds = Vec::new();
            for i in &insides {
                seeds.extend(surface_seeds(&shape, *i, 300));
            }
            let mut occ = AnalyticOccupancy::new(shape.clone());
            let (mesh, _) = reconstruct(lattice(res), &seeds, &mut occ, &GrowConfig::default()).unwrap();
            let rep = validate(&mesh);
            assert!(rep.is_valid(), "{shape:?} res {res}: {}", rep.failures());
            assert_eq!(rep.components, comps, "{shape:?} res {res}");
            assert_eq!(rep.genus, Some(genus), "{shape:?} res {res}: euler {}", rep.euler_characteristic);
            assert_eq!(rep.euler_characteristic, 2 * comps as i64 - 2 * genus);
        }
    }
}

/// Records every point and fails on a repeat.
struct CountingOcc {
    inner: AnalyticOccupancy,
    seen: std::collections::HashSet<[u64; 3]>,
    repeats: u64,
}

impl Occupancy for CountingOcc {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        for p in points {
            if !self.seen.insert(p.map(f64::to_bits)) {
                self.repeats += 1;
            }
        }
        self.inner.eval_batch(points, out)
    }
}

#[test]
fn evaluations_grow_with_area_and_no_point_is_evaluated_twice() {
    let shape = sphere();
    let seeds = surface_seeds(&shape, [0.01, 0.02, 0.03], 400);
    let mut counts = Vec::new();
    for res in [64u32, 128, 256, 512] {
        let mut occ = CountingOcc { inner: AnalyticOccupancy::new(shape.clone()), seen: Default::default(), repeats: 0 };
        let cfg = GrowConfig { refine_iterations: 0, ..Default::default() };
        let (mesh, stats) = reconstruct(lattice(res), &seeds, &mut occ, &cfg).unwrap();
        assert_eq!(occ.repeats, 0, "res {res}: lattice points evaluated twice");
        assert_eq!(stats.lattice_evaluations, occ.inner.evaluations);
        assert!(!mesh.triangles.is_empty());
        counts.push(stats.lattice_evaluations as f64);
    }
    for w in counts.windows(2) {
        let ratio = w[1] / w[0];
        assert!((3.5..=4.5).contains(&ratio), "evaluation growth per doubling {ratio} (counts {counts:?})");
    }
}

/// The sphere's signed distance with salt noise: about one in five lattice points less than
/// 2.5 h outside the surface reads inside (the learned field's bubbles and small handles, in
/// caricature). Which points flip depends only on the point, as the learned field's values do.
struct SaltedSphere {
    shape: Shape,
    h: f64,
    seen: std::collections::HashSet<[u64; 3]>,
    repeats: u64,
}

impl Occupancy for SaltedSphere {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        out.clear();
        for p in points {
            if !self.seen.insert(p.map(f64::to_bits)) {
                self.repeats += 1;
            }
            let d = self.shape.sdf(*p);
            let k = p.map(|c| (c / self.h).round() as i64);
            let hash = (k[0].wrapping_mul(73_856_093) ^ k[1].wrapping_mul(19_349_663) ^ k[2].wrapping_mul(83_492_791)).rem_euclid(5);
            out.push(if d > 0.0 && d < 2.5 * self.h && hash == 0 { (-0.5 * self.h) as f32 } else { d as f32 });
        }
        Ok(())
    }
}

#[test]
fn a_low_pass_removes_salt_noise_and_keeps_the_surface() {
    let shape = sphere();
    let seeds = surface_seeds(&shape, [0.01, 0.02, 0.03], 400);
    let lat = lattice(64);
    let run = |sigma: f64| {
        let mut occ = SaltedSphere { shape: shape.clone(), h: lat.h, seen: Default::default(), repeats: 0 };
        let cfg = GrowConfig { refine_iterations: 2, smooth_sigma_voxels: sigma, ..Default::default() };
        let (mesh, stats) = reconstruct(lat, &seeds, &mut occ, &cfg).unwrap();
        assert_eq!(occ.repeats, 0, "sigma {sigma}: a point evaluated twice");
        (mesh, stats, occ.seen.len() as u64)
    };
    let (raw, raw_stats, _) = run(0.0);
    let r = validate(&raw);
    assert!(r.is_valid(), "{}", r.failures());
    assert!(r.components > 1 || r.genus != Some(0), "the salt must spoil the raw mesh ({} components, genus {:?})", r.components, r.genus);
    assert_eq!(raw_stats.smoothing_evaluations, 0);
    let (smooth, stats, evaluated) = run(1.5);
    let r = validate(&smooth);
    assert!(r.is_valid(), "{}", r.failures());
    assert_eq!((r.components, r.genus), (1, Some(0)));
    // Every network evaluation is a raw one, made once; refinement is skipped with a low-pass.
    assert_eq!(stats.smoothing_evaluations, evaluated);
    assert_eq!(stats.refine_evaluations, 0);
    // The salt biases the mean outward-inward a little; the surface stays within half a voxel.
    let err = max_abs_sdf(&shape, &smooth);
    assert!(err <= 0.5 * lat.h, "max |sdf| {err} against h {}", lat.h);
}

/// A field given at lattice points of a small box; NaN-free, zeros included.
struct TableField {
    dims: [usize; 3],
    values: Vec<f32>,
}

impl Occupancy for TableField {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        out.clear();
        for p in points {
            let i = p.map(|c| c.round() as usize);
            out.push(self.values[i[0] + self.dims[0] * (i[1] + self.dims[1] * i[2])]);
        }
        Ok(())
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]
    #[test]
    fn random_small_fields_give_valid_meshes(
        nx in 2usize..6, ny in 2usize..6, nz in 2usize..6,
        raw in proptest::collection::vec(prop_oneof![Just(0.0f32), Just(-1.0f32), Just(1.0f32), -1.0f32..1.0], 216),
    ) {
        let dims = [nx, ny, nz];
        let values: Vec<f32> = raw[..nx * ny * nz].to_vec();
        let mut occ = TableField { dims, values };
        let lat = Lattice { origin: [0.0; 3], h: 1.0 };
        let hi = [nx as i64 - 1, ny as i64 - 1, nz as i64 - 1];
        let mut seeds = Vec::new();
        for z in -1..nz as i64 { for y in -1..ny as i64 { for x in -1..nx as i64 {
            seeds.push([x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5]);
        }}}
        let cfg = GrowConfig { refine_iterations: 0, min_component_faces: 0, domain: Some(([0; 3], hi)), ..Default::default() };
        let (mesh, _) = reconstruct(lat, &seeds, &mut occ, &cfg).unwrap();
        let r = validate(&mesh);
        prop_assert!(r.is_valid(), "{}", r.failures());
    }
}
