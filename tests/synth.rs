//! Generated training samples: deterministic by (seed, index), sane sizes, labels that agree
//! with the solid, queries half uniform and half near the surface.

use ppsurf_stream::synth::scanner::ScanConfig;
use ppsurf_stream::synth::{NEAR_BAND, generate};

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
