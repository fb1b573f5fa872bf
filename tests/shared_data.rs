//! `info --json` on every real scan in ../shared/data agrees with an independent reader
//! (laspy / plyfile / numpy through tools/reference_info.py): counts exactly, bounds to 1e-9
//! relative. Skips with a notice when ../shared or the Python packages are absent.

mod common;

use std::process::Command;

fn files() -> Option<Vec<std::path::PathBuf>> {
    let data = common::shared_data("info_matches_independent_reader")?;
    let mut v = Vec::new();
    for dir in ["scans", "abc_minimal/04_pts_vis"] {
        let mut entries: Vec<_> = std::fs::read_dir(data.join(dir)).ok()?.filter_map(|e| e.ok()).map(|e| e.path()).collect();
        entries.sort();
        v.extend(entries);
    }
    Some(v)
}

#[test]
fn info_matches_independent_reader() {
    let Some(files) = files() else { return };
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/reference_info.py");
    let reference = Command::new("python3").arg(&script).args(&files).output();
    let reference = match reference {
        Ok(o) if o.status.success() => String::from_utf8(o.stdout).unwrap(),
        Ok(o) => {
            eprintln!("NOTICE: reference reader unavailable ({}); skipping", String::from_utf8_lossy(&o.stderr).trim());
            return;
        }
        Err(e) => {
            eprintln!("NOTICE: python3 unavailable ({e}); skipping");
            return;
        }
    };
    let ours = Command::new(env!("CARGO_BIN_EXE_ppsurf-stream")).arg("info").arg("--json").args(&files).output().unwrap();
    assert!(ours.status.success(), "{}", String::from_utf8_lossy(&ours.stderr));
    let ours = String::from_utf8(ours.stdout).unwrap();
    let (a, b): (Vec<&str>, Vec<&str>) = (ours.lines().collect(), reference.lines().collect());
    assert_eq!(a.len(), files.len());
    assert_eq!(b.len(), files.len());
    for (x, y) in a.iter().zip(&b) {
        let x: serde_json::Value = serde_json::from_str(x).unwrap();
        let y: serde_json::Value = serde_json::from_str(y).unwrap();
        assert_eq!(x["point_count"], y["point_count"], "{}", y["path"]);
        for key in ["bounds_min", "bounds_max"] {
            for k in 0..3 {
                let (p, q) = (x[key][k].as_f64().unwrap(), y[key][k].as_f64().unwrap());
                assert!((p - q).abs() <= 1e-9 * q.abs().max(1.0), "{} {key}[{k}]: {p} vs {q}", y["path"]);
            }
        }
    }
    // The header bounds of simple1_3.las are wrong (1000x); ours come from the data.
    let s13 = a.iter().find(|l| l.contains("simple1_3.las")).unwrap();
    let v: serde_json::Value = serde_json::from_str(s13).unwrap();
    assert_ne!(v["bounds_max"], v["header_bounds_max"]);
}
