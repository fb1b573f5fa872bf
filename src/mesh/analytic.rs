//! Analytic stand-ins for the learned model: exact signed distance fields (f ≥ 0 outside), so
//! every stage can be tested without weights. Counts evaluations per point for the tests.

use super::Occupancy;
use crate::error::MeshError;

/// An analytic solid.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// Sphere.
    Sphere {
        /// Centre.
        centre: [f64; 3],
        /// Radius.
        radius: f64,
    },
    /// Torus around the z axis.
    Torus {
        /// Centre.
        centre: [f64; 3],
        /// Major radius.
        major: f64,
        /// Minor radius.
        minor: f64,
    },
    /// Axis-aligned box with rounded edges.
    RoundedBox {
        /// Centre.
        centre: [f64; 3],
        /// Half extents (including the rounding).
        half: [f64; 3],
        /// Edge radius.
        radius: f64,
    },
    /// Union of shapes.
    Union(Vec<Shape>),
    /// First minus the others.
    Difference(Box<Shape>, Vec<Shape>),
    /// Infinite cylinder along z.
    CylinderZ {
        /// Axis position (x, y).
        axis: [f64; 2],
        /// Radius.
        radius: f64,
    },
}

impl Shape {
    /// Signed distance (exact for primitives; sign exact for CSG).
    pub fn sdf(&self, p: [f64; 3]) -> f64 {
        match self {
            Shape::Sphere { centre, radius } => dist(p, *centre) - radius,
            Shape::Torus { centre, major, minor } => {
                let q = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
                let r = (q[0] * q[0] + q[1] * q[1]).sqrt() - major;
                (r * r + q[2] * q[2]).sqrt() - minor
            }
            Shape::RoundedBox { centre, half, radius } => {
                let q: [f64; 3] = std::array::from_fn(|a| (p[a] - centre[a]).abs() - (half[a] - radius));
                let outside = q.iter().map(|v| v.max(0.0).powi(2)).sum::<f64>().sqrt();
                let inside = q[0].max(q[1]).max(q[2]).min(0.0);
                outside + inside - radius
            }
            Shape::Union(v) => v.iter().map(|s| s.sdf(p)).fold(f64::INFINITY, f64::min),
            Shape::Difference(a, v) => v.iter().fold(a.sdf(p), |d, s| d.max(-s.sdf(p))),
            Shape::CylinderZ { axis, radius } => ((p[0] - axis[0]).powi(2) + (p[1] - axis[1]).powi(2)).sqrt() - radius,
        }
    }

    /// Genus of the solid's surface where known (test shapes).
    pub fn genus_three() -> Shape {
        let slab = Shape::RoundedBox { centre: [0.0; 3], half: [0.42, 0.16, 0.1], radius: 0.03 };
        let holes = (0..3).map(|i| Shape::CylinderZ { axis: [-0.26 + 0.26 * i as f64, 0.0], radius: 0.07 }).collect();
        Shape::Difference(Box::new(slab), holes)
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Occupancy from a shape, counting evaluations.
pub struct AnalyticOccupancy {
    /// The shape.
    pub shape: Shape,
    /// Points evaluated so far.
    pub evaluations: u64,
    /// Every point evaluated (for duplicate checks in tests), if enabled.
    pub log: Option<Vec<[f64; 3]>>,
}

impl AnalyticOccupancy {
    /// New, without a point log.
    pub fn new(shape: Shape) -> Self {
        AnalyticOccupancy { shape, evaluations: 0, log: None }
    }
}

impl Occupancy for AnalyticOccupancy {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        out.clear();
        out.extend(points.iter().map(|&p| self.shape.sdf(p) as f32));
        self.evaluations += points.len() as u64;
        if let Some(l) = &mut self.log {
            l.extend_from_slice(points);
        }
        Ok(())
    }
}
