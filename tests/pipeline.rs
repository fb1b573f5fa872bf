//! The main job with the point-driven stand-in (distance to the union of balls around each
//! tile's own points): the mesh must not depend on the tile size or the thread count, must
//! equal the untiled run, must be validator-clean, and every lattice point must be evaluated
//! once across all tiles.

use std::path::{Path, PathBuf};

use ppsurf_stream::config::Config;
use ppsurf_stream::error::{Error, MeshError};
use ppsurf_stream::mesh::Occupancy;
use ppsurf_stream::mesh::meshio::read_mesh;
use ppsurf_stream::mesh::validate::validate;
use ppsurf_stream::model::knn::Rng;

mod common;
use common::{canonical_mesh, scene};
use ppsurf_stream::pipeline::field::{Balls, TileField};
use ppsurf_stream::pipeline::plan::{Plan, TileId};
use ppsurf_stream::pipeline::progress::Progress;
use ppsurf_stream::pipeline::{RunInputs, RunSummary, run};

fn job(dir: &Path, input: &Path, name: &str, tile: f64, threads: u32, margin: u32) -> (PathBuf, RunSummary) {
    job_with(dir, input, name, tile, threads, margin, |_| {})
}

/// [`job`] with further settings.
fn job_with(
    dir: &Path,
    input: &Path,
    name: &str,
    tile: f64,
    threads: u32,
    margin: u32,
    tweak: impl FnOnce(&mut Config),
) -> (PathBuf, RunSummary) {
    job_in(dir, input, name, &Balls { radius_voxels: 1.5 }, |cfg| {
        cfg.tiling.tile_size = tile;
        cfg.tiling.margin_voxels = margin;
        cfg.pipeline.threads = threads;
        cfg.pipeline.max_repair_waves = 1000;
        tweak(cfg);
    })
}

/// The main job on `input` with `field`, h = 0.05 and the work directory in `dir`; `tweak`
/// sets the rest.
fn job_in(dir: &Path, input: &Path, name: &str, field: &dyn TileField, tweak: impl FnOnce(&mut Config)) -> (PathBuf, RunSummary) {
    let mut cfg = Config::default();
    cfg.tiling.voxel_size = 0.05;
    cfg.pipeline.work_dir = dir.join(format!("{name}.work")).to_string_lossy().into_owned();
    tweak(&mut cfg);
    let out = dir.join(format!("{name}.ply"));
    let inputs = [input.to_path_buf()];
    let ri = RunInputs { inputs: &inputs, output: &out, field, max_neighbours: 32, progress: &Progress::quiet() };
    let s = run(&ri, &cfg).unwrap_or_else(|e| panic!("{name}: {e}"));
    (out, s)
}

#[test]
fn tiling_and_threads_do_not_change_the_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    let extent = scene(&input);
    let (untiled, s0) = job(dir.path(), &input, "untiled", 10.0 * extent, 1, 2);
    assert_eq!(s0.tiles, 1);
    assert_eq!(s0.stitch.repair_evaluations, 0, "one tile holds the whole surface");
    let reference = canonical_mesh(&untiled);
    let mesh = read_mesh(&untiled).unwrap();
    let report = validate(&mesh);
    assert!(report.is_valid(), "untiled mesh: {}", report.failures());
    // Sphere, torus and slab: three closed components; the torus has genus 1.
    assert_eq!(report.components, 3);
    assert_eq!(report.genus, Some(1));
    // World coordinates survive as doubles (UTM-sized offsets).
    assert!(mesh.positions.iter().all(|p| p[0] > 430_000.0 && p[1] > 5_399_000.0));
    let mut tiles_seen = Vec::new();
    for (k, (frac, threads)) in [(0.5, 1), (1.0, 2), (2.0, 1), (1.0, 1), (0.5, 2)].into_iter().enumerate() {
        let tile = frac * extent / 3.0;
        let (out, s) = job(dir.path(), &input, &format!("t{k}"), tile, threads, 2);
        tiles_seen.push(s.tiles);
        assert!(s.tiles > 1, "tile {tile}: expected several tiles, got {}", s.tiles);
        assert_eq!(s.stitch.lattice_points, s0.stitch.lattice_points, "tile {tile}: the same lattice points");
        assert_eq!(
            s.tile_totals.lattice_evaluations + s.stitch.margin_filled + s.stitch.repair_evaluations,
            s.stitch.lattice_points,
            "tile {tile}: each lattice point has one stored value (owner, else a neighbour's margin, else a repair)"
        );
        // The stand-in is exact wherever a tile sees the points, so the seams agree everywhere.
        assert!(s.stitch.seam_samples > 0, "tile {tile}: margins overlap their neighbours");
        assert_eq!(s.stitch.seam_disagreements, 0, "tile {tile}: seam sign agreement");
        assert!(canonical_mesh(&out) == reference, "tile {tile}, {threads} threads: mesh differs from the untiled run");
    }
    assert!(tiles_seen.iter().max() > tiles_seen.iter().min(), "tile sizes must give different tilings: {tiles_seen:?}");
}

#[test]
fn owners_only_evaluate_each_lattice_point_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    let extent = scene(&input);
    let (untiled, s0) = job(dir.path(), &input, "untiled", 10.0 * extent, 1, 0);
    let (tiled, s) = job(dir.path(), &input, "tiled", extent / 3.0, 2, 0);
    // No margin: no tile evaluates a point it does not own; the stitch repairs the rest.
    assert_eq!(s.tile_totals.margin_evaluations, 0);
    assert_eq!(s.stitch.margin_filled, 0);
    assert_eq!(s.tile_totals.lattice_evaluations + s.stitch.repair_evaluations, s.stitch.lattice_points);
    assert_eq!(s0.tile_totals.lattice_evaluations, s0.stitch.lattice_points);
    assert!(canonical_mesh(&untiled) == canonical_mesh(&tiled), "the tiled mesh differs from the untiled one");
}

#[test]
fn stitch_additions_spilled_to_the_work_directory_give_the_same_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    let extent = scene(&input);
    // No margin: the stitch repairs and refines, and its additions are spread over the tiles.
    let (held, sh) = job(dir.path(), &input, "held", extent / 3.0, 2, 0);
    let (spilled, ss) = job_with(dir.path(), &input, "spilled", extent / 3.0, 2, 0, |c| c.pipeline.stitch_added_bytes = 1);
    assert!(sh.stitch.repair_evaluations > 0 && sh.stitch.refined_at_stitch > 0, "{:?}", sh.stitch);
    assert_eq!((sh.stitch.added_spills, sh.stitch.added_reloads), (0, 0));
    assert!(ss.stitch.added_spills > 0 && ss.stitch.added_reloads > 0, "{:?}", ss.stitch);
    assert_eq!(std::fs::read(&held).unwrap(), std::fs::read(&spilled).unwrap(), "spilling changed the mesh");
    assert_eq!(sh.stitch.lattice_points, ss.stitch.lattice_points);
    assert!(!dir.path().join("spilled.work").join("stitch_added").exists(), "the spilled additions are removed");
}

#[test]
fn repair_cap_still_gives_a_closed_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    let extent = scene(&input);
    // No waves at all, and a few: the owner-by-owner repair stops each path at the cap.
    for waves in [0u64, 3] {
        let mut cfg = Config::default();
        cfg.tiling.tile_size = extent / 6.0;
        cfg.tiling.voxel_size = 0.05;
        cfg.tiling.margin_voxels = 0;
        cfg.tiling.seed_dilation_cells = 0;
        cfg.pipeline.max_repair_waves = waves;
        cfg.pipeline.work_dir = dir.path().join(format!("w{waves}")).to_string_lossy().into_owned();
        let out = dir.path().join(format!("capped{waves}.ply"));
        let inputs = [input.clone()];
        let field = Balls { radius_voxels: 1.5 };
        let ri = RunInputs { inputs: &inputs, output: &out, field: &field, max_neighbours: 32, progress: &Progress::quiet() };
        let s = run(&ri, &cfg).unwrap();
        assert!(s.stitch.capped_after_repair > 0, "{waves} waves: this tiling needs more repairs: {:?}", s.stitch);
        assert!(s.stitch.repair_waves <= waves, "{waves} waves: {:?}", s.stitch);
        assert_eq!(s.stitch.repair_evaluations == 0, waves == 0, "{waves} waves: {:?}", s.stitch);
        let report = validate(&read_mesh(&out).unwrap());
        assert!(report.is_valid(), "{waves} waves: {}", report.failures());
    }
}

/// An exact solid sphere (`|x − c| − r`, the same whatever the tile's points), so that the
/// inside is a solid, not the thin shell of [`Balls`].
struct SolidSphere {
    centre: [f64; 3],
    radius: f64,
}

impl Occupancy for &SolidSphere {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        out.clear();
        out.extend(points.iter().map(|p| {
            let d: f64 = (0..3).map(|k| (p[k] - self.centre[k]).powi(2)).sum();
            (d.sqrt() - self.radius) as f32
        }));
        Ok(())
    }
}

impl TileField for SolidSphere {
    fn build<'a>(&'a self, _: &Plan, _: TileId, _: &[[f64; 3]], _: Option<&Path>) -> Result<Box<dyn Occupancy + 'a>, Error> {
        Ok(Box::new(self))
    }

    fn describe(&self) -> String {
        "solid sphere".into()
    }

    fn core_secs_per_point(&self) -> f64 {
        3e-5
    }
}

#[test]
fn a_surface_no_tile_grew_is_followed_across_the_tiles_to_the_untiled_mesh() {
    // A sphere of radius 40 h whose points lie on it only in a patch at the top and three
    // voxels inside it elsewhere (a filled scan shadow): only the patch's tile finds the surface
    // (no sign change in the other tiles' point cells), the repairs follow it around the sphere
    // through the other owners (about π r / h = 126 waves).
    let sphere = SolidSphere { centre: [431_000.0, 5_400_000.0, 121.0], radius: 2.0 };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("shadow.xyz");
    let mut rng = Rng(3);
    let mut s = String::new();
    for k in 0..60_000 {
        let v = [rng.normal(), rng.normal(), rng.normal()];
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let r = if v[2] / n > 0.95 {
            sphere.radius
        } else if k % 2 == 0 {
            sphere.radius - 0.15
        } else {
            continue;
        };
        let p: Vec<f64> = (0..3).map(|i| sphere.centre[i] + r * v[i] / n).collect();
        s.push_str(&format!("{:.6} {:.6} {:.6}\n", p[0], p[1], p[2]));
    }
    std::fs::write(&input, s).unwrap();
    let job = |name: &str, tile: f64, waves: Option<u64>| {
        let (out, s) = job_in(dir.path(), &input, name, &sphere, |cfg| {
            cfg.tiling.tile_size = tile;
            cfg.tiling.margin_voxels = 0;
            cfg.tiling.seed_dilation_cells = 0;
            if let Some(w) = waves {
                cfg.pipeline.max_repair_waves = w;
            }
        });
        let mesh = read_mesh(&out).unwrap();
        let report = validate(&mesh);
        assert!(report.is_valid(), "{name}: {}", report.failures());
        (out, s, mesh.triangles.len(), report)
    };
    let (untiled, s0, faces0, r0) = job("untiled", 40.0, None);
    assert_eq!((s0.tiles, s0.stitch.repair_evaluations), (1, 0));
    assert_eq!((r0.components, r0.genus), (1, Some(0)));
    // The default lets the repairs finish: the untiled mesh.
    let (tiled, s, _, _) = job("tiled", 1.0, None);
    assert!(s.tiles > 27, "{}", s.tiles);
    assert!(s.stitch.repair_waves > 64, "the repairs need many waves here: {:?}", s.stitch);
    assert_eq!(s.stitch.capped_after_repair, 0);
    assert_eq!(s.stitch.lattice_points, s0.stitch.lattice_points);
    assert!(canonical_mesh(&tiled) == canonical_mesh(&untiled), "the tiled mesh differs from the untiled one");
    // A cap short of that closes the mesh, but hollow: the capped points behind the surface
    // are inside, and their outside values open an inner surface along the whole solid.
    let (_, sc, faces, rc) = job("capped", 1.0, Some(64));
    // The figures of BENCHMARKS.md (`cargo test --test pipeline a_surface_no_tile -- --nocapture`).
    eprintln!(
        "untiled: {faces0} faces, {} components, genus {:?}; tiled: {} tiles, {} repair evaluations, deepest wave {}; capped at 64: {} capped, {} repair evaluations, {faces} faces, {} components, genus {:?}",
        r0.components,
        r0.genus,
        s.tiles,
        s.stitch.repair_evaluations,
        s.stitch.repair_waves,
        sc.stitch.capped_after_repair,
        sc.stitch.repair_evaluations,
        rc.components,
        rc.genus
    );
    assert!(sc.stitch.capped_after_repair > 0, "{:?}", sc.stitch);
    assert!(faces as f64 > 1.5 * faces0 as f64 && rc.components > 1, "{faces} faces (untiled {faces0}), {} components", rc.components);
}

#[test]
fn the_binary_runs_the_main_job_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let out = dir.path().join("scene.ply");
    let run_bin = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_ppsurf-stream"))
            .args(["--stand-in", "balls", "--voxel-size", "0.05", "--tile", "1.0", "--float-with-offset"])
            .arg(&input)
            .arg("-o")
            .arg(&out)
            .output()
            .unwrap()
    };
    let o = run_bin();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let first = std::fs::read(&out).unwrap();
    let report = validate(&read_mesh(&out).unwrap());
    assert!(report.is_valid(), "{}", report.failures());
    // Float output records its offset next to the mesh.
    let side: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("scene.offset.json")).unwrap()).unwrap();
    assert!(side["offset"][0].as_f64().unwrap() > 430_000.0);
    // A rerun reuses every tile and writes the same bytes.
    let o = run_bin();
    assert!(o.status.success());
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("scene.ply.work/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["tiles_reused"], summary["tiles"]);
    assert_eq!(std::fs::read(&out).unwrap(), first);
    // No temporary files are left next to the output.
    let stray: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(stray.is_empty(), "{stray:?}");
}

#[test]
fn a_second_run_on_a_held_work_directory_exits_75() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let out = dir.path().join("scene.ply");
    let work = dir.path().join("scene.ply.work");
    std::fs::create_dir_all(&work).unwrap();
    // This test process stands in for the first run: alive, on this host.
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap().trim().to_string();
    std::fs::write(work.join("lock"), format!("{}@{host}", std::process::id())).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_ppsurf-stream"))
        .args(["--stand-in", "balls", "--voxel-size", "0.05"])
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(75));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(&format!("process {}", std::process::id())), "{err}");
    assert!(!out.exists());
    assert!(work.join("lock").exists(), "the holder's lock is left alone");
}

#[test]
fn sigterm_stops_cleanly_with_75_and_a_rerun_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    scene(&input);
    let out = dir.path().join("scene.ply");
    let cmd = || {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_ppsurf-stream"));
        // Small tiles: many of them, so the signal lands between tiles.
        c.args(["--stand-in", "balls", "--voxel-size", "0.02", "--tile", "0.25", "--threads", "1"]).arg(&input).arg("-o").arg(&out);
        c
    };
    let child = cmd().stderr(std::process::Stdio::piped()).spawn().unwrap();
    let tiles = dir.path().join("scene.ply.work/tiles");
    // A finished tile is its result file (`tile_I_J_K.bin`); its status file (`.json`) shares the
    // stem, so counting both would take one finished tile for two.
    let finished = || {
        std::fs::read_dir(&tiles)
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .filter(|e| {
                        let n = e.file_name().to_string_lossy().into_owned();
                        n.starts_with("tile_") && n.ends_with(".bin")
                    })
                    .count()
            })
            .unwrap_or(0)
    };
    // Wait for two finished tiles, then pre-empt.
    let t0 = std::time::Instant::now();
    while finished() < 2 {
        assert!(t0.elapsed().as_secs() < 120, "no tile finished");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::process::Command::new("kill").arg("-TERM").arg(child.id().to_string()).status().unwrap();
    let o = child.wait_with_output().unwrap();
    if o.status.success() {
        // The run finished before the signal landed: nothing to check on this machine.
        eprintln!("notice: run finished before SIGTERM");
        return;
    }
    assert_eq!(o.status.code(), Some(75), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!out.exists(), "nothing at the output path after a pre-emption");
    let kept = finished();
    assert!(kept >= 2);
    let o = cmd().output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("scene.ply.work/summary.json")).unwrap()).unwrap();
    assert!(summary["tiles_reused"].as_u64().unwrap() >= kept as u64, "{kept} tiles kept; {summary}");
    assert!(validate(&read_mesh(&out).unwrap()).is_valid());
}

#[test]
fn a_budget_too_small_for_a_tile_is_refused_with_64() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("dense.xyz");
    let mut rng = Rng(3);
    let mut s = String::new();
    for _ in 0..200_000 {
        s.push_str(&format!("{:.5} {:.5} 0\n", rng.f64(), rng.f64()));
    }
    std::fs::write(&input, s).unwrap();
    let out = dir.path().join("dense.ply");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_ppsurf-stream"))
        .args(["--stand-in", "balls", "--tile", "100", "--memory", "64MiB"])
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(64), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("memory_budget_bytes"));
    assert!(!out.exists());
}

#[test]
fn vertex_colours_come_from_the_nearest_input_point_whatever_the_tiling() {
    let dir = tempfile::tempdir().unwrap();
    let xyz = dir.path().join("scene.xyz");
    scene(&xyz);
    // The same scene as LAS with colour: objects red, the slab blue (8-bit values in the 16-bit
    // fields, as many LAS writers store them).
    let pts: Vec<common::Pt> = std::fs::read_to_string(&xyz)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|t| t.parse().unwrap()).collect();
            let slab = v[2] - 120.0 < 0.02;
            common::Pt {
                xyz: [v[0], v[1], v[2]],
                intensity: 0,
                class: 1,
                withheld: false,
                rgb: if slab { [0, 0, 255] } else { [255, 0, 0] },
            }
        })
        .collect();
    let input = dir.path().join("scene.las");
    common::write_las(&input, (1, 2), 2, &pts);
    let (a, _) = job(dir.path(), &input, "one", 100.0, 1, 2);
    let (b, sb) = job(dir.path(), &input, "many", 0.7, 2, 2);
    assert!(sb.tiles > 4);
    assert!(canonical_mesh(&a) == canonical_mesh(&b), "colours do not depend on the tiling");
    let mut src = ppsurf_stream::io::open(&b, &Default::default()).unwrap();
    let mut batch = Default::default();
    let (mut red, mut blue, mut n) = (0, 0, 0);
    while src.fill(&mut batch, 1 << 16).unwrap() > 0 {
        for (p, c) in batch.positions.iter().zip(&batch.rgb) {
            n += 1;
            // Vertices well above the slab are on the sphere or the torus, well below on the
            // slab's underside.
            if p[2] - 120.0 > 0.2 && *c == [255 * 257, 0, 0] {
                red += 1;
            }
            if p[2] - 120.0 < -0.02 && *c == [0, 0, 255 * 257] {
                blue += 1;
            }
        }
    }
    assert!(n > 1000 && red > n / 4 && blue > n / 10, "{n} vertices, {red} red above, {blue} blue below");
}

/// Adaptive splitting: tiles over `max_tile_points` are split (repeatedly) into sub-tiles, and
/// the mesh stays the untiled run's.
#[test]
fn split_tiles_do_not_change_the_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    let extent = scene(&input);
    let (untiled, _) = job(dir.path(), &input, "untiled", 10.0 * extent, 1, 2);
    let (out, s) = job_with(dir.path(), &input, "split", extent / 2.0, 2, 2, |c| c.pipeline.max_tile_points = 1500);
    assert!(
        s.split_tiles > 0 && s.finest_split >= 4,
        "dense tiles split at least twice: {} split, finest {}",
        s.split_tiles,
        s.finest_split
    );
    // Every tile is within the point budget afterwards (the manifest's largest tile).
    let plan: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("split.work/manifest.json")).unwrap()).unwrap();
    let most = plan["tiles"].as_array().unwrap().iter().map(|t| t["core_points"].as_u64().unwrap()).max().unwrap();
    assert!(most <= 1500, "largest tile after splitting: {most} core points");
    assert_eq!(s.stitch.seam_disagreements, 0);
    assert!(canonical_mesh(&out) == canonical_mesh(&untiled), "split tiles changed the mesh");
}

/// Small components are removed whatever the tiling: each tile meshes its core plus a rim of
/// `min_component_faces` cells, so a component that crosses tiles is counted whole.
#[test]
fn small_components_are_removed_the_same_whatever_the_tiling() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    let extent = scene(&input);
    // 24 isolated points above the slab, 0.3 apart: each is a small ball of the stand-in.
    let mut text = std::fs::read_to_string(&input).unwrap();
    for i in 0..8 {
        for j in 0..3 {
            let (x, y) = (0.7 + 0.3 * i as f64, -0.6 + 0.6 * j as f64);
            text.push_str(&format!("{:.6} {:.6} {:.6}\n", 431_000.0 + x, 5_400_000.0 + y, 120.9));
        }
    }
    std::fs::write(&input, text).unwrap();
    let few = |c: &mut Config| c.mesh.min_component_faces = 300;
    let (untiled, s0) = job_with(dir.path(), &input, "untiled", 10.0 * extent, 1, 2, few);
    assert_eq!(s0.stitch.removed_components, 24, "every isolated ball is removed");
    let report = validate(&read_mesh(&untiled).unwrap());
    assert!(report.is_valid() && report.components == 3, "{} components: {}", report.components, report.failures());
    let reference = canonical_mesh(&untiled);
    for (k, frac) in [0.3, 0.13].into_iter().enumerate() {
        let (out, s) = job_with(dir.path(), &input, &format!("t{k}"), frac * extent, 2, 2, few);
        assert!(s.tiles > 4);
        assert_eq!(s.stitch.removed_components, 24, "tile {frac}: each small component counted once");
        assert!(canonical_mesh(&out) == reference, "tile {frac}: the mesh differs from the untiled run");
    }
}
