//! Training data generated with exact ground truth: procedural solids, a virtual scanner and
//! training samples (normalised cloud, labelled queries).

pub mod scanner;
pub mod shapes;

use crate::model::batch::Sample;
use crate::model::knn::{Rng, mix_seed};
use scanner::{ScanConfig, scan};
use shapes::{Solid, random_rotation, random_shape};

/// Near-surface query band (reference §2: (1 + 5) / 256).
pub const NEAR_BAND: f64 = 0.0234;

/// A generated training sample and the solid it came from (normalised frame).
pub struct Generated {
    /// The sample (cloud, queries, labels).
    pub sample: Sample,
    /// Points in the cloud before subsampling.
    pub num_points: usize,
}

/// Normalised solid: `sdf(p) = inner.sdf(p · scale + centre) / scale`.
struct Normalised<'a> {
    inner: &'a Solid,
    centre: [f64; 3],
    scale: f64,
}

impl Normalised<'_> {
    fn sdf(&self, p: [f64; 3]) -> f64 {
        self.inner.sdf([p[0] * self.scale + self.centre[0], p[1] * self.scale + self.centre[1], p[2] * self.scale + self.centre[2]])
            / self.scale
    }
}

/// The sample for `index` of a run with `seed` (depends on nothing else).
pub fn generate(seed: u64, index: u64, scan_cfg: &ScanConfig, num_queries: usize) -> Generated {
    generate_with(seed, index, scan_cfg, num_queries, Variation::default())
}

/// What [`generate_with`] mixes into the whole-object stream; with both fractions 0 (the
/// default) it is [`generate`]'s stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Variation {
    /// Probability that a sample is a tile crop.
    pub crop_fraction: f64,
    /// Probability that the solid is a thin shape ([`shapes::thin_shape`]: tubes close to each
    /// other, thin open shells) instead of one of the default families.
    pub thin_fraction: f64,
    /// Share of the thin shapes that are shells (the rest are tubes).
    pub thin_shell_share: f64,
    /// Wall thickness range of the shells.
    pub thin_wall: (f64, f64),
    /// Cap on a thin shape's scan noise σ (0: none).
    pub thin_noise_max: f64,
}

impl Default for Variation {
    /// A default training run's variation (one source for the defaults: `[train]`'s).
    fn default() -> Self {
        Variation::of_run(&crate::config::TrainConfig::default())
    }
}

impl Variation {
    /// The variation a training run's `[train]` settings ask for.
    pub fn of_run(cfg: &crate::config::TrainConfig) -> Variation {
        Variation {
            crop_fraction: cfg.crop_fraction,
            thin_fraction: cfg.thin_fraction,
            thin_shell_share: cfg.thin_shell_share,
            thin_wall: (cfg.thin_wall_min, cfg.thin_wall_max),
            thin_noise_max: cfg.thin_noise_max,
        }
    }
}

/// Salt of the thin-shape draw: a stream of its own, so that the default families' draws
/// (and with them every sample that stays a default shape) are unchanged by it.
const THIN_SALT: u64 = 0x7417_5ba9_e11f_0d21;

/// Tile crops (what a tile of the pipeline sees): the query box's half-size range, and the
/// halo of points kept around it — all in the normalised frame (object = unit cube).
const CROP_HALF: (f64, f64) = (0.15, 0.4);
const CROP_HALO: f64 = 0.1;

/// Like [`generate`], but with probability `thin_fraction` the solid is a thin shape, and with
/// probability `crop_fraction` the sample is a tile crop: the cloud is cut to a random
/// axis-aligned box plus a halo and the queries lie inside the box, in the same frame and scale
/// (the pipeline keeps one scale and only recentres; the network is translation-invariant).
/// With both fractions 0 this is [`generate`]'s stream, sample for sample.
pub fn generate_with(seed: u64, index: u64, scan_cfg: &ScanConfig, num_queries: usize, variation: Variation) -> Generated {
    let crop_fraction = variation.crop_fraction;
    let mut rng = Rng(mix_seed(seed, index));
    let mut solid = random_shape(&mut rng);
    let mut scan_cfg = scan_cfg.clone();
    if variation.thin_fraction > 0.0 {
        let mut thin = Rng(mix_seed(seed ^ THIN_SALT, index));
        if thin.f64() < variation.thin_fraction {
            solid = shapes::thin_shape(&mut thin, variation.thin_shell_share, variation.thin_wall);
            if variation.thin_noise_max > 0.0 {
                // Same draws, a narrower range: the rest of the stream is unchanged.
                let m = variation.thin_noise_max;
                scan_cfg.noise = (scan_cfg.noise.0.min(m), scan_cfg.noise.1.min(m));
            }
        }
    }
    let scan_cfg = &scan_cfg;
    let (mut noisy, mut clean) = scan(&solid, 0.9, scan_cfg, &mut rng);
    if clean.len() < 200 {
        // A shape that the scans barely saw (tiny or thin): use a sphere instead.
        solid = Solid::Sphere { r: 0.3 };
        let s = scan(&solid, 0.9, scan_cfg, &mut rng);
        noisy = s.0;
        clean = s.1;
    }
    // Normalise by the clean hits' bounding box: centre, largest side = 1 (as the P2S data).
    let (lo, hi) = crate::mesh::bounds(&clean);
    let centre = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
    let scale = (0..3).map(|a| hi[a] - lo[a]).fold(1e-9, f64::max);
    let ns = Normalised { inner: &solid, centre, scale };
    let to_model = |p: &[f64; 3]| [0, 1, 2].map(|a| ((p[a] - centre[a]) / scale) as f32);
    let mut points: Vec<[f32; 3]> = noisy.iter().map(to_model).collect();
    let mut clean_m: Vec<[f64; 3]> = clean.iter().map(|p| [0, 1, 2].map(|a| (p[a] - centre[a]) / scale)).collect();
    // Query box: the unit cube, or a crop of it.
    let (mut qlo, mut qhi) = ([-0.5; 3], [0.5; 3]);
    let mut cropped = false;
    if crop_fraction > 0.0 && rng.f64() < crop_fraction {
        let half = CROP_HALF.0 + rng.f64() * (CROP_HALF.1 - CROP_HALF.0);
        let c: [f64; 3] = std::array::from_fn(|_| (rng.f64() - 0.5) * 0.7);
        let (blo, bhi) = (c.map(|v| v - half), c.map(|v| v + half));
        let inside = |p: [f64; 3], m: f64| (0..3).all(|a| p[a] >= blo[a] - m && p[a] <= bhi[a] + m);
        let kept: Vec<[f32; 3]> = points.iter().copied().filter(|p| inside(p.map(f64::from), CROP_HALO)).collect();
        let hits: Vec<[f64; 3]> = clean_m.iter().copied().filter(|&p| inside(p, 0.0)).collect();
        // A crop that misses the surface teaches nothing: keep the whole object then.
        if kept.len() >= 200 && hits.len() >= 50 {
            points = kept;
            clean_m = hits;
            (qlo, qhi) = (blo, bhi);
            cropped = true;
        }
    }
    // Whole objects keep near-surface queries that poke out of the cube (as before crops).
    let in_box = |p: [f64; 3]| !cropped || (0..3).all(|a| p[a] >= qlo[a] && p[a] <= qhi[a]);
    let uniform = |rng: &mut Rng| -> [f64; 3] { std::array::from_fn(|a| qlo[a] + rng.f64() * (qhi[a] - qlo[a])) };
    // Queries: half uniform in the box, half within ±NEAR_BAND of the surface.
    let mut queries = Vec::with_capacity(num_queries);
    let half = num_queries / 2;
    for _ in 0..half {
        queries.push(uniform(&mut rng));
    }
    let mut tries = 0;
    while queries.len() < num_queries && tries < 50 * num_queries {
        tries += 1;
        // Surface samples: random clean hits jittered, projected back onto the surface.
        let base = clean_m[rng.below(clean_m.len())];
        let mut p = [0, 1, 2].map(|a| base[a] + (rng.f64() - 0.5) * 0.05);
        for _ in 0..4 {
            let d = ns.sdf(p);
            let n = normal(&ns, p);
            p = [p[0] - d * n[0], p[1] - d * n[1], p[2] - d * n[2]];
        }
        if ns.sdf(p).abs() > 1e-4 {
            continue;
        }
        let n = normal(&ns, p);
        let off = (2.0 * rng.f64() - 1.0) * NEAR_BAND;
        let q = [p[0] + off * n[0], p[1] + off * n[1], p[2] + off * n[2]];
        if in_box(q) {
            queries.push(q);
        }
    }
    while queries.len() < num_queries {
        queries.push(uniform(&mut rng));
    }
    let labels = queries.iter().map(|&q| u8::from(ns.sdf(q) < 0.0)).collect();
    // One random rotation for cloud, queries (and so patches) alike.
    let rot = random_rotation(&mut rng);
    let rotf = |p: [f64; 3]| shapes::mul(&rot, p);
    let points: Vec<[f32; 3]> = points.iter().map(|p| rotf(p.map(f64::from)).map(|c| c as f32)).collect();
    let queries: Vec<[f32; 3]> = queries.iter().map(|&q| rotf(q).map(|c| c as f32)).collect();
    let num_points = points.len();
    Generated { sample: Sample { points, queries, labels }, num_points }
}

fn normal(s: &Normalised<'_>, p: [f64; 3]) -> [f64; 3] {
    let e = 1e-5;
    let g: [f64; 3] = std::array::from_fn(|a| {
        let mut q1 = p;
        let mut q0 = p;
        q1[a] += e;
        q0[a] -= e;
        s.sdf(q1) - s.sdf(q0)
    });
    let l = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt().max(1e-300);
    g.map(|v| v / l)
}

/// The paper's scan variants (noise σ in units of the normalised object, scans per object).
pub fn variant(name: &str) -> Option<ScanConfig> {
    let base = ScanConfig::default();
    Some(match name {
        "none" => ScanConfig { noise: (0.0, 0.0), ..base },
        "med" => ScanConfig { noise: (0.01, 0.01), ..base },
        "high" => ScanConfig { noise: (0.05, 0.05), ..base },
        "sparse" => ScanConfig { noise: (0.01, 0.01), scans: (5, 5), ..base },
        "dense" => ScanConfig { noise: (0.01, 0.01), scans: (30, 30), ..base },
        _ => return None,
    })
}

/// Normalises a mesh to the unit cube (bounding-box centre at 0, largest side 1) and scans it.
/// Returns the noisy points and the normalised mesh (both in the normalised frame).
pub fn scan_mesh(mesh: &crate::mesh::TriMesh, cfg: &ScanConfig, seed: u64) -> (Vec<[f64; 3]>, crate::mesh::TriMesh) {
    let (lo, hi) = crate::mesh::bounds(&mesh.positions);
    let c = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
    let s = (0..3).map(|a| hi[a] - lo[a]).fold(1e-12, f64::max);
    let norm = crate::mesh::TriMesh {
        positions: mesh.positions.iter().map(|p| [0, 1, 2].map(|a| (p[a] - c[a]) / s)).collect(),
        triangles: mesh.triangles.clone(),
    };
    let caster = crate::mesh::validate::InsideTester::new(&norm);
    let mut rng = Rng(seed);
    let (noisy, _) = scanner::scan_with(|o, d| caster.first_hit(o, d), cfg, &mut rng);
    (noisy, norm)
}
