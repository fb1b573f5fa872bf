//! Removal of the components the input does not support: a closed surface whose typical vertex
//! lies far from the input, measured in the local point spacing there, was seen by no scan. On
//! the learned field these are voids deep inside solids, where the network guessed "outside"
//! far from any point (fandisk: a 16,622-face void whose median vertex lies 3.1 local radii
//! from the scan; real surfaces and their bubbles and detached parts stay under 1; BENCHMARKS.md,
//! session 40). The local radius, not one spacing for the whole scan, so that a sparsely sampled
//! part of a scan keeps its surface.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::TriMesh;

/// A point's local radius is the distance to the farthest of its this many nearest input points
/// (itself included): a median 2.0–3.0 nearest-neighbour spacings on the test scans (bunny,
/// fandisk, rotor; noisy ones at the low end; session 40), steadier than one spacing against
/// noise and duplicates.
pub const RADIUS_NEIGHBOURS: usize = 8;

/// Distance from `p` to the farthest of its `k` nearest points in `tree` (itself included when
/// it is one of them): the local radius of [`RADIUS_NEIGHBOURS`] points.
pub fn local_radius(tree: &ImmutableKdTree<f64, 3>, p: &[f64; 3], k: std::num::NonZero<usize>) -> f64 {
    tree.query(p).nearest_n::<SquaredEuclidean<f64>>(k).execute().iter().map(|r| r.distance).fold(0.0f64, f64::max).sqrt()
}

/// What [`remove_unsupported`] removed.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SupportStats {
    /// Components removed.
    pub removed_components: u64,
    /// Faces removed with them.
    pub removed_faces: u64,
}

/// Removes every component whose median vertex lies farther than `max_radii` local radii from
/// the input — a vertex's distance to its nearest point `p`, over `p`'s local radius
/// ([`RADIUS_NEIGHBOURS`]) — except the largest (most faces; the first of equals), so that the
/// output is never emptied. The median, not the nearest vertex, decides: a void may touch the
/// scanned surface at one spot. A non-positive or NaN limit, or no points, leaves the mesh as
/// it is.
pub fn remove_unsupported(mesh: TriMesh, points: &[[f64; 3]], max_radii: f64) -> (TriMesh, SupportStats) {
    let mut stats = SupportStats::default();
    if max_radii.is_nan() || max_radii <= 0.0 || points.is_empty() {
        return (mesh, stats);
    }
    let comps = mesh.triangle_components();
    let n = comps.iter().map(|&c| c as usize + 1).max().unwrap_or(0);
    if n <= 1 {
        return (mesh, stats);
    }
    let mut faces = vec![0usize; n];
    for &c in &comps {
        faces[c as usize] += 1;
    }
    let largest = (0..n).fold(0, |b, c| if faces[c] > faces[b] { c } else { b }) as u32;
    let mut vcomp = vec![u32::MAX; mesh.positions.len()];
    for (t, &c) in mesh.triangles.iter().zip(&comps) {
        for &v in t {
            vcomp[v as usize] = c;
        }
    }
    let Ok(tree) = ImmutableKdTree::<f64, 3>::new_from_slice(points) else { return (mesh, stats) };
    // Only the other components' vertices are measured (the largest stays anyway).
    let others: Vec<usize> = (0..vcomp.len()).filter(|&v| vcomp[v] != u32::MAX && vcomp[v] != largest).collect();
    let nearest: Vec<(f64, u32)> = others
        .par_iter()
        .map(|&v| {
            let r = tree.query(&mesh.positions[v]).nearest_one::<SquaredEuclidean<f64>>().execute();
            (r.distance.sqrt(), r.item)
        })
        .collect();
    let k = std::num::NonZero::new(RADIUS_NEIGHBOURS.min(points.len())).expect("points is not empty");
    let mut wanted: Vec<u32> = nearest.iter().map(|n| n.1).collect();
    wanted.sort_unstable();
    wanted.dedup();
    let radius: FxHashMap<u32, f64> = wanted.par_iter().map(|&p| (p, local_radius(&tree, &points[p as usize], k))).collect();
    let mut per: Vec<Vec<f64>> = vec![Vec::new(); n];
    for (&v, &(d, p)) in others.iter().zip(&nearest) {
        // A point with all its neighbours on top of it has no radius: only a vertex on it is near.
        let r = radius[&p];
        per[vcomp[v] as usize].push(if d == 0.0 {
            0.0
        } else if r > 0.0 {
            d / r
        } else {
            f64::INFINITY
        });
    }
    let unsupported: Vec<bool> = per
        .iter_mut()
        .map(|d| {
            if d.is_empty() {
                return false;
            }
            let m = d.len() / 2;
            d.select_nth_unstable_by(m, f64::total_cmp);
            d[m] > max_radii
        })
        .collect();
    stats.removed_components = unsupported.iter().filter(|&&u| u).count() as u64;
    stats.removed_faces = comps.iter().filter(|&&c| unsupported[c as usize]).count() as u64;
    if stats.removed_components == 0 {
        return (mesh, stats);
    }
    (mesh.retain_triangles(|i| !unsupported[comps[i] as usize]), stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An octahedron of radius `r` around `c` (8 faces), outward or inward.
    fn octahedron(c: [f64; 3], r: f64, inward: bool, into: &mut TriMesh) {
        let base = into.positions.len() as u32;
        for a in 0..3 {
            for s in [1.0, -1.0] {
                let mut p = c;
                p[a] += s * r;
                into.positions.push(p);
            }
        }
        // Vertices: 0 +x, 1 −x, 2 +y, 3 −y, 4 +z, 5 −z.
        for (i, j, k) in [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)] {
            let t = if inward { [base + i, base + k, base + j] } else { [base + i, base + j, base + k] };
            into.triangles.push(t);
        }
    }

    fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    }

    #[test]
    fn a_void_far_from_the_points_goes_and_supported_shells_stay() {
        let mut m = TriMesh::default();
        octahedron([0.0; 3], 1.0, false, &mut m); // the object, its points on it
        octahedron([0.0; 3], 0.2, true, &mut m); // a void deep inside
        octahedron([3.0, 0.0, 0.0], 0.3, false, &mut m); // a second, scanned part
        assert!(m.signed_volume() > 0.0);
        let mut points: Vec<[f64; 3]> = m.positions[..6].to_vec();
        points.extend_from_slice(&m.positions[12..]);
        // The void's median ratio, by brute force: each vertex's distance to its nearest point
        // over that point's distance to its 8th nearest, itself included.
        let mut ratios: Vec<f64> = m.positions[6..12]
            .iter()
            .map(|&v| {
                let p = *points.iter().min_by(|a, b| dist(**a, v).total_cmp(&dist(**b, v))).unwrap();
                let mut d: Vec<f64> = points.iter().map(|&q| dist(q, p)).collect();
                d.sort_by(f64::total_cmp);
                dist(p, v) / d[RADIUS_NEIGHBOURS - 1]
            })
            .collect();
        ratios.sort_by(f64::total_cmp);
        let ratio = ratios[ratios.len() / 2];
        let (out, s) = remove_unsupported(m.clone(), &points, 0.9 * ratio);
        assert_eq!(s, SupportStats { removed_components: 1, removed_faces: 8 });
        let mut want = TriMesh::default();
        octahedron([0.0; 3], 1.0, false, &mut want);
        octahedron([3.0, 0.0, 0.0], 0.3, false, &mut want);
        assert_eq!(out, want.retain_triangles(|_| true), "the mesh without the void, vertices in first-use order");
        // A limit beyond the void's distance keeps it; no limit keeps everything.
        assert_eq!(remove_unsupported(m.clone(), &points, 1.1 * ratio).0, m);
        assert_eq!(remove_unsupported(m.clone(), &points, 0.0).0, m);
    }

    #[test]
    fn distance_counts_in_the_local_spacing_so_sparse_parts_stay() {
        // Two parts scanned at their vertices and at ±1 % of them (18 points each), the second
        // 10× larger, so 10× sparser; around each a shell 0.2 farther out. Off the dense part
        // that is 1.4 local radii, off the sparse part 0.14: one global spacing could not tell.
        let mut m = TriMesh::default();
        octahedron([0.0; 3], 0.1, false, &mut m);
        octahedron([10.0, 0.0, 0.0], 1.0, false, &mut m);
        octahedron([0.0; 3], 0.3, false, &mut m);
        octahedron([10.0, 0.0, 0.0], 1.2, false, &mut m);
        let mut points = Vec::new();
        for (c, r) in [(0.0, 0.1), (10.0, 1.0)] {
            for f in [0.99, 1.0, 1.01] {
                let mut part = TriMesh::default();
                octahedron([c, 0.0, 0.0], r * f, false, &mut part);
                points.extend(part.positions);
            }
        }
        let (out, s) = remove_unsupported(m.clone(), &points, 0.5);
        assert_eq!(s.removed_components, 1, "only the shell off the dense part goes");
        assert_eq!(out.triangles.len(), 24);
        assert!(out.positions.iter().any(|p| (p[0] - 11.2).abs() < 1e-12), "the shell off the sparse part stays");
        assert!(!out.positions.iter().any(|p| (p[0] - 0.3).abs() < 1e-12));
    }

    #[test]
    fn the_largest_component_stays_even_when_no_point_is_near() {
        let mut m = TriMesh::default();
        octahedron([0.0; 3], 1.0, false, &mut m);
        octahedron([5.0, 0.0, 0.0], 0.5, false, &mut m); // as many faces: the first of equals is the largest
        let (out, s) = remove_unsupported(m.clone(), &[[100.0, 0.0, 0.0]], 1.0);
        assert_eq!(s.removed_components, 1);
        let mut want = TriMesh::default();
        octahedron([0.0; 3], 1.0, false, &mut want);
        assert_eq!(out, want.retain_triangles(|_| true));
        // Alone, the largest is kept whatever the distance.
        let mut one = TriMesh::default();
        octahedron([0.0; 3], 1.0, false, &mut one);
        assert_eq!(remove_unsupported(one.clone(), &[[100.0, 0.0, 0.0]], 1.0).0, one);
    }
}
