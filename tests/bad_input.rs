//! Bad input: each case gives a clear message and the right exit code, never a panic or hang.

mod common;

use std::path::Path;
use std::process::Command;

use common::*;
use ppsurf_stream::error::ExitCode;
use ppsurf_stream::io::{self, ReadOptions};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ppsurf-stream"))
}

/// Runs `info --json FILE`; returns (exit code, stdout, stderr).
fn info(path: &Path, extra: &[&str]) -> (i32, String, String) {
    let out = bin().arg("info").arg("--json").args(extra).arg(path).output().unwrap();
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn read_code(path: &Path, opts: &ReadOptions) -> Result<usize, ExitCode> {
    match io::read_all(path, opts) {
        Ok((_, b, _)) => Ok(b.len()),
        Err(e) => Err(e.exit_code()),
    }
}

#[test]
fn empty_missing_directory_and_wrong_magic() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.las");
    std::fs::write(&empty, b"").unwrap();
    let (code, _, err) = info(&empty, &[]);
    assert_eq!(code, 65, "{err}");
    assert!(err.contains("empty") && err.contains("empty.las"), "{err}");
    let (code, _, err) = info(&dir.path().join("nope.las"), &[]);
    assert_eq!(code, 66, "{err}");
    assert!(err.contains("not found"), "{err}");
    let (code, _, err) = info(dir.path(), &[]);
    assert_eq!(code, 66, "{err}");
    assert!(err.contains("directory"), "{err}");
    let junk = dir.path().join("junk.las");
    std::fs::write(&junk, [0u8, 159, 146, 150, 1, 2, 3, 4, 5]).unwrap();
    let (code, _, err) = info(&junk, &[]);
    assert_eq!(code, 65, "{err}");
    assert!(err.contains("unrecognised file format"), "{err}");
}

#[test]
fn unreadable_paths_fifo_and_not_a_directory() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("plain.las");
    std::fs::write(&f, b"LASF").unwrap();
    // A path through a regular file cannot be opened (ENOTDIR), even as root.
    let (code, _, err) = info(&f.join("inner.las"), &[]);
    assert_eq!(code, 66, "{err}");
    assert!(err.contains("inner.las"), "{err}");
    // A FIFO would block a reader forever: refused up front.
    let fifo = dir.path().join("pipe.las");
    let made = Command::new("mkfifo").arg(&fifo).status().map(|s| s.success()).unwrap_or(false);
    if made {
        let (code, _, err) = info(&fifo, &[]);
        assert_eq!(code, 66, "{err}");
        assert!(err.contains("not a regular file"), "{err}");
    } else {
        eprintln!("NOTICE: mkfifo unavailable; FIFO case skipped");
    }
}

#[test]
fn las_header_count_mismatch_and_truncation() {
    let dir = tempfile::tempdir().unwrap();
    let pts = points(1000, 5);
    let path = dir.path().join("a.las");
    write_las(&path, (1, 2), 3, &pts);
    let bytes = std::fs::read(&path).unwrap();
    // Truncated in the middle of the points: 65 by default, prefix with --allow-truncated.
    let cut = dir.path().join("cut.las");
    std::fs::write(&cut, &bytes[..bytes.len() - 34 * 300 - 10]).unwrap();
    let (code, _, err) = info(&cut, &[]);
    assert_eq!(code, 65, "{err}");
    assert!(err.contains("truncated") && err.contains("1000") && err.contains("699"), "{err}");
    let (code, out, err) = info(&cut, &["--allow-truncated"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["point_count"], 699);
    // Header declares more than the data (same as truncation).
    let mut more = bytes.clone();
    more[107..111].copy_from_slice(&2000u32.to_le_bytes());
    let p = dir.path().join("more.las");
    std::fs::write(&p, &more).unwrap();
    assert_eq!(read_code(&p, &ReadOptions::default()), Err(ExitCode::DataErr));
    // Header declares fewer: the declared prefix is read (with a warning).
    let mut fewer = bytes.clone();
    fewer[107..111].copy_from_slice(&500u32.to_le_bytes());
    let p = dir.path().join("fewer.las");
    std::fs::write(&p, &fewer).unwrap();
    let keep = ReadOptions { keep_all_records: true, ..Default::default() };
    assert_eq!(read_code(&p, &keep), Ok(500));
}

#[test]
fn las_zero_or_negative_scale() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.las");
    write_las(&path, (1, 2), 0, &points(10, 6));
    let bytes = std::fs::read(&path).unwrap();
    for (off, v) in [(131usize, 0.0f64), (139, -0.01), (147, f64::NAN)] {
        let mut b = bytes.clone();
        b[off..off + 8].copy_from_slice(&v.to_le_bytes());
        let p = dir.path().join("s.las");
        std::fs::write(&p, &b).unwrap();
        let (code, _, err) = info(&p, &[]);
        assert_eq!(code, 65, "{err}");
        assert!(err.contains("scale factor"), "{err}");
    }
}

#[test]
fn ply_bad_headers_and_columns() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&str, &str)] = &[
        (
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar int x\nproperty float y\nproperty float z\nend_header\n3 1 2 3 4 5\n",
            "is a list",
        ),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty quaternion x\nend_header\n", "unknown property type"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n", "lacks x, y or z"),
        (
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5\n",
            "has 2 values",
        ),
        ("ply\nformat binary_middle_endian 1.0\nend_header\n", "unknown format"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no end_header"),
        ("ply\nformat ascii 1.0\nelement vertex -4\nend_header\n", "not a non-negative integer"),
    ];
    for (i, (text, want)) in cases.iter().enumerate() {
        let p = dir.path().join(format!("b{i}.ply"));
        std::fs::write(&p, text).unwrap();
        let (code, _, err) = info(&p, &[]);
        assert_eq!(code, 65, "case {i}: {err}");
        assert!(err.contains(want), "case {i}: want {want:?} in {err}");
    }
    let x = dir.path().join("two.xyz");
    std::fs::write(&x, "1 2 3\n4 5\n").unwrap();
    let (code, _, err) = info(&x, &[]);
    assert_eq!(code, 65, "{err}");
    assert!(err.contains("line 2"), "{err}");
}

#[test]
fn binary_ply_truncated() {
    let dir = tempfile::tempdir().unwrap();
    let xyz: Vec<[f64; 3]> = (0..100).map(|i| [i as f64, 0.0, 0.0]).collect();
    let p = dir.path().join("t.ply");
    write_ply(&p, Enc::Le, false, &xyz);
    let b = std::fs::read(&p).unwrap();
    std::fs::write(&p, &b[..b.len() - 40]).unwrap();
    assert_eq!(read_code(&p, &ReadOptions::default()), Err(ExitCode::DataErr));
    let allow = ReadOptions { allow_truncated: true, ..Default::default() };
    assert_eq!(read_code(&p, &allow), Ok(98));
}

#[test]
fn file_that_shrinks_while_open_is_an_error_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.las");
    write_las(&path, (1, 4), 6, &points(50_000, 7));
    let mut src = io::open(&path, &ReadOptions::default()).unwrap();
    let mut b = io::PointBatch::default();
    assert!(src.fill(&mut b, 10_000).unwrap() > 0);
    let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    f.set_len(5000).unwrap();
    let e = loop {
        match src.fill(&mut b, 10_000) {
            Ok(0) => panic!("read past a shrunken file without an error"),
            Ok(_) => {}
            Err(e) => break e,
        }
    };
    assert_eq!(e.exit_code(), ExitCode::DataErr);
    assert!(e.to_string().contains("shrank"), "{e}");
}

#[test]
fn run_refuses_too_few_points() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.xyz");
    std::fs::write(&p, "1 2 3\n1 2 3\n4 5 6\n").unwrap();
    let out_path = dir.path().join("out.ply");
    let out = bin().arg("--stand-in").arg("balls").arg(&p).arg("-o").arg(&out_path).output().unwrap();
    assert_eq!(out.status.code(), Some(65), "{}", String::from_utf8_lossy(&out.stderr));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("3 usable points") && err.contains("a.xyz"), "{err}");
    assert!(!out_path.exists());
}

#[test]
fn config_unknown_key_and_dump() {
    let dir = tempfile::tempdir().unwrap();
    let c = dir.path().join("c.toml");
    std::fs::write(&c, "[tiling]\ntile_sise = 2.0\n").unwrap();
    let out = bin().args(["--config"]).arg(&c).args(["--dump-config", "x.las", "-o", "y.ply"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(64), "{err}");
    assert!(err.contains("tile_sise"), "{err}");
    std::fs::write(&c, "[tiling]\ntile_size = 2.0\n").unwrap();
    let out = bin().args(["--config"]).arg(&c).args(["--dump-config", "--tile", "3.5", "x.las", "-o", "y.ply"]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("tile_size = 3.5"), "{text}");
    let out = bin().args(["--config"]).arg(&c).args(["--dump-config", "x.las", "-o", "y.ply"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains("tile_size = 2.0"));
}

#[test]
fn pipeline_toml_documents_exactly_the_defaults() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipeline.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let cfg = ppsurf_stream::config::Config::from_toml(&text, &path).unwrap();
    assert_eq!(cfg, ppsurf_stream::config::Config::default());
    // Every key of the defaults appears in the file (documented), and vice versa.
    let defaults: toml::Value = toml::from_str(&cfg.to_toml()).unwrap();
    let file: toml::Value = toml::from_str(&text).unwrap();
    assert_eq!(defaults, file);
    for line in text.lines().filter(|l| l.contains('=') && !l.trim_start().starts_with('#')) {
        assert!(line.contains('#'), "setting without a comment: {line}");
    }
}

/// The example configurations in `tools/` are read with the same strict parser as any
/// `--config` (unknown keys are errors), so a renamed setting fails here, not in a user's run.
#[test]
fn shipped_example_configs_parse_and_change_what_they_say() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools");
    let (mut seen, mut fast) = (0, None);
    for e in std::fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        if path.extension().and_then(|x| x.to_str()) != Some("toml") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let cfg = ppsurf_stream::config::Config::from_toml(&text, &path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_ne!(cfg, ppsurf_stream::config::Config::default(), "{} changes nothing", path.display());
        seen += 1;
        if path.file_name().is_some_and(|n| n == "fast.toml") {
            fast = Some(cfg);
        }
    }
    assert!(seen >= 3, "expected the example configs in tools/, found {seen}");
    let cfg = fast.expect("tools/fast.toml");
    assert_eq!(cfg.model.tta_rounds, 2);
    assert_eq!(cfg.model.block_halo_units, 0.5);
    assert_eq!(cfg.tiling, ppsurf_stream::config::Config::default().tiling, "fast.toml keeps the default lattice");
}

// See: the las_header fuzz target found an EVLR length of ~1 TB that made the las crate try
// to allocate it (an abort, not a panic). Such files must be rejected as bad data.
#[test]
fn regression_fuzz_las_huge_evlr() {
    let bytes = include_bytes!("fixtures/regression_fuzz_las_huge_evlr.bin");
    let e = ppsurf_stream::io::las::parse_header_bytes(bytes).unwrap_err();
    assert_eq!(e.exit_code(), ExitCode::DataErr, "{e}");
}

#[test]
fn a_missing_mesh_file_exits_66_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let gone = dir.path().join("gone.ply");
    let out = bin().arg("validate").arg(&gone).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(66), "{err}");
    assert!(err.contains("not found") && err.contains("gone.ply"), "{err}");
    let out = bin().arg("eval").arg(&gone).arg(dir.path().join("gone_too.off")).output().unwrap();
    assert_eq!(out.status.code(), Some(66), "{}", String::from_utf8_lossy(&out.stderr));
    // A present file that is not a mesh stays a data error.
    let junk = dir.path().join("junk.ply");
    std::fs::write(&junk, b"not a ply").unwrap();
    let out = bin().arg("validate").arg(&junk).output().unwrap();
    assert_eq!(out.status.code(), Some(65), "{}", String::from_utf8_lossy(&out.stderr));
    // A missing weights file: tests/recon.rs (`recon_writes_only_validated_meshes`).
}
