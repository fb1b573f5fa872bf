//! Removal of the components the input does not support: a closed surface whose typical vertex
//! lies several point spacings from every input point was seen by no scan. On the learned
//! field these are voids deep inside solids, where the network guessed "outside" far from any
//! point (fandisk: a 16,622-face void a median 11.6 point spacings from the scan; BENCHMARKS.md,
//! session 40); real surfaces lie within a spacing or two of their points.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::TriMesh;

/// What [`remove_unsupported`] removed.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SupportStats {
    /// Components removed.
    pub removed_components: u64,
    /// Faces removed with them.
    pub removed_faces: u64,
}

/// Removes every component whose median vertex distance to the nearest of `points` exceeds
/// `max_median_distance`, except the largest (most faces; the first of equals), so that the
/// output is never emptied by a sparse scan. The median, not the nearest vertex, decides: a
/// void may touch the scanned surface at one spot. A non-positive or NaN limit, or no points,
/// leaves the mesh as it is.
pub fn remove_unsupported(mesh: TriMesh, points: &[[f64; 3]], max_median_distance: f64) -> (TriMesh, SupportStats) {
    let mut stats = SupportStats::default();
    if max_median_distance.is_nan() || max_median_distance <= 0.0 || points.is_empty() {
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
    let others: Vec<usize> = (0..vcomp.len()).filter(|&v| vcomp[v] != u32::MAX && vcomp[v] != largest).collect();
    let dist: Vec<f64> = others
        .par_iter()
        .map(|&v| tree.query(&mesh.positions[v]).nearest_one::<SquaredEuclidean<f64>>().execute().distance.sqrt())
        .collect();
    let mut per: Vec<Vec<f64>> = vec![Vec::new(); n];
    for (&v, d) in others.iter().zip(dist) {
        per[vcomp[v] as usize].push(d);
    }
    let unsupported: Vec<bool> = per
        .iter_mut()
        .map(|d| {
            if d.is_empty() {
                return false;
            }
            let m = d.len() / 2;
            d.select_nth_unstable_by(m, f64::total_cmp);
            d[m] > max_median_distance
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

    /// An outward octahedron of radius `r` around `c` (8 faces).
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

    #[test]
    fn a_void_far_from_the_points_goes_and_supported_shells_stay() {
        let mut m = TriMesh::default();
        octahedron([0.0; 3], 1.0, false, &mut m); // the object, its points on it
        octahedron([0.0; 3], 0.2, true, &mut m); // a void deep inside
        octahedron([3.0, 0.0, 0.0], 0.3, false, &mut m); // a second, scanned part
        assert!(m.signed_volume() > 0.0);
        let mut points: Vec<[f64; 3]> = m.positions[..6].to_vec();
        points.extend_from_slice(&m.positions[12..]);
        let (out, s) = remove_unsupported(m.clone(), &points, 0.5);
        assert_eq!(s, SupportStats { removed_components: 1, removed_faces: 8 });
        assert_eq!(out.triangles.len(), 16);
        assert_eq!(out.triangle_components().iter().max(), Some(&1));
        // The same as the mesh built without the void (vertices in first-use order).
        let mut want = TriMesh::default();
        octahedron([0.0; 3], 1.0, false, &mut want);
        octahedron([3.0, 0.0, 0.0], 0.3, false, &mut want);
        assert_eq!(out, want.retain_triangles(|_| true));
        // A limit beyond the void's distance (0.8) keeps it; no limit keeps everything.
        assert_eq!(remove_unsupported(m.clone(), &points, 0.9).0, m);
        assert_eq!(remove_unsupported(m.clone(), &points, 0.0).0, m);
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
