//! Tunnel closing (`mesh::topology`): the simple-point test against the meshes' own topology,
//! and membranes on analytic fields that close weak holes without bridging gaps.

use ppsurf_stream::error::MeshError;
use ppsurf_stream::mesh::grow::{GrowConfig, GrowStats, reconstruct};
use ppsurf_stream::mesh::topology::{is_simple, neighbour_offsets, topological_numbers};
use ppsurf_stream::mesh::validate::validate;
use ppsurf_stream::mesh::{Lattice, Occupancy, TriMesh};
use proptest::prelude::*;

/// A field given by a function of world points.
struct FnField<F: Fn([f64; 3]) -> f32>(F);

impl<F: Fn([f64; 3]) -> f32> Occupancy for FnField<F> {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        out.clear();
        out.extend(points.iter().map(|&p| (self.0)(p)));
        Ok(())
    }
}

/// Meshes `f` on the lattice of `n` steps over the unit cube, every cell seeded.
fn mesh<F: Fn([f64; 3]) -> f32>(f: F, n: i64, tunnel_logit: f32) -> (TriMesh, GrowStats) {
    let h = 1.0 / n as f64;
    let lat = Lattice { origin: [0.0; 3], h };
    let mut seeds = Vec::new();
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                seeds.push([(x as f64 + 0.5) * h, (y as f64 + 0.5) * h, (z as f64 + 0.5) * h]);
            }
        }
    }
    let cfg =
        GrowConfig { refine_iterations: 0, min_component_faces: 0, domain: Some(([0; 3], [n; 3])), tunnel_logit, ..Default::default() };
    reconstruct(lat, &seeds, &mut FnField(f), &cfg).expect("reconstruct")
}

/// Components and genus of a valid mesh.
fn topology(m: &TriMesh) -> (usize, i64) {
    let r = validate(m);
    assert!(r.is_valid(), "{}", r.failures());
    (r.components, r.genus.expect("closed"))
}

/// Sign field of a 6³ grid of booleans (true = inside) at lattice points.
fn grid_field(inside: Vec<bool>) -> impl Fn([f64; 3]) -> f32 {
    move |p| {
        let i = p.map(|c| (c * 5.0).round() as usize);
        if inside[i[0] + 6 * (i[1] + 6 * i[2])] { -1.0 } else { 1.0 }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]
    /// A point the test calls simple flips without changing the mesh's components or genus;
    /// one that creates or fills a component, or merges, splits, or opens or closes a loop on
    /// exactly one side, changes them.
    #[test]
    fn simple_points_are_the_flips_that_keep_the_meshes_topology(
        raw in (0.15f64..0.85).prop_flat_map(|w| proptest::collection::vec(proptest::bool::weighted(w), 216)),
        at in proptest::collection::vec(1usize..5, 3),
    ) {
        let idx = |q: [usize; 3]| q[0] + 6 * (q[1] + 6 * q[2]);
        let centre = [at[0], at[1], at[2]];
        let mask = neighbour_offsets().iter().enumerate().fold(0u32, |m, (k, o)| {
            let q = [0, 1, 2].map(|a| (centre[a] as i64 + o[a]) as usize);
            m | (raw[idx(q)] as u32) << k
        });
        let before = topology(&mesh(grid_field(raw.clone()), 5, 0.0).0);
        let mut flipped = raw.clone();
        flipped[idx(centre)] ^= true;
        let after = topology(&mesh(grid_field(flipped), 5, 0.0).0);
        if is_simple(mask) {
            prop_assert_eq!(before, after, "simple point {:?} mask {:#x}", centre, mask);
        } else if single_deviation(mask) {
            prop_assert_ne!(before, after, "non-simple point {:?} mask {:#x}", centre, mask);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]
    /// On random fields (many points between the two levels), tunnel closing writes a valid
    /// mesh with no more components and no higher genus than without it.
    #[test]
    fn tunnel_closing_never_adds_a_component_or_a_handle(
        raw in proptest::collection::vec(prop_oneof![Just(-1.0f32), Just(0.5f32), Just(2.0f32), -1.0f32..2.0], 512),
    ) {
        let field = |raw: Vec<f32>| move |p: [f64; 3]| {
            let i = p.map(|c| (c * 7.0).round() as usize);
            raw[i[0] + 8 * (i[1] + 8 * i[2])]
        };
        let (c0, g0) = topology(&mesh(field(raw.clone()), 7, 0.0).0);
        let (m, _) = mesh(field(raw), 7, 1.0);
        let (c1, g1) = topology(&m);
        prop_assert!(c1 <= c0 && g1 <= g0, "{c0} / {g0} -> {c1} / {g1}");
    }
}

/// Whether exactly one of the two topological numbers differs from 1 (then a flip always shows
/// in components or genus; with both off, changes may cancel).
fn single_deviation(mask: u32) -> bool {
    let (t, tb) = topological_numbers(mask);
    (t == 1) != (tb == 1)
}

/// A plate 5 steps thick over most of the cube, in lattice steps (negative inside), with a
/// round hole of radius 0.1 where the field is `hole` (weakly outside).
fn holed_plate(hole: f32) -> impl Fn([f64; 3]) -> f32 {
    move |p| {
        let h = 1.0 / 32.0;
        let d = ((p[0] - 0.5).abs() - 0.375).max((p[1] - 0.5).abs() - 0.375).max((p[2] - 0.5).abs() - 2.5 * h) / h;
        let r = ((p[0] - 0.5).powi(2) + (p[1] - 0.5).powi(2)).sqrt();
        if r < 0.1 && d < 0.0 { hole } else { d as f32 }
    }
}

#[test]
fn a_weak_hole_through_a_plate_is_closed_and_the_rest_of_the_plate_stays_as_it_was() {
    let (open, s0) = mesh(holed_plate(0.5), 32, 0.0);
    assert_eq!(topology(&open), (1, 1));
    assert_eq!(s0.tunnels.kept, 0);
    // Below the hole's value the tunnel stays.
    let (still, s1) = mesh(holed_plate(0.5), 32, 0.4);
    assert_eq!(topology(&still), (1, 1));
    assert_eq!(s1.tunnels.kept, 0);
    let (closed, s2) = mesh(holed_plate(0.5), 32, 1.0);
    assert_eq!(topology(&closed), (1, 0));
    assert!(s2.tunnels.kept > 0 && s2.tunnels.kept < s2.tunnels.added, "{:?}", s2.tunnels);
    // A one-point membrane: at most a disc's worth of points across the hole (π 3.2² ≈ 32).
    assert!(s2.tunnels.kept < 60, "{:?}", s2.tunnels);
    let far = |m: &TriMesh| {
        let mut v: Vec<[u64; 3]> = m
            .positions
            .iter()
            .filter(|p| ((p[0] - 0.5).powi(2) + (p[1] - 0.5).powi(2)).sqrt() > 0.16)
            .map(|p| p.map(f64::to_bits))
            .collect();
        v.sort_unstable();
        v
    };
    assert_eq!(far(&open), far(&closed), "the plate moved away from the hole");
}

#[test]
fn a_weak_gap_between_two_slabs_is_not_bridged() {
    // Two slabs 2 steps apart; the gap's field is 0.5, below τ = 1, everywhere between them.
    let gap = |p: [f64; 3]| {
        let h = 1.0 / 32.0;
        let d = ((p[0] - 0.5).abs() - 0.375).max((p[1] - 0.5).abs() - 0.375).max((p[2] - 0.5).abs() - 6.0 * h) / h;
        if d < 0.0 && (p[2] - 0.5).abs() < 1.01 * h { 0.5 } else { d as f32 }
    };
    let (plain, _) = mesh(gap, 32, 0.0);
    assert_eq!(topology(&plain), (2, 0));
    let (m, s) = mesh(gap, 32, 1.0);
    assert!(s.tunnels.added > 0, "{:?}", s.tunnels);
    assert_eq!(s.tunnels.kept, 0, "{:?}", s.tunnels);
    assert_eq!((m.positions, m.triangles), (plain.positions, plain.triangles));
}

#[test]
fn a_torus_whose_hole_is_clearly_outside_keeps_it() {
    let torus = |p: [f64; 3]| {
        let (x, y, z) = (p[0] - 0.5, p[1] - 0.5, p[2] - 0.5);
        let q = ((x * x + y * y).sqrt() - 0.25).hypot(z);
        ((q - 0.1) * 32.0) as f32
    };
    let (m, s) = mesh(torus, 32, 1.0);
    assert_eq!(topology(&m), (1, 1));
    assert_eq!(s.tunnels.kept, 0);
    // A higher level closes it: the hole's axis is 0.15 from the tube, 4.8 steps.
    let (m, s) = mesh(torus, 32, 6.0);
    assert_eq!(topology(&m), (1, 0));
    assert!(s.tunnels.kept > 0);
}

#[test]
fn a_tunnel_closed_at_both_mouths_leaves_no_cavity() {
    // A plate 9 steps thick whose hole is weakly outside (0.5) near both faces and clearly
    // outside (3) in the middle: τ = 1 closes each mouth, and the void between goes.
    let plate = |p: [f64; 3]| {
        let h = 1.0 / 32.0;
        let d = ((p[0] - 0.5).abs() - 0.375).max((p[1] - 0.5).abs() - 0.375).max((p[2] - 0.5).abs() - 4.5 * h) / h;
        let r = ((p[0] - 0.5).powi(2) + (p[1] - 0.5).powi(2)).sqrt();
        match (r < 0.1 && d < 0.0, (p[2] - 0.5).abs() > 2.5 * h) {
            (true, true) => 0.5,
            (true, false) => 3.0,
            _ => d as f32,
        }
    };
    assert_eq!(topology(&mesh(plate, 32, 0.0).0), (1, 1));
    let (m, s) = mesh(plate, 32, 1.0);
    assert_eq!(s.tunnels.cavities_removed, 1, "{:?}", s.tunnels);
    assert_eq!(topology(&m), (1, 0));
    assert!(m.signed_volume() > 0.0);
}
