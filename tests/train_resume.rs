//! Training resumes after kill -9 from its last checkpoint and reproduces the uninterrupted loss
//! curve exactly (same seed, same sample stream, same dropout masks).

use std::process::Command;
use std::time::{Duration, Instant};

fn config(dir: &std::path::Path, name: &str) -> std::path::PathBuf {
    let ck = dir.join(name);
    let cfg = dir.join(format!("{name}.toml"));
    std::fs::write(
        &cfg,
        format!(
            "[train]\nprofile = \"tiny\"\nsteps = 8\nbatch_shapes = 1\nqueries_per_shape = 200\ncheckpoint_dir = \"{}\"\ncheckpoint_every_secs = 0\nvalidate_every_steps = 0\noutput = \"{}\"\nscans_max = 6\n",
            ck.display(),
            ck.join("final.ppsw").display()
        ),
    )
    .unwrap();
    cfg
}

fn losses(dir: &std::path::Path, name: &str) -> Vec<(u64, f64)> {
    std::fs::read_to_string(dir.join(name).join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap())
        })
        .collect()
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ppsurf-stream"))
}

#[test]
fn kill_and_resume_reproduces_the_loss_curve() {
    let dir = tempfile::tempdir().unwrap();
    let a = config(dir.path(), "a");
    let st = bin().arg("train").arg("--config").arg(&a).arg("-q").status().unwrap();
    assert!(st.success());
    let b = config(dir.path(), "b");
    // Kill -9 once a few checkpoints exist, then resume until done.
    let mut child = bin().arg("train").arg("--config").arg(&b).arg("-q").spawn().unwrap();
    let t = Instant::now();
    let progress = dir.path().join("b/progress.json");
    loop {
        let step = std::fs::read_to_string(&progress)
            .ok()
            .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
            .and_then(|v| v["step"].as_u64())
            .unwrap_or(0);
        if step >= 3 || t.elapsed() > Duration::from_secs(600) {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap(); // SIGKILL
    let _ = child.wait();
    let st = bin().arg("train").arg("--config").arg(&b).arg("-q").status().unwrap();
    assert!(st.success());
    let (la, lb) = (losses(dir.path(), "a"), losses(dir.path(), "b"));
    assert_eq!(la.len(), 8);
    assert_eq!(la.iter().map(|x| x.0).collect::<Vec<_>>(), lb.iter().map(|x| x.0).collect::<Vec<_>>());
    for ((s, x), (_, y)) in la.iter().zip(&lb) {
        assert!((x - y).abs() <= 1e-5 * x.abs(), "step {s}: {x} vs {y}");
    }
    assert!(dir.path().join("b/final.ppsw").exists());
    // No temporary files left behind.
    for e in std::fs::read_dir(dir.path().join("b")).unwrap() {
        let n = e.unwrap().file_name().to_string_lossy().to_string();
        assert!(!n.contains("tmp"), "left behind: {n}");
    }
}
