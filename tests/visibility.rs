//! Carving open space and filling enclosed space (`mesh::visibility`) on a thin-walled cup: a
//! field that fills the cup (the learned field's mistake on rotor) is emptied, one that leaves
//! a hollow inside the cup's thick floor is filled, and a closed box keeps its inside.

use ppsurf_stream::error::MeshError;
use ppsurf_stream::mesh::grow::{GrowConfig, reconstruct};
use ppsurf_stream::mesh::validate::validate;
use ppsurf_stream::mesh::visibility::{Seen, Visibility, remove_voids};
use ppsurf_stream::mesh::{Lattice, Occupancy, TriMesh};

/// Cup: axis z, outer radius 0.35, wall 0.02 thick, from z = −0.3 (floor, 0.16 thick) open at
/// z = 0.3.
const R_OUT: f64 = 0.35;
const WALL: f64 = 0.02;
const Z_LO: f64 = -0.3;
const FLOOR: f64 = 0.16;
const Z_HI: f64 = 0.3;

fn in_cup(p: [f64; 3]) -> bool {
    let r = p[0].hypot(p[1]);
    (Z_LO..=Z_HI).contains(&p[2]) && r <= R_OUT && (r >= R_OUT - WALL || p[2] <= Z_LO + FLOOR)
}

/// Points on the cup's surface: both sides of the wall, the floor's faces and the rim, at a
/// spacing of about 0.006.
fn cup_points() -> Vec<[f64; 3]> {
    let mut pts = Vec::new();
    let step = 0.006;
    let nz = ((Z_HI - Z_LO) / step) as usize;
    for r in [R_OUT, R_OUT - WALL] {
        let nt = (std::f64::consts::TAU * r / step) as usize;
        for i in 0..=nz {
            let z = Z_LO + (Z_HI - Z_LO) * i as f64 / nz as f64;
            if r < R_OUT && z < Z_LO + FLOOR {
                continue;
            }
            for j in 0..nt {
                let t = std::f64::consts::TAU * j as f64 / nt as f64;
                pts.push([r * t.cos(), r * t.sin(), z]);
            }
        }
    }
    // Discs: the floor's bottom (full), its top (inside the wall), the rim's ring.
    for (z, r0, r1) in [(Z_LO, 0.0, R_OUT), (Z_LO + FLOOR, 0.0, R_OUT - WALL), (Z_HI, R_OUT - WALL, R_OUT)] {
        let mut r = r0;
        while r <= r1 + 1e-12 {
            let nt = ((std::f64::consts::TAU * r / step) as usize).max(1);
            for j in 0..nt {
                let t = std::f64::consts::TAU * j as f64 / nt as f64;
                pts.push([r * t.cos(), r * t.sin(), z]);
            }
            r += step;
        }
    }
    pts
}

/// A field over the model cube, carved by `vis` when given.
struct Carved<'a, F: Fn([f64; 3]) -> f32> {
    f: F,
    vis: Option<&'a Visibility>,
    fill: bool,
}

impl<F: Fn([f64; 3]) -> f32> Occupancy for Carved<'_, F> {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        out.clear();
        out.extend(points.iter().map(|&p| (self.f)(p)));
        if let Some(v) = self.vis {
            v.carve(points, out, self.fill);
        }
        Ok(())
    }
}

fn mesh<F: Fn([f64; 3]) -> f32>(f: F, seeds: &[[f64; 3]], vis: Option<&Visibility>, fill: bool) -> TriMesh {
    let n = 96;
    let lat = Lattice { origin: [-0.5; 3], h: 1.0 / n as f64 };
    let cfg = GrowConfig { refine_iterations: 0, domain: Some(([0; 3], [n; 3])), ..Default::default() };
    let (m, _) = reconstruct(lat, seeds, &mut Carved { f, vis, fill }, &cfg).expect("reconstruct");
    let r = validate(&m);
    assert!(r.is_valid(), "{}", r.failures());
    m
}

/// Volume of the cup's material.
fn cup_volume() -> f64 {
    let pi = std::f64::consts::PI;
    pi * (R_OUT * R_OUT - (R_OUT - WALL).powi(2)) * (Z_HI - Z_LO - FLOOR) + pi * R_OUT * R_OUT * FLOOR
}

#[test]
fn a_filled_cup_is_emptied_and_a_closed_box_keeps_its_inside() {
    let pts = cup_points();
    let vis = Visibility::new(&pts, [-0.5; 3], 1.0, 0.1).expect("visibility");
    // The cup's inside sees its mouth, its floor's inside and the wall's are not judged.
    assert_eq!(vis.seen(&[0.0, 0.0, 0.1]), Seen::Open);
    assert_eq!(vis.seen(&[0.0, 0.0, Z_LO + 0.5 * FLOOR]), Seen::Enclosed);
    assert_eq!(vis.seen(&[R_OUT - 0.5 * WALL, 0.0, 0.0]), Seen::Near);
    // The mistaken field: the whole cylinder inside.
    let solid = |p: [f64; 3]| if p[0].hypot(p[1]) <= R_OUT && (Z_LO..=Z_HI).contains(&p[2]) { -1.0 } else { 1.0 };
    let filled = mesh(solid, &pts, None, false).signed_volume();
    let carved_mesh = mesh(solid, &pts, Some(&vis), true);
    let carved = carved_mesh.signed_volume();
    let truth = cup_volume();
    assert!((filled - std::f64::consts::PI * R_OUT * R_OUT * (Z_HI - Z_LO)).abs() < 0.1 * filled, "filled {filled}");
    // Emptied down to the cup and the blocking band along its inside (2 voxels of half a local
    // radius): over two thirds of the wrong volume gone, none of the cup's.
    assert!(carved - truth < (filled - truth) / 3.0 && carved > truth, "carved {carved}, cup {truth}, solid {filled}");
    // Genus: the solid cylinder 0; the carved cup stays one closed component of genus 0.
    let r = validate(&carved_mesh);
    assert_eq!((r.components, r.genus), (1, Some(0)));
    // The exact cup is left as it is.
    let exact = |p: [f64; 3]| if in_cup(p) { -1.0 } else { 1.0 };
    let a = mesh(exact, &pts, None, false);
    let b = mesh(exact, &pts, Some(&vis), true);
    assert_eq!(a.positions, b.positions);
    assert_eq!(a.triangles, b.triangles);
    // A closed box's inside is never open.
    let mut boxed = Vec::new();
    for i in 0..=50 {
        for j in 0..=50 {
            let (u, v) = (-0.3 + 0.6 * i as f64 / 50.0, -0.3 + 0.6 * j as f64 / 50.0);
            for w in [-0.3, 0.3] {
                boxed.extend([[u, v, w], [u, w, v], [w, u, v]]);
            }
        }
    }
    let vb = Visibility::new(&boxed, [-0.5; 3], 1.0, 0.1).expect("visibility");
    for p in [[0.0, 0.0, 0.0], [0.2, -0.2, 0.1], [-0.25, 0.0, 0.25]] {
        assert_ne!(vb.seen(&p), Seen::Open, "{p:?}");
    }
}

#[test]
fn a_hollow_the_points_enclose_is_filled_only_with_fill_on() {
    let pts = cup_points();
    let vis = Visibility::new(&pts, [-0.5; 3], 1.0, 0.1).expect("visibility");
    // The exact cup with a bubble in its floor the points do not show (over 0.04 from them, out
    // of the blocking band). Growth from the points would never reach it: seeded everywhere.
    let bubble = |p: [f64; 3]| {
        let d = (p[0] * p[0] + p[1] * p[1] + (p[2] - Z_LO - 0.5 * FLOOR).powi(2)).sqrt();
        if in_cup(p) && d > 0.04 { -1.0 } else { 1.0 }
    };
    let every: Vec<[f64; 3]> =
        (0..48 * 48 * 48).map(|i| [i % 48, (i / 48) % 48, i / 2304].map(|c| -0.5 + (c as f64 + 0.5) / 48.0)).collect();
    let with_void = mesh(bubble, &every, None, false);
    let kept = mesh(bubble, &every, Some(&vis), false);
    let filled = mesh(bubble, &every, Some(&vis), true);
    let comps = |m: &TriMesh| validate(m).components;
    assert_eq!(comps(&with_void), 2, "the cup and its void");
    assert_eq!(comps(&kept), 2, "no fill: the void stays");
    assert_eq!(comps(&filled), 1, "fill: the void the points enclose is gone");
    // Void removal takes the void's wall away whole, and nothing else.
    let (cleaned, removed, faces) = remove_voids(with_void.clone());
    assert_eq!((comps(&cleaned), removed), (1, 1));
    assert_eq!(cleaned.triangles.len() as u64 + faces, with_void.triangles.len() as u64);
    assert!((cleaned.signed_volume() - cup_volume()).abs() < 0.1 * cup_volume());
    let (same, removed, _) = remove_voids(filled.clone());
    assert_eq!((same.triangles.len(), removed), (filled.triangles.len(), 0));
    // A hollow reaching into the blocking band (0.01 from the floor's faces, the band one local
    // radius): filled whole, the band part with the core, no shell of outside left round it.
    let wide = |p: [f64; 3]| {
        let d = (p[0] * p[0] + p[1] * p[1] + (p[2] - Z_LO - 0.5 * FLOOR).powi(2)).sqrt();
        if in_cup(p) && d > 0.07 { -1.0 } else { 1.0 }
    };
    assert_eq!(comps(&mesh(wide, &every, None, false)), 2);
    let m = mesh(wide, &every, Some(&vis), true);
    assert_eq!(comps(&m), 1);
    assert!((m.signed_volume() - cup_volume()).abs() < 0.05 * cup_volume(), "{} against {}", m.signed_volume(), cup_volume());
}
