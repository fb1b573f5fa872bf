//! Scan-server operation through the binary (DESIGN.md §6): kill -9 at random moments and
//! rerun, array jobs (`plan` → concurrent `tile --index` → `stitch`), a write failure, two runs
//! on one work directory, failed tiles (exit 2, `--allow-partial`), and invalidation of exactly
//! the tiles a changed input touches. All with the point-driven stand-in, so no weights.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use ppsurf_stream::mesh::meshio::read_mesh;
use ppsurf_stream::mesh::validate::validate;
use ppsurf_stream::model::knn::Rng;

mod common;
use common::scene;

const BIN: &str = env!("CARGO_BIN_EXE_ppsurf-stream");

/// The main job's flags used throughout: small tiles, so there are many of them.
const JOB: [&str; 6] = ["--stand-in", "balls", "--voxel-size", "0.05", "--tile", "0.4"];

fn run_cmd(input: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.args(JOB).args(extra).arg(input).arg("-o").arg(out);
    c
}

fn ok(o: &Output, what: &str) {
    assert!(o.status.success(), "{what}: exit {:?}\n{}", o.status.code(), String::from_utf8_lossy(&o.stderr));
}

/// Files whose names end in `.tmp` anywhere under `dir`.
fn temporaries(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().filter_map(|e| e.ok()) {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.to_string_lossy().ends_with(".tmp") {
                found.push(p);
            }
        }
    }
    found
}

fn reference(dir: &Path, input: &Path) -> (Vec<u8>, f64) {
    let out = dir.join("reference.ply");
    let t = Instant::now();
    ok(&run_cmd(input, &out, &["--threads", "2"]).output().unwrap(), "reference run");
    let secs = t.elapsed().as_secs_f64();
    let mesh = read_mesh(&out).unwrap();
    assert!(validate(&mesh).is_valid());
    (std::fs::read(&out).unwrap(), secs)
}

#[test]
fn kill_9_at_random_moments_then_rerun_gives_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let (want, _) = reference(dir.path(), &input);
    let tiles_of = |work: &Path| {
        std::fs::read_dir(work.join("tiles"))
            .map(|d| d.filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().ends_with(".bin")).count())
            .unwrap_or(0)
    };
    let n = tiles_of(&dir.path().join("reference.ply.work"));
    let run_dir = dir.path().join("killed");
    std::fs::create_dir_all(&run_dir).unwrap();
    let out = run_dir.join("scene.ply");
    let work = run_dir.join("scene.ply.work");
    // Kill moments: while reading, at three random tile counts, and after the last tile
    // (stitch or write), each plus a random few milliseconds.
    let mut rng = Rng(2024);
    let mut targets: Vec<usize> = (0..3).map(|_| 1 + (rng.f64() * (n - 1) as f64) as usize).collect();
    targets.sort_unstable();
    targets.insert(0, 0);
    targets.push(n);
    let mut killed = 0;
    for (round, &target) in targets.iter().enumerate() {
        let mut child = run_cmd(&input, &out, &["--threads", "2"]).stderr(Stdio::null()).spawn().unwrap();
        while tiles_of(&work) < target && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(Duration::from_micros((rng.f64() * 30_000.0) as u64));
        match child.try_wait().unwrap() {
            Some(status) => eprintln!("round {round}: finished before the kill ({status})"),
            None => {
                child.kill().unwrap(); // SIGKILL: no handler runs
                child.wait().unwrap();
                killed += 1;
            }
        }
    }
    assert!(killed >= 3, "the runs must really be killed ({killed} of {})", targets.len());
    let o = run_cmd(&input, &out, &["--threads", "2"]).output().unwrap();
    ok(&o, "final rerun");
    assert_eq!(std::fs::read(&out).unwrap(), want, "the resumed mesh must be byte-identical");
    let stray = temporaries(&run_dir);
    assert!(stray.is_empty(), "temporary files left behind: {stray:?}");
    assert!(!run_dir.join("scene.ply.work/lock").exists());
}

#[test]
fn array_tasks_run_concurrently_then_stitch_equals_run() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let (want, _) = reference(dir.path(), &input);
    let out = dir.path().join("array.ply");
    let work = dir.path().join("shared.work");
    let o = Command::new(BIN).arg("plan").args(JOB).arg(&input).arg("-o").arg(&out).arg("--work-dir").arg(&work).output().unwrap();
    ok(&o, "plan");
    let n: usize = String::from_utf8_lossy(&o.stdout).trim().parse().expect("plan prints the tile count");
    assert!(n > 8, "{n} tiles");
    eprintln!("plan: {n} tiles");
    // A work directory cleaned of its tile results since the plan: the tasks make the folder.
    std::fs::remove_dir_all(work.join("tiles")).unwrap();
    // Index 0 twice at once (a retried task), then every index, at most 4 processes at a time;
    // half the tasks get their index from the scheduler's environment variable.
    let mut queue: Vec<usize> = vec![0, 0];
    queue.extend(1..n);
    let mut running: Vec<(usize, std::process::Child)> = Vec::new();
    let mut launched = 0;
    while !queue.is_empty() || !running.is_empty() {
        while running.len() < 4 && !queue.is_empty() {
            let i = queue.remove(0);
            let mut c = Command::new(BIN);
            c.arg("tile").arg("--work-dir").arg(&work).args(["--threads", "1"]);
            if launched % 2 == 0 {
                c.arg("--index").arg(i.to_string());
            } else {
                c.env("SLURM_ARRAY_TASK_ID", i.to_string());
            }
            launched += 1;
            running.push((i, c.stderr(Stdio::piped()).spawn().unwrap()));
        }
        let (i, child) = running.remove(0);
        let o = child.wait_with_output().unwrap();
        ok(&o, &format!("tile --index {i}"));
    }
    // An index past the plan has nothing to do; no index at all is a usage error.
    ok(&Command::new(BIN).arg("tile").arg("--work-dir").arg(&work).args(["--index", "100000"]).output().unwrap(), "index past the plan");
    let o = Command::new(BIN).arg("tile").arg("--work-dir").arg(&work).env_remove("SLURM_ARRAY_TASK_ID").output().unwrap();
    assert_eq!(o.status.code(), Some(64));
    let o = Command::new(BIN).arg("stitch").arg("--work-dir").arg(&work).output().unwrap();
    ok(&o, "stitch");
    assert_eq!(std::fs::read(&out).unwrap(), want, "array job and run give the same bytes");
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(work.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["tiles"].as_array().unwrap().len(), n);
    assert!(m["tiles"].as_array().unwrap().iter().all(|t| t["state"] == "done" && t["secs"].as_f64().is_some()));
    assert!(temporaries(dir.path()).is_empty());
}

#[test]
#[allow(unsafe_code)]
fn a_write_failure_exits_74_and_keeps_the_previous_output() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let out = dir.path().join("scene.ply");
    ok(&run_cmd(&input, &out, &[]).output().unwrap(), "first run");
    let good = std::fs::read(&out).unwrap();
    let spill_bytes: u64 = 20_000 * 24; // uncompressed bound of the scene's spill
    let limit = spill_bytes * 5 / 4;
    assert!(good.len() as u64 > limit + limit / 8, "the mesh must be the largest file written ({} bytes)", good.len());
    // A full disk, as the kernel reports it to the process: files stop growing at the limit
    // (RLIMIT_FSIZE with SIGXFSZ ignored gives EFBIG on the write that crosses it).
    let mut c = run_cmd(&input, &out, &[]);
    // SAFETY: setrlimit and signal are async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        c.pre_exec(move || {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            let r = libc::rlimit { rlim_cur: limit, rlim_max: limit };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &r) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let o = c.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(74), "{err}");
    assert!(err.contains("I/O error while writing") && err.contains("scene.ply"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), good, "the previous output is untouched");
    assert!(temporaries(dir.path()).is_empty(), "{:?}", temporaries(dir.path()));
    // Space freed: the rerun completes with the same mesh.
    ok(&run_cmd(&input, &out, &[]).output().unwrap(), "rerun");
    assert_eq!(std::fs::read(&out).unwrap(), good);
}

#[test]
fn two_runs_at_once_the_second_exits_75_naming_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let out = dir.path().join("scene.ply");
    // A slow first run: a finer lattice, one thread.
    let first = Command::new(BIN)
        .args(["--stand-in", "balls", "--voxel-size", "0.02", "--tile", "0.4", "--threads", "1"])
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let lock = dir.path().join("scene.ply.work/lock");
    let t0 = Instant::now();
    while !lock.exists() {
        assert!(t0.elapsed().as_secs() < 60, "the first run never took the lock");
        std::thread::sleep(Duration::from_millis(5));
    }
    let o = run_cmd(&input, &out, &[]).output().unwrap();
    let mut first = first;
    let finished_first = first.try_wait().unwrap().is_some();
    let _ = first.kill();
    let _ = first.wait();
    if finished_first && o.status.success() {
        eprintln!("notice: the first run finished before the second started");
        return;
    }
    assert_eq!(o.status.code(), Some(75), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(&format!("process {}", first.id())), "{err}");
}

/// Writes a config that caps each tile's evaluations.
fn capped_config(dir: &Path, cap: u64) -> PathBuf {
    let p = dir.join(format!("cap{cap}.toml"));
    std::fs::write(&p, format!("[pipeline]\nmax_tile_evaluations = {cap}\n")).unwrap();
    p
}

#[test]
fn failed_tiles_exit_2_and_allow_partial_meshes_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let (want, _) = reference(dir.path(), &input);
    // Evaluations per tile of the reference run (its tile files), to pick a cap that fails
    // the busiest tiles only.
    let tiles = dir.path().join("reference.ply.work/tiles");
    let mut evals: Vec<u64> = std::fs::read_dir(&tiles)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".bin"))
        .map(|e| ppsurf_stream::pipeline::tile::TileResult::from_bytes(&std::fs::read(e.path()).unwrap()).unwrap())
        .map(|r| r.stats.lattice_evaluations + r.stats.margin_evaluations)
        .collect();
    evals.sort_unstable();
    let cap = evals[evals.len() * 9 / 10];
    let out = dir.path().join("partial.ply");
    let cfg = capped_config(dir.path(), cap);
    let o = run_cmd(&input, &out, &["--config", cfg.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--allow-partial") && err.contains("evaluation cap"), "{err}");
    assert!(!out.exists(), "no mesh without --allow-partial");
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("partial.ply.work/manifest.json")).unwrap()).unwrap();
    let failed: Vec<&serde_json::Value> = m["tiles"].as_array().unwrap().iter().filter(|t| t["state"] == "failed").collect();
    assert!(!failed.is_empty() && failed.len() < m["tiles"].as_array().unwrap().len());
    assert!(failed.iter().all(|t| t["error"].as_str().unwrap().contains("evaluation cap")));
    // With --allow-partial: the rest is meshed, closed, exit 2 still.
    let o = run_cmd(&input, &out, &["--config", cfg.to_str().unwrap(), "--allow-partial"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
    let report = validate(&read_mesh(&out).unwrap());
    assert!(report.is_valid(), "{}", report.failures());
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("partial.ply.work/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["failed_tiles"].as_array().unwrap().len(), failed.len());
    // Without the cap the failed tiles rerun (finished ones are kept) and the mesh is whole.
    let o = run_cmd(&input, &out, &[]).output().unwrap();
    ok(&o, "rerun without the cap");
    assert_eq!(std::fs::read(&out).unwrap(), want);
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("partial.ply.work/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["tiles_reused"].as_u64().unwrap() as usize, summary["tiles"].as_u64().unwrap() as usize - failed.len());
}

fn summary(work: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(work.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn a_changed_input_or_config_invalidates_exactly_the_tiles_it_affects() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let out = dir.path().join("scene.ply");
    let work = dir.path().join("scene.ply.work");
    ok(&run_cmd(&input, &out, &[]).output().unwrap(), "first run");
    let s = summary(&work);
    let tiles = s["tiles"].as_u64().unwrap();
    assert_eq!(s["tiles_reused"], 0);
    // Settings of the stitch and the writer leave every tile valid.
    ok(&run_cmd(&input, &out, &["--float-with-offset", "--threads", "1"]).output().unwrap(), "output settings");
    assert_eq!(summary(&work)["tiles_reused"], tiles);
    // Move one slab point by 1 mm, inside the data's bounds: only the tiles whose halo reaches
    // its spill cell rerun.
    let text = std::fs::read_to_string(&input).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let i = lines.len() - 1234;
    let mut v: Vec<f64> = lines[i].split_whitespace().map(|t| t.parse().unwrap()).collect();
    v[2] += 0.001;
    lines[i] = format!("{:.6} {:.6} {:.6}", v[0], v[1], v[2]);
    std::fs::write(&input, lines.join("\n") + "\n").unwrap();
    // The tiles that gather from the point's spill cell (fine cells of half the requested tile).
    let m = ppsurf_stream::pipeline::manifest::Manifest::load(&work).unwrap();
    let fine = m.config.tiling.tile_size / 2.0;
    let cell = v.iter().map(|c| (c / fine).floor() as i64).collect::<Vec<i64>>();
    let expect = m
        .tiles
        .iter()
        .filter(|t| {
            let (lo, hi) = m.plan.gather_box(t.id);
            (0..3).all(|a| (lo[a] / fine).floor() as i64 <= cell[a] && cell[a] <= (hi[a] / fine).floor() as i64)
        })
        .count() as u64;
    let o = run_cmd(&input, &out, &["--float-with-offset"]).output().unwrap();
    ok(&o, "changed input");
    let s = summary(&work);
    let rerun = tiles - s["tiles_reused"].as_u64().unwrap();
    assert_eq!(s["tiles"].as_u64().unwrap(), tiles);
    // Some tiles read the cell and some do not (on this small scene about half do: a tile's
    // gather box is its edge plus a halo on each side).
    assert!(expect >= 1 && expect < tiles, "{expect} of {tiles}");
    assert_eq!(rerun, expect, "exactly the tiles that read the changed cell rerun");
    // The result equals a fresh run on the changed input.
    let fresh = dir.path().join("fresh.ply");
    ok(&run_cmd(&input, &fresh, &["--float-with-offset"]).output().unwrap(), "fresh run");
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&fresh).unwrap());
    // A growth setting changes every tile.
    let cfg = dir.path().join("refine.toml");
    std::fs::write(&cfg, "[mesh]\nrefine_iterations = 5\n").unwrap();
    ok(&run_cmd(&input, &out, &["--float-with-offset", "--config", cfg.to_str().unwrap()]).output().unwrap(), "refine");
    assert_eq!(summary(&work)["tiles_reused"], 0);
}

#[test]
fn dry_run_prints_the_plan_and_runs_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let out = dir.path().join("scene.ply");
    let progress = dir.path().join("progress.jsonl");
    let o = run_cmd(&input, &out, &["--dry-run", "--progress", progress.to_str().unwrap()]).output().unwrap();
    ok(&o, "dry run");
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.starts_with("plan: ") && text.contains("core_points") && text.contains("estimated"), "{text}");
    assert!(!out.exists());
    assert!(std::fs::read_dir(dir.path().join("scene.ply.work/tiles")).unwrap().next().is_none(), "no tile ran");
    // The real run reports its phases as JSON lines and ends with "done".
    ok(&run_cmd(&input, &out, &["--progress", progress.to_str().unwrap()]).output().unwrap(), "run");
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(&progress).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert!(lines.iter().any(|l| l["phase"] == "tiles" && l["done"] == l["of"]));
    assert_eq!(lines.last().unwrap()["phase"], "done");
}

#[test]
fn sigterm_stops_a_tile_task_mid_tile_with_75() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let work = dir.path().join("w");
    // One large tile on a fine lattice: seconds of growth.
    let o = Command::new(BIN)
        .args(["plan", "--stand-in", "balls", "--voxel-size", "0.008", "--tile", "100"])
        .arg(&input)
        .arg("-o")
        .arg(dir.path().join("o.ply"))
        .arg("--work-dir")
        .arg(&work)
        .output()
        .unwrap();
    ok(&o, "plan");
    let t0 = Instant::now();
    let child = Command::new(BIN).arg("tile").arg("--work-dir").arg(&work).args(["--index", "0"]).stderr(Stdio::piped()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(400));
    Command::new("kill").arg("-TERM").arg(child.id().to_string()).status().unwrap();
    let o = child.wait_with_output().unwrap();
    if o.status.success() {
        eprintln!("notice: the tile finished before SIGTERM ({:.1} s)", t0.elapsed().as_secs_f64());
        return;
    }
    assert_eq!(o.status.code(), Some(75), "{}", String::from_utf8_lossy(&o.stderr));
    let tiles: Vec<_> = std::fs::read_dir(work.join("tiles")).unwrap().filter_map(|e| e.ok()).map(|e| e.file_name()).collect();
    assert!(!tiles.iter().any(|n| n.to_string_lossy().ends_with(".bin")), "no tile file from a stopped task: {tiles:?}");
}
