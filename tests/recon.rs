//! `recon` end to end with a weights file the test writes (untrained tiny network): the run
//! either writes a mesh that passes the validator (exit 0) or refuses with exit 70 and writes
//! nothing; a missing weights file is a clear error.

use std::path::Path;
use std::process::{Command, Output};

use burn::tensor::Device;
use ppsurf_stream::model::net::{NetConfig, PpsurfNet};
use ppsurf_stream::model::weights::{WeightsHeader, save};

/// `ppsurf-stream recon PTS -o OUT --weights W EXTRA...`.
fn recon(pts: &Path, out: &Path, weights: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ppsurf-stream"))
        .arg("recon")
        .arg(pts)
        .arg("-o")
        .arg(out)
        .arg("--weights")
        .arg(weights)
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn recon_writes_only_validated_meshes() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("tiny.ppsw");
    let cfg = NetConfig::by_name("tiny").unwrap();
    save(
        &w,
        &PpsurfNet::new(&cfg, &Device::flex()),
        WeightsHeader { format_version: 0, profile: "tiny".into(), net: cfg, parameters: 0, note: String::new() },
    )
    .unwrap();
    let pts = dir.path().join("s.xyz");
    let mut text = String::new();
    for i in 0..3000 {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / 3000.0;
        let r = (1.0 - z * z).sqrt();
        let phi = i as f64 * 2.399_963;
        text += &format!("{} {} {}\n", 100.0 + r * phi.cos(), 200.0 + r * phi.sin(), 5.0 + z);
    }
    std::fs::write(&pts, text).unwrap();
    let out = dir.path().join("m.ply");
    // The defaults close tunnels, carve and fill by visibility and remove voids
    // (`mesh.tunnel_logit`, `mesh.carve_escape`, `mesh.fill_enclosed`, `mesh.remove_voids`); a
    // config file turns all four off.
    let tunnels = dir.path().join("off.toml");
    std::fs::write(&tunnels, "[mesh]\ntunnel_logit = 0.0\ncarve_escape = 0.0\nfill_enclosed = false\nremove_voids = false\n").unwrap();
    let tunnels = tunnels.to_str().unwrap();
    // One frame, then a rotation ensemble of three (`--rotations`), then one frame without
    // those steps: the same contract.
    for (rotations, config) in [("1", None), ("3", None), ("1", Some(tunnels))] {
        let _ = std::fs::remove_file(&out);
        let mut extra = vec!["--resolution", "24", "--rotations", rotations];
        if let Some(c) = config {
            extra.extend(["--config", c]);
        }
        let o = recon(&pts, &out, &w, &extra);
        let err = String::from_utf8_lossy(&o.stderr);
        match o.status.code() {
            Some(0) => {
                let m = ppsurf_stream::mesh::meshio::read_mesh(&out).unwrap();
                let r = ppsurf_stream::mesh::validate::validate(&m);
                assert!(r.is_valid(), "{}", r.failures());
                // Output is in input coordinates.
                assert!(m.positions.iter().all(|p| (p[0] - 100.0).abs() < 1.2 && (p[2] - 5.0).abs() < 1.2));
            }
            Some(70) => assert!(!out.exists(), "an invalid mesh was written: {err}"),
            c => panic!("rotations {rotations}, config {config:?}: unexpected exit {c:?}: {err}"),
        }
    }
    // No rotations at all is a usage error naming the key (DESIGN.md §6: 64).
    let o = recon(&pts, &dir.path().join("r0.ply"), &w, &["--rotations", "0"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(64), "{err}");
    assert!(err.contains("model.rotations"), "{err}");
    assert!(!dir.path().join("r0.ply").exists());
    let o = recon(&pts, &out, &dir.path().join("none.ppsw"), &[]);
    // A missing weights file is a missing input (DESIGN.md §6: 66), named in the message.
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(66), "{err}");
    assert!(err.contains("weights not found") && err.contains("none.ppsw"), "{err}");
}
