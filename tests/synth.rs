//! Generated training samples: deterministic by (seed, index), sane sizes, labels that agree
//! with the solid, queries half uniform and half near the surface.

use ppsurf_stream::synth::scanner::ScanConfig;
use ppsurf_stream::synth::{NEAR_BAND, Variation, generate, generate_with};

/// Near-surface queries lie within the band of the surface: their labels flip under a small
/// move along some axis far more often than uniform ones.
const _: () = assert!(NEAR_BAND > 0.02 && NEAR_BAND < 0.025);

#[test]
fn samples_are_deterministic_and_labelled() {
    let cfg = ScanConfig { scans: (3, 5), ..ScanConfig::default() };
    for index in 0..6u64 {
        let a = generate(7, index, &cfg, 500);
        let b = generate(7, index, &cfg, 500);
        assert_eq!(a.sample.points, b.sample.points, "index {index}");
        assert_eq!(a.sample.labels, b.sample.labels);
        assert!(a.num_points >= 200, "index {index}: {} points", a.num_points);
        assert_eq!(a.sample.queries.len(), 500);
        let inside = a.sample.labels.iter().filter(|&&l| l == 1).count();
        assert!(inside > 10 && inside < 490, "index {index}: {inside} inside");
        // Points lie in the normalised cube (rotated): |p| ≤ √3/2 + noise.
        assert!(a.sample.points.iter().all(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() < 1.2));
    }
    let c = generate(8, 0, &cfg, 500);
    assert_ne!(c.sample.points, generate(7, 0, &cfg, 500).sample.points);
}

#[test]
fn synth_command_writes_the_same_bytes_twice() {
    let dir = tempfile::tempdir().unwrap();
    let run = |out: &std::path::Path| {
        let st = std::process::Command::new(env!("CARGO_BIN_EXE_ppsurf-stream"))
            .args(["synth", "--count", "2", "--queries", "100", "-q", "-o"])
            .arg(out)
            .status()
            .unwrap();
        assert!(st.success());
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    run(&a);
    run(&b);
    for name in ["sample_000000.ply", "sample_000001.ply", "sample_000001_queries.txt"] {
        assert_eq!(std::fs::read(a.join(name)).unwrap(), std::fs::read(b.join(name)).unwrap(), "{name}");
    }
    let q = std::fs::read_to_string(a.join("sample_000000_queries.txt")).unwrap();
    assert_eq!(q.lines().count(), 100);
}

/// Tile crops: the cloud is cut to a box plus a halo and the queries lie in the box; a fraction
/// of 0 leaves the whole-object stream untouched.
#[test]
fn crops_cut_the_cloud_and_keep_queries_in_the_box() {
    let cfg = ScanConfig { scans: (3, 5), ..ScanConfig::default() };
    let mut cropped = 0;
    for index in 0..8u64 {
        let whole = generate(7, index, &cfg, 400);
        assert_eq!(generate_with(7, index, &cfg, 400, Variation::default()).sample.points, whole.sample.points, "index {index}");
        let c = generate_with(7, index, &cfg, 400, Variation { crop_fraction: 1.0, ..Variation::default() });
        assert_eq!(c.sample.queries.len(), 400);
        if c.sample.points.len() == whole.sample.points.len() {
            continue; // the crop missed the surface: the whole object was kept
        }
        cropped += 1;
        assert!(c.sample.points.len() < whole.sample.points.len());
        // Rotation keeps distances: the query box (half-size ≤ 0.4) is centred where the
        // queries' extent is, and the kept points lie within the box plus the 0.1 halo.
        let q = &c.sample.queries;
        let centre: [f32; 3] = std::array::from_fn(|a| {
            let (lo, hi) = q.iter().fold((f32::MAX, f32::MIN), |(l, h), p| (l.min(p[a]), h.max(p[a])));
            0.5 * (lo + hi)
        });
        let dist = |p: &[f32; 3]| ((p[0] - centre[0]).powi(2) + (p[1] - centre[1]).powi(2) + (p[2] - centre[2]).powi(2)).sqrt();
        let qmax = q.iter().map(dist).fold(0f32, f32::max);
        let pmax = c.sample.points.iter().map(dist).fold(0f32, f32::max);
        assert!(qmax <= 0.4 * 3f32.sqrt() + 0.05, "index {index}: query radius {qmax}");
        assert!(pmax <= 0.5 * 3f32.sqrt() + 0.1, "index {index}: point radius {pmax}");
    }
    assert!(cropped >= 4, "only {cropped} of 8 samples were cropped");
}

/// Thin shapes: a fraction of 0 leaves the stream untouched, a fraction of 1 replaces every
/// solid, the shell share picks the family, and the thin families are thin (no point deeper inside than a tube's radius or a
/// hub's; the default families have thick parts).
#[test]
fn thin_shapes_are_thin_and_leave_the_default_stream_alone() {
    use ppsurf_stream::model::knn::Rng;
    use ppsurf_stream::synth::shapes::{Solid, random_shape, thin_shape};
    const WALL: (f64, f64) = (0.015, 0.06);
    let cfg = ScanConfig { scans: (3, 5), ..ScanConfig::default() };
    for index in 0..4u64 {
        let whole = generate(7, index, &cfg, 300);
        let none = generate_with(7, index, &cfg, 300, Variation { thin_fraction: 0.0, ..Variation::default() });
        assert_eq!(none.sample.points, whole.sample.points, "index {index}");
        let thin = generate_with(7, index, &cfg, 300, Variation { thin_fraction: 1.0, ..Variation::default() });
        assert_ne!(thin.sample.points, whole.sample.points, "index {index}");
        let inside = thin.sample.labels.iter().filter(|&&l| l == 1).count();
        assert!(inside > 5 && inside < 295, "index {index}: {inside} inside");
    }
    // The deepest inside point of a solid, over a 48³ grid of [-0.6, 0.6]³.
    let depth = |s: &Solid| {
        let mut d = 0f64;
        for i in 0..48 {
            for j in 0..48 {
                for k in 0..48 {
                    let p = [i, j, k].map(|c| -0.6 + 1.2 * (c as f64 + 0.5) / 48.0);
                    d = d.max(-s.sdf(p));
                }
            }
        }
        d
    };
    let (mut thin_max, mut default_max) = (0f64, 0f64);
    for seed in 0..12u64 {
        thin_max = thin_max.max(depth(&thin_shape(&mut Rng(seed), 0.5, WALL)));
        default_max = default_max.max(depth(&random_shape(&mut Rng(seed))));
    }
    assert!(thin_max > 0.005 && thin_max <= 0.1, "thin shapes reach {thin_max} deep");
    // The shell share picks the family: tubes are a union of parts, shells one rotated body.
    for seed in 0..8u64 {
        assert!(matches!(thin_shape(&mut Rng(seed), 0.0, WALL), Solid::Union(_)), "seed {seed}: share 0 gave a shell");
        assert!(matches!(thin_shape(&mut Rng(seed), 1.0, WALL), Solid::Xf { .. }), "seed {seed}: share 1 gave tubes");
    }
    assert!(default_max > 0.15, "the default families reach only {default_max}");
}

/// The shells' wall range and the thin shapes' noise cap: thinner walls give thinner shells
/// (the same draws otherwise), and the cap changes a thin shape's points only (the queries and
/// labels come from the clean hits), and nothing when no shape is thin.
#[test]
fn thin_walls_and_the_thin_noise_cap() {
    use ppsurf_stream::model::knn::Rng;
    use ppsurf_stream::synth::shapes::{Solid, thin_shape};
    // The deepest inside point over a 64³ grid of [-0.6, 0.6]³.
    let depth = |s: &Solid| {
        let mut d = 0f64;
        for i in 0..64 {
            for j in 0..64 {
                for k in 0..64 {
                    d = d.max(-s.sdf([i, j, k].map(|c| -0.6 + 1.2 * (c as f64 + 0.5) / 64.0)));
                }
            }
        }
        d
    };
    let mut much_thinner = 0;
    for seed in 0..8u64 {
        let (thin, thick) = (depth(&thin_shape(&mut Rng(seed), 1.0, (0.01, 0.01))), depth(&thin_shape(&mut Rng(seed), 1.0, (0.06, 0.06))));
        assert!(thin <= thick + 1e-12, "seed {seed}: wall 0.01 reaches {thin}, wall 0.06 {thick}");
        much_thinner += usize::from(thin < 0.5 * thick);
    }
    // A rim's hub is as deep whatever the wall; pipes, cups and bowls are not.
    assert!(much_thinner >= 3, "only {much_thinner} of 8 shells got much thinner");
    let cfg = ScanConfig { scans: (3, 5), ..ScanConfig::default() };
    let capped = Variation { thin_noise_max: 1e-9, ..Variation::default() };
    let mut changed = 0;
    for index in 0..4u64 {
        assert_eq!(generate_with(7, index, &cfg, 200, capped).sample.points, generate(7, index, &cfg, 200).sample.points, "index {index}");
        let all_thin = Variation { thin_fraction: 1.0, ..Variation::default() };
        let (a, b) =
            (generate_with(7, index, &cfg, 200, all_thin), generate_with(7, index, &cfg, 200, Variation { thin_fraction: 1.0, ..capped }));
        assert_eq!(a.sample.queries, b.sample.queries, "index {index}");
        assert_eq!(a.sample.labels, b.sample.labels, "index {index}");
        assert_eq!(a.sample.points.len(), b.sample.points.len(), "index {index}");
        changed += usize::from(a.sample.points != b.sample.points);
    }
    assert!(changed >= 3, "the cap changed only {changed} of 4 thin clouds");
}
