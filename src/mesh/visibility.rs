//! What the scan's free space says (`mesh.carve_escape`, `mesh.remove_voids`,
//! `mesh.fill_enclosed`; `recon`): a lattice point outside the input's blocking band from which
//! a share of straight rays leaves the object's box without passing within about a local radius
//! of an input point lies in open space; one from which every ray is blocked lies in space the
//! input encloses, which no scanner sees into. The learned field is overruled at such points:
//! carved to outside, filled to inside. Its mistakes there are the insides of open containers
//! it fills — rotor's thin-walled cup, whose two wall sides its patches cannot tell apart — and
//! hollows it leaves in thick parts (rotor's flange, fandisk's voids at high noise). Near the
//! input (within the band) the network decides, so the surface stays where it puts it — but
//! for the band round a thick enclosed core, which the fill takes too ([`Visibility::fills`]).
//! The fill gives rotor its genus and, against the abc shapes' ground truth, IoU +0.10 to +0.12
//! on three of the ten; an enclosed voxel is confirmed by finer rays
//! ([`ENCLOSED_DIRECTIONS`]), so that a narrow opening does not let the fill take open space.
//! Removing whole voids ([`remove_voids`]) is safe.
//!
//! Why rays and not a flood fill from the box: a flood reaches the inside of a solid through any
//! scan shadow wider than the band, while a ray test needs the opening to fill a share of the
//! sphere of directions. Measured on dense lattices of the field (BENCHMARKS.md, Meshing,
//! "Carving what the scan saw", session 44): in a sample of the points outside the band that
//! the network and the ground truth both put inside, on 20 scans and 10 abc scans with scan
//! shadows, none saw 10 % of the rays escape but on one abc shape (87 of 210 there), while 99 %
//! of rotor's wrongly filled cup did; of the points both put outside, 0–0.5 % were enclosed.

use kiddo::ImmutableKdTree;
use std::sync::atomic::{AtomicU8, Ordering};

use rayon::prelude::*;

use super::TriMesh;

/// Rays cast from each tested point (a Fibonacci sphere: even spread, deterministic).
pub const DIRECTIONS: usize = 64;
/// Rays that confirm an enclosed voxel: where none of the [`DIRECTIONS`] rays leaves the cube,
/// these (a finer Fibonacci sphere) must all be blocked too. An opening that fills less than a
/// 64th of the sphere of directions — a slot between parts of an object, seen only through the
/// scan's shadows — slips between the 64 rays, and the fill took the open space behind it (abc
/// 00994122: a block between three parts; 00010071: its main component 13 % over the truth's
/// volume). 1,024 found a little more on 00010071 (1 / 2 against 256's 2 / 3) at 1.5× the
/// time of the largest abc shape (BENCHMARKS.md, session 45).
pub const ENCLOSED_DIRECTIONS: usize = 256;
/// A voxel within this many voxels (Chebyshev) of one holding an input point blocks rays, and
/// points in it are not judged: near the surface the network decides.
pub const BLOCK_VOXELS: usize = 2;
/// The voxel is half the median local radius (distance to the 8th nearest input point, itself
/// included: [`super::support::RADIUS_NEIGHBOURS`]), so that the blocking band, ±2 voxels, is
/// one local radius and the sampled surface stops rays; at most this many voxels per side.
pub const MAX_VOXELS_PER_SIDE: usize = 256;
/// The bits of a cache byte holding a [`Seen`] code.
const SEEN_BITS: u8 = 0x07;
/// Cache flag: the voxel's second answer (deep core, or band fill) is known ...
const KNOWN: u8 = 0x08;
/// ... and is yes.
const YES: u8 = 0x10;
/// Cache flag: the confirming rays ([`ENCLOSED_DIRECTIONS`]) were cast from this voxel ...
const CONFIRMED: u8 = 0x20;
/// ... and one of them left the cube.
const CONFIRM_LEAVES: u8 = 0x40;
/// The value a carved point gets: plainly outside, of the size the network gives open space
/// near a surface.
pub const CARVED_LOGIT: f32 = 2.0;

/// The blocking voxels over a cube and the ray test on them: at most 256³ voxels, two bytes
/// each (blocked, cached answer), so 34 MB at most whatever the input.
pub struct Visibility {
    g: usize,
    lo: [f64; 3],
    voxel: f64,
    blocked: Vec<bool>,
    dirs: Vec<[f64; 3]>,
    confirm: Vec<[f64; 3]>,
    need: usize,
    /// Per voxel, once computed (0 = not yet): what its centre sees ([`SEEN_BITS`]; a lattice
    /// point is judged by its voxel, which holds about 8 lattice points at the default
    /// resolution) and, in [`KNOWN`] / [`YES`], [`Visibility::deep`] for a voxel outside the
    /// band or the band fill ([`Visibility::fills`]) for one in it, and, in [`CONFIRMED`] /
    /// [`CONFIRM_LEAVES`], the confirming rays' answer. Flags are set with `fetch_or`: racing
    /// threads compute the same bits, so no store undoes another's.
    cache: Vec<AtomicU8>,
}

impl Visibility {
    /// Flags for `points` within the cube `lo .. lo + side`; a point is open when at least
    /// `min_escape` of the rays leave the cube (0: never). `None` with no points or
    /// `min_escape` not in [0, 1].
    pub fn new(points: &[[f64; 3]], lo: [f64; 3], side: f64, min_escape: f64) -> Option<Self> {
        if points.is_empty() || !(0.0..=1.0).contains(&min_escape) || side.is_nan() || side <= 0.0 {
            return None;
        }
        let radius = median_local_radius(points);
        let g = ((side / (0.5 * radius)).ceil() as usize).clamp(16, MAX_VOXELS_PER_SIDE);
        let voxel = side / g as f64;
        let mut raw = vec![false; g * g * g];
        for p in points {
            if let Some(i) = voxel_of(p, lo, voxel, g) {
                raw[i] = true;
            }
        }
        let blocked = dilate(&raw, g, BLOCK_VOXELS);
        let (dirs, confirm) = (fibonacci(DIRECTIONS), fibonacci(ENCLOSED_DIRECTIONS));
        let need = if min_escape > 0.0 { ((min_escape * DIRECTIONS as f64).ceil() as usize).clamp(1, DIRECTIONS) } else { usize::MAX };
        let cache = (0..blocked.len()).map(|_| AtomicU8::new(0)).collect();
        Some(Visibility { g, lo, voxel, blocked, dirs, confirm, need, cache })
    }

    /// What the rays from the centre of `p`'s voxel see: [`Seen::Open`] when the voxel lies
    /// outside the blocking band and at least the threshold's share of the rays leave the cube
    /// unblocked, [`Seen::Enclosed`] when it lies outside the band and every ray is blocked,
    /// else [`Seen::Near`] or [`Seen::Between`]. Points outside the cube are [`Seen::Near`]
    /// (not judged).
    pub fn seen(&self, p: &[f64; 3]) -> Seen {
        match self.coarse(p) {
            (Seen::Enclosed, Some(i)) if !self.enclosed_voxel(i) => Seen::Between,
            (seen, _) => seen,
        }
    }

    /// What the [`DIRECTIONS`] rays alone see from `p`'s voxel, and the voxel (none outside
    /// the cube): enough to tell [`Seen::Open`], and [`Seen::Enclosed`] before it is
    /// confirmed; a blocked voxel is [`Seen::Near`].
    fn coarse(&self, p: &[f64; 3]) -> (Seen, Option<usize>) {
        match voxel_of(p, self.lo, self.voxel, self.g) {
            Some(i) if self.blocked[i] => (Seen::Near, Some(i)),
            Some(i) => (self.seen_voxel(i), Some(i)),
            None => (Seen::Near, None),
        }
    }

    /// Voxel `i` (not blocked) is enclosed: no ray of the [`DIRECTIONS`] and none of the
    /// [`ENCLOSED_DIRECTIONS`] leaves. The confirming rays are cast only when this is asked —
    /// by the fill, not by the carving — and once per voxel: from an enclosed voxel every one
    /// of them is traced to where it is blocked, and every voxel of a solid's inside beyond the
    /// band is enclosed to the 64 rays.
    fn enclosed_voxel(&self, i: usize) -> bool {
        self.seen_voxel(i) == Seen::Enclosed
            && !self.memo(i, CONFIRMED, CONFIRM_LEAVES, || {
                let p = self.centre(i);
                self.confirm.iter().any(|d| self.escapes(p, d))
            })
    }

    /// The answer held in voxel `i`'s `known` / `yes` cache bits, computed by `answer` the
    /// first time. Racing threads compute the same answer, so `fetch_or` undoes no other's bits.
    fn memo(&self, i: usize, known: u8, yes: u8, answer: impl FnOnce() -> bool) -> bool {
        let bits = self.cache[i].load(Ordering::Relaxed);
        if bits & known != 0 {
            return bits & yes != 0;
        }
        let answer = answer();
        self.cache[i].fetch_or(known | if answer { yes } else { 0 }, Ordering::Relaxed);
        answer
    }

    /// Whether `f` holds for one of the voxels within `k` (Chebyshev) of voxel `i`, clipped to
    /// the cube, asked in index order until one does. Plain loops: the fill asks this of 7³
    /// voxels per band voxel, where an iterator chain measured slower.
    fn any_around(&self, i: usize, k: usize, mut f: impl FnMut(usize) -> bool) -> bool {
        let (g, c) = (self.g, self.coords(i));
        let r = |a: usize| c[a].saturating_sub(k)..=(c[a] + k).min(g - 1);
        for z in r(2) {
            for y in r(1) {
                for x in r(0) {
                    if f((z * g + y) * g + x) {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Voxel `i`'s integer coordinates (x fastest).
    fn coords(&self, i: usize) -> [usize; 3] {
        [i % self.g, (i / self.g) % self.g, i / (self.g * self.g)]
    }

    fn centre(&self, i: usize) -> [f64; 3] {
        let c = self.coords(i);
        [0, 1, 2].map(|a| self.lo[a] + (c[a] as f64 + 0.5) * self.voxel)
    }

    /// What the [`DIRECTIONS`] rays see from voxel `i` (not blocked), cached.
    fn seen_voxel(&self, i: usize) -> Seen {
        let known = self.cache[i].load(Ordering::Relaxed) & SEEN_BITS;
        if known != 0 {
            return Seen::from_code(known);
        }
        let seen = self.rays_from(self.centre(i));
        self.cache[i].fetch_or(seen as u8, Ordering::Relaxed);
        seen
    }

    /// The test of the [`DIRECTIONS`] rays from `p` (not in a blocked voxel).
    fn rays_from(&self, p: [f64; 3]) -> Seen {
        let mut escaped = 0;
        for d in &self.dirs {
            if self.escapes(p, d) {
                escaped += 1;
                if escaped >= self.need {
                    return Seen::Open;
                }
            }
        }
        if escaped > 0 { Seen::Between } else { Seen::Enclosed }
    }

    /// Whether the ray from `p` along `d`, marched in half-voxel steps, leaves the cube before
    /// it enters a blocked voxel.
    fn escapes(&self, p: [f64; 3], d: &[f64; 3]) -> bool {
        let step = 0.5 * self.voxel;
        let mut x = p;
        loop {
            x = [0, 1, 2].map(|a| x[a] + step * d[a]);
            match voxel_of(&x, self.lo, self.voxel, self.g) {
                None => return true,
                Some(j) if self.blocked[j] => return false,
                Some(_) => {}
            }
        }
    }

    /// Whether the fill takes `p`: its voxel is [`Seen::Enclosed`], or it lies in the blocking
    /// band within [`BLOCK_VOXELS`] + 1 of a voxel that is enclosed with all 26 neighbours
    /// ([`Visibility::deep`]). The band part of a hollow, between its core and the input, would
    /// otherwise stay outside as a shell round the filled core, full of handles where channels
    /// in the band open it (abc 00010071, rotor's flange); only a thick core reaches into the
    /// band, so the few enclosed voxels beside a noisy surface grow no blobs.
    pub fn fills(&self, p: &[f64; 3]) -> bool {
        match self.coarse(p) {
            (Seen::Enclosed, Some(i)) => self.enclosed_voxel(i),
            // A blocked voxel: its cache byte holds no code, only this answer.
            (Seen::Near, Some(i)) => self.memo(i, KNOWN, YES, || self.any_around(i, BLOCK_VOXELS + 1, |j| self.deep(j))),
            _ => false,
        }
    }

    /// Voxel `j` and its 26 neighbours are all enclosed (none blocked): the core of a hollow.
    /// Cached per voxel: a lattice point in the band asks about its 7³ voxels, and
    /// neighbouring points ask about the same ones.
    fn deep(&self, j: usize) -> bool {
        !self.blocked[j]
            && self.memo(j, KNOWN, YES, || {
                // The 64 rays first: the confirming ones only where all 27 pass them.
                self.coords(j).iter().all(|&v| v > 0 && v + 1 < self.g)
                    && !self.any_around(j, 1, |i| self.blocked[i] || self.seen_voxel(i) != Seen::Enclosed)
                    && !self.any_around(j, 1, |i| !self.enclosed_voxel(i))
            })
    }

    /// Sets every inside value (`< 0`) whose point is [`Seen::Open`] to [`CARVED_LOGIT`] and,
    /// with `fill`, every outside value whose point [`Visibility::fills`] takes to
    /// −[`CARVED_LOGIT`]; returns how many of each.
    pub fn carve(&self, points: &[[f64; 3]], values: &mut [f32], fill: bool) -> (u64, u64) {
        values
            .par_iter_mut()
            .zip(points.par_iter())
            .map(|(v, p)| {
                if *v < 0.0 {
                    if self.coarse(p).0 == Seen::Open {
                        *v = CARVED_LOGIT;
                        return (1, 0);
                    }
                } else if fill && self.fills(p) {
                    *v = -CARVED_LOGIT;
                    return (0, 1);
                }
                (0, 0)
            })
            .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1))
    }
}

/// What a point's rays see ([`Visibility::seen`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Seen {
    /// Within the blocking band of the input, or outside the cube: not judged.
    Near = 1,
    /// Enough rays leave the cube: open space.
    Open,
    /// Every ray is blocked by the input, the [`ENCLOSED_DIRECTIONS`] confirming ones too.
    Enclosed,
    /// Some rays leave, too few.
    Between,
}

impl Seen {
    fn from_code(c: u8) -> Seen {
        match c {
            1 => Seen::Near,
            2 => Seen::Open,
            3 => Seen::Enclosed,
            _ => Seen::Between,
        }
    }
}

/// Removes every closed component of negative volume — the wall of a void inside the object:
/// no scan sees into a closed hollow, so with [`Seen::Enclosed`] space filled, a void left is
/// the network's (the part of it within the blocking band, which the fill cannot judge).
/// Returns the mesh and how many components and faces went.
pub fn remove_voids(mesh: TriMesh) -> (TriMesh, u64, u64) {
    let comps = mesh.triangle_components();
    let n = comps.iter().map(|&c| c as usize + 1).max().unwrap_or(0);
    if n <= 1 {
        return (mesh, 0, 0);
    }
    let void: Vec<bool> = mesh.component_volumes(&comps, n).iter().map(|&v| v < 0.0).collect();
    let removed = void.iter().filter(|&&v| v).count() as u64;
    if removed == 0 {
        return (mesh, 0, 0);
    }
    let faces = comps.iter().filter(|&&c| void[c as usize]).count() as u64;
    (mesh.retain_triangles(|i| !void[comps[i] as usize]), removed, faces)
}

/// `n` unit vectors on a Fibonacci sphere: an even spread, deterministic.
fn fibonacci(n: usize) -> Vec<[f64; 3]> {
    (0..n)
        .map(|i| {
            let t = (i as f64 + 0.5) / n as f64;
            let phi = (1.0 - 2.0 * t).acos();
            let theta = std::f64::consts::PI * (1.0 + 5f64.sqrt()) * (i as f64 + 0.5);
            [theta.cos() * phi.sin(), theta.sin() * phi.sin(), phi.cos()]
        })
        .collect()
}

/// The voxel holding `p`, none outside the cube (or NaN). No `floor`: a coordinate in
/// `[0, g)` truncates to its floor, and `floor` is a libm call that was 8 % of the samples of
/// a large filled hollow's `recon` (abc 00016513), every ray step calling it three times.
fn voxel_of(p: &[f64; 3], lo: [f64; 3], voxel: f64, g: usize) -> Option<usize> {
    let mut i = [0usize; 3];
    for a in 0..3 {
        let c = (p[a] - lo[a]) / voxel;
        if !(c >= 0.0 && c < g as f64) {
            return None;
        }
        i[a] = c as usize;
    }
    Some((i[2] * g + i[1]) * g + i[0])
}

/// Chebyshev dilation by `k` voxels: a 1-D running OR along each axis in turn.
fn dilate(grid: &[bool], g: usize, k: usize) -> Vec<bool> {
    let mut cur = grid.to_vec();
    for stride in [1, g, g * g] {
        let mut next = vec![false; cur.len()];
        for (i, out) in next.iter_mut().enumerate() {
            let c = (i / stride) % g;
            let (a, b) = (c.saturating_sub(k), (c + k).min(g - 1));
            let base = i - c * stride;
            *out = (a..=b).any(|t| cur[base + t * stride]);
        }
        cur = next;
    }
    cur
}

/// Median over (a stride sample of at most 20,000) points of the distance to the 8th nearest.
fn median_local_radius(points: &[[f64; 3]]) -> f64 {
    let Ok(tree) = ImmutableKdTree::<f64, 3>::new_from_slice(points) else { return 0.0 };
    let k = std::num::NonZero::new(super::support::RADIUS_NEIGHBOURS.min(points.len())).expect("points is not empty");
    let stride = points.len().div_ceil(20_000).max(1);
    let mut r: Vec<f64> = points.par_iter().step_by(stride).map(|p| super::support::local_radius(&tree, p, k)).collect();
    let m = r.len() / 2;
    r.select_nth_unstable_by(m, f64::total_cmp);
    r[m]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on a sphere of radius `r` (Fibonacci), minus a polar cap above `cap_z` (an open
    /// bowl when `cap_z < r`).
    fn sphere(r: f64, n: usize, cap_z: f64) -> Vec<[f64; 3]> {
        fibonacci(n).into_iter().map(|d| d.map(|c| r * c)).filter(|p| p[2] <= cap_z).collect()
    }

    #[test]
    fn a_closed_sphere_hides_its_inside_and_an_open_bowl_shows_it() {
        let closed = sphere(0.3, 40_000, 1.0);
        let v = Visibility::new(&closed, [-0.5; 3], 1.0, 0.25).unwrap();
        assert_eq!(v.seen(&[0.0, 0.0, 0.0]), Seen::Enclosed);
        assert_eq!(v.seen(&[0.1, -0.1, 0.05]), Seen::Enclosed);
        // Outside, far from the surface, most rays leave.
        assert_eq!(v.seen(&[0.42, 0.42, 0.0]), Seen::Open);
        // Near the surface nothing is judged.
        assert_eq!(v.seen(&[0.0, 0.0, 0.305]), Seen::Near);
        // The bowl: the cap above z = 0.1 cut away; from its centre the opening fills a third of
        // the sphere of directions, from near its bottom a ninth.
        let bowl = sphere(0.3, 40_000, 0.1);
        let v = Visibility::new(&bowl, [-0.5; 3], 1.0, 0.25).unwrap();
        assert_eq!(v.seen(&[0.0, 0.0, 0.0]), Seen::Open);
        assert_eq!(v.seen(&[0.0, 0.0, -0.25]), Seen::Between, "deep in the bowl the opening is small");
    }

    #[test]
    fn a_narrow_opening_between_the_coarse_rays_is_found_by_the_confirming_ones() {
        let (coarse, fine) = (fibonacci(DIRECTIONS), fibonacci(ENCLOSED_DIRECTIONS));
        let angle = |a: &[f64; 3], b: &[f64; 3]| (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).clamp(-1.0, 1.0).acos();
        let gap = |d: &[f64; 3]| coarse.iter().map(|c| angle(c, d)).fold(f64::INFINITY, f64::min);
        // The confirming direction farthest from every coarse one.
        let d = *fine.iter().max_by(|a, b| gap(a).total_cmp(&gap(b))).unwrap();
        assert!(gap(&d) > 0.3, "{}", gap(&d));
        // A closed sphere of radius 0.3 with a hole of radius 0.05 round d: wider than the
        // blocking band (about 0.009 here), narrower than the gap between coarse rays.
        let pts: Vec<[f64; 3]> = sphere(0.3, 40_000, 1.0).into_iter().filter(|p| angle(&p.map(|x| x / 0.3), &d) > 0.05 / 0.3).collect();
        let v = Visibility::new(&pts, [-0.5; 3], 1.0, 0.25).unwrap();
        assert_eq!(v.seen(&[0.0; 3]), Seen::Between, "the confirming rays leave through the hole");
        let mut coarse_only = Visibility::new(&pts, [-0.5; 3], 1.0, 0.25).unwrap();
        coarse_only.confirm.clear();
        assert_eq!(coarse_only.seen(&[0.0; 3]), Seen::Enclosed, "the 64 rays alone miss it");
    }

    #[test]
    fn carve_changes_only_inside_values_of_exterior_points() {
        let bowl = sphere(0.3, 40_000, 0.1);
        let v = Visibility::new(&bowl, [-0.5; 3], 1.0, 0.25).unwrap();
        let pts = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.0, -0.1], [0.0, 0.0, -0.25]];
        let mut vals = [-3.0, 0.5, -1.0, -2.0];
        let (n, filled) = v.carve(&pts, &mut vals, false);
        assert_eq!(filled, 0);
        assert_eq!(vals[1], 0.5, "outside values stay");
        assert_eq!(vals[0], CARVED_LOGIT);
        assert_eq!(vals[3], -2.0);
        assert_eq!(n as usize, vals.iter().filter(|&&x| x == CARVED_LOGIT).count());
    }

    #[test]
    fn dilation_is_a_chebyshev_cube() {
        let g = 9;
        let mut grid = vec![false; g * g * g];
        grid[(4 * g + 4) * g + 4] = true;
        let d = dilate(&grid, g, 2);
        for z in 0..g {
            for y in 0..g {
                for x in 0..g {
                    let want = [x, y, z].iter().all(|&c| (2..=6).contains(&c));
                    assert_eq!(d[(z * g + y) * g + x], want, "{x} {y} {z}");
                }
            }
        }
    }

    #[test]
    fn rejects_what_it_cannot_judge() {
        assert!(Visibility::new(&[], [-0.5; 3], 1.0, 0.25).is_none());
        let pts = sphere(0.3, 1000, 1.0);
        assert!(Visibility::new(&pts, [-0.5; 3], 1.0, -0.1).is_none());
        assert!(Visibility::new(&pts, [-0.5; 3], 1.0, 1.5).is_none());
        let v = Visibility::new(&pts, [-0.5; 3], 1.0, 0.25).unwrap();
        assert_eq!(v.seen(&[2.0, 0.0, 0.0]), Seen::Near);
    }

    #[test]
    fn voxel_of_takes_the_floor_of_each_coordinate_and_nothing_outside_the_cube() {
        let at = |x: f64| voxel_of(&[x, 0.5, 0.5], [0.0; 3], 0.5, 4);
        // x voxels 0..4 of 0.5; y = z = voxel 1: index 1·4·4 + 1·4 + x = 20 + x.
        assert_eq!(at(0.0), Some(20));
        assert_eq!(at(-0.0), Some(20));
        assert_eq!(at(0.499_999), Some(20));
        assert_eq!(at(0.5), Some(21));
        assert_eq!(at(1.999_999), Some(23));
        assert_eq!(at(-1e-12), None, "just below the cube is outside, not voxel 0");
        assert_eq!(at(2.0), None);
        assert_eq!(at(f64::NAN), None);
        assert_eq!(at(f64::INFINITY), None);
        assert_eq!(at(f64::NEG_INFINITY), None);
    }
}
