//! The main job with the shipped network: with encoder blocks a point's latent does not depend
//! on the tile that asks, so a tiled run evaluates the untiled run's field (no seam sample
//! disagrees, the same lattice points, the same mesh up to rounding); encoding each tile on its
//! own crop (blocks off) does not, which is what the blocks are for.

use std::path::{Path, PathBuf};

use ppsurf_stream::config::Config;
use ppsurf_stream::mesh::meshio::read_mesh;
use ppsurf_stream::mesh::validate::validate;
use ppsurf_stream::pipeline::field::Learned;
use ppsurf_stream::pipeline::progress::Progress;
use ppsurf_stream::pipeline::{RunInputs, RunSummary, run};

mod common;
use common::scene;

const H: f64 = 0.05;

fn job(dir: &Path, input: &Path, name: &str, tile: f64, threads: u32, blocks: f64) -> (PathBuf, RunSummary) {
    job_capped(dir, input, name, tile, threads, blocks, 0)
}

/// [`job`] with blocks over `cap` context points encoded in parts (0: never).
fn job_capped(dir: &Path, input: &Path, name: &str, tile: f64, threads: u32, blocks: f64, cap: usize) -> (PathBuf, RunSummary) {
    let mut cfg = Config::default();
    cfg.tiling.tile_size = tile;
    cfg.tiling.voxel_size = H;
    cfg.pipeline.threads = threads;
    // Two rounds keep the test short; the invariance does not depend on them.
    cfg.model.tta_rounds = 2;
    cfg.pipeline.work_dir = dir.join(format!("{name}.work")).to_string_lossy().into_owned();
    let out = dir.join(format!("{name}.ply"));
    let inputs = [input.to_path_buf()];
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.ppsw");
    let field =
        Learned::load(&weights, 2, cfg.model.seed, cfg.mesh.batch_queries as usize).unwrap().with_blocks(blocks, 1.0).with_block_cap(cap);
    let ri =
        RunInputs { inputs: &inputs, output: &out, field: &field, max_neighbours: field.max_neighbours(), progress: &Progress::quiet() };
    let s = run(&ri, &cfg).unwrap_or_else(|e| panic!("{name}: {e}"));
    (out, s)
}

/// Distance from each vertex of `a` to the nearest vertex of `b`, sorted.
fn vertex_distances(a: &Path, b: &Path) -> Vec<f64> {
    let (ma, mb) = (read_mesh(a).unwrap(), read_mesh(b).unwrap());
    let tree = kiddo::ImmutableKdTree::<f64, 3>::new_from_slice(&mb.positions).unwrap();
    let mut d: Vec<f64> =
        ma.positions.iter().map(|p| tree.query(p).nearest_one::<kiddo::SquaredEuclidean<f64>>().execute().distance.sqrt()).collect();
    d.sort_by(f64::total_cmp);
    d
}

#[test]
fn encoder_blocks_make_the_learned_mesh_independent_of_the_tiling() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    let extent = scene(&input);
    let (untiled, s0) = job(dir.path(), &input, "untiled", 10.0 * extent, 2, 3.0);
    assert_eq!(s0.tiles, 1);
    let report = validate(&read_mesh(&untiled).unwrap());
    assert!(report.is_valid(), "untiled: {}", report.failures());
    for (name, tile, threads) in [("thirds", extent / 3.0, 2), ("halves", extent / 2.0, 1)] {
        let (out, s) = job(dir.path(), &input, name, tile, threads, 3.0);
        assert!(s.tiles > 4, "{name}: {} tiles", s.tiles);
        assert!(s.stitch.seam_samples > 1000, "{name}: {} seam samples", s.stitch.seam_samples);
        assert_eq!(s.stitch.seam_disagreements, 0, "{name}: neighbouring tiles evaluate one field");
        assert_eq!(s.stitch.capped_after_repair, 0, "{name}: repairs reach every point the surface needs");
        assert_eq!(s.stitch.lattice_points, s0.stitch.lattice_points, "{name}: the untiled run's lattice points");
        let report = validate(&read_mesh(&out).unwrap());
        assert!(report.is_valid(), "{name}: {}", report.failures());
        assert_eq!(report.components, validate(&read_mesh(&untiled).unwrap()).components, "{name}: components");
        // The same surface up to rounding (tile frames differ by a translation in f32).
        let d = vertex_distances(&out, &untiled);
        let p99 = d[d.len() * 99 / 100];
        assert!(p99 < 0.01 * H, "{name}: p99 vertex distance to the untiled mesh {p99} (h = {H})");
    }
    // Each tile encoding its own crop: the tiles' fields differ at the seams.
    let (_, s) = job(dir.path(), &input, "crops", extent / 3.0, 2, 0.0);
    assert!(
        s.stitch.seam_disagreements > 0,
        "per-tile encoding: {} of {} seam samples disagree",
        s.stitch.seam_disagreements,
        s.stitch.seam_samples
    );

    // A rerun after an input change must not reuse stale blocks or tiles: it gives what a fresh
    // run on the changed input gives. Blocks read further than tiles, so a tile whose own
    // points did not change can still depend on the moved one.
    let (before, _) = job(dir.path(), &input, "thirds", extent / 3.0, 2, 3.0);
    let before = std::fs::read(before).unwrap();
    let text = std::fs::read_to_string(&input).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let v: Vec<f64> = lines[9000].split_whitespace().map(|t| t.parse().unwrap()).collect();
    lines[9000] = format!("{:.6} {:.6} {:.6}", v[0], v[1], v[2] + 0.01);
    std::fs::write(&input, lines.join("\n") + "\n").unwrap();
    let (rerun, s) = job(dir.path(), &input, "thirds", extent / 3.0, 2, 3.0);
    assert!(s.tiles_reused < s.tiles, "tiles that use the moved point rerun");
    let (fresh, _) = job(dir.path(), &input, "fresh", extent / 3.0, 2, 3.0);
    let rerun = std::fs::read(rerun).unwrap();
    assert_ne!(rerun, before, "the moved point changes the mesh");
    assert_eq!(rerun, std::fs::read(fresh).unwrap(), "a rerun equals a fresh run");
}

#[test]
fn blocks_over_the_cap_are_encoded_in_parts_and_the_mesh_still_ignores_the_tiling() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("scene.xyz");
    let extent = scene(&input);
    // A cap far below the blocks' context: every block with points is divided.
    let cap = 1500;
    let (untiled, s0) = job_capped(dir.path(), &input, "untiled", 10.0 * extent, 2, 3.0, cap);
    let b0 = s0.blocks_tiles.expect("blocks");
    assert!(b0.divided > 0 && b0.parts > 2 * b0.divided, "{b0:?}");
    let report = validate(&read_mesh(&untiled).unwrap());
    assert!(report.is_valid(), "untiled: {}", report.failures());
    let (out, s) = job_capped(dir.path(), &input, "thirds", extent / 3.0, 2, 3.0, cap);
    assert!(s.tiles > 4);
    assert_eq!(s.stitch.seam_disagreements, 0, "neighbouring tiles evaluate one field");
    assert_eq!(s.stitch.lattice_points, s0.stitch.lattice_points, "the untiled run's lattice points");
    let report = validate(&read_mesh(&out).unwrap());
    assert!(report.is_valid(), "thirds: {}", report.failures());
    let d = vertex_distances(&out, &untiled);
    assert!(d[d.len() * 99 / 100] < 0.01 * H, "p99 vertex distance to the untiled mesh {}", d[d.len() * 99 / 100]);
    // The parts' rows are not the undivided blocks' (their context is smaller).
    let (whole, _) = job(dir.path(), &input, "whole", 10.0 * extent, 2, 3.0);
    assert_ne!(std::fs::read(whole).unwrap(), std::fs::read(untiled).unwrap());
}
