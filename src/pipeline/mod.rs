//! The main job: `source → bin → plan → tile load → infer → stitch → write` over bounded
//! crossbeam channels (DESIGN.md §2). Tiles are independent: each owns its lattice points and
//! writes one self-contained file into the work directory; the stitch merges them on the global
//! lattice, so the mesh does not depend on the tiling, the thread count or the finishing order.
//!
//! The same phases run as separate commands for array jobs (DESIGN.md §6): [`plan`] bins the
//! input and writes the manifest, [`tile_index`] runs one tile (any process, any machine sharing
//! the work directory; running an index twice is harmless), [`stitch_dir`] merges the tiles and
//! writes the mesh. [`run`] does all three in one process.

mod added;
pub mod blocks;
pub mod field;
pub mod lock;
pub mod manifest;
pub mod plan;
pub mod progress;
pub mod spill;
pub mod stitch;
pub mod tile;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crossbeam_channel::bounded;
use serde::Serialize;

use crate::config::Config;
use crate::error::{ConfigError, Error, MeshError, ReadError, WriteError};
use crate::io::{self, PointBatch, ReadOptions, ReadStats, ply_writer::PlyWriteOptions};
use crate::mesh::grow::GrowConfig;
use field::TileField;
use manifest::{Manifest, TileRecord, TileState, TileStatus};
use plan::{Plan, PlanParams, TileId};
use progress::Progress;
use spill::{Gathered, Spill, SpillWriter};
use stitch::{StitchConfig, StitchStats};
use tile::{TileResult, TileStats};

/// FNV-1a 64 of bytes (manifest hashes; not cryptographic).
pub fn fnv64(bytes: &[u8]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

/// Work of one stage: items and bytes passed on, time working and time blocked on a channel.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StageMetrics {
    /// Stage name.
    pub stage: String,
    /// Items produced.
    pub items: u64,
    /// Bytes produced (approximate payload).
    pub bytes: u64,
    /// Seconds working.
    pub busy_secs: f64,
    /// Seconds blocked sending downstream (back-pressure) or waiting for input.
    pub blocked_secs: f64,
    /// The process's peak resident memory when the stage ended (VmHWM): the stage where it
    /// jumps is the one that sets the run's peak.
    pub peak_rss_bytes: u64,
}

/// The process's peak resident set so far (Linux `VmHWM`; 0 where unavailable).
pub fn peak_rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok()))
        .map_or(0, |kb| kb * 1024)
}

/// The run summary (`summary.json` in the work directory).
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// Binary version.
    pub version: String,
    /// The field (network and weights hash, or the stand-in).
    pub field: String,
    /// Inputs read.
    pub inputs: Vec<PathBuf>,
    /// Reader counters, summed over inputs.
    pub read: ReadStats,
    /// The plan's key numbers.
    pub voxel_size: f64,
    /// Median point spacing.
    pub median_spacing: f64,
    /// Snapped tile edge.
    pub tile_size: f64,
    /// Halo.
    pub halo: f64,
    /// Tiles in the plan.
    pub tiles: usize,
    /// Grid tiles split for their point budget (adaptive splitting).
    pub split_tiles: usize,
    /// Sub-tiles per axis of the finest split (1 = none).
    pub finest_split: i64,
    /// Tiles whose results were already in the work directory (an earlier run or `tile` job).
    pub tiles_reused: usize,
    /// Indices of tiles that failed (meshed as holes with `--allow-partial`).
    pub failed_tiles: Vec<usize>,
    /// Whether the spill of an earlier run was reused (no input read).
    pub spill_reused: bool,
    /// Sum of the tiles' counters.
    pub tile_totals: TileStats,
    /// Stitch counters.
    pub stitch: StitchStats,
    /// Encoder blocks of the tile stage (encoded, read back from their files); `None` for
    /// fields without blocks or when no tile ran.
    pub blocks_tiles: Option<blocks::BlockStats>,
    /// Encoder blocks read by the stitch's owner reloads.
    pub blocks_stitch: Option<blocks::BlockStats>,
    /// Per-stage metrics.
    pub stages: Vec<StageMetrics>,
    /// Output vertices.
    pub vertices: u64,
    /// Output faces.
    pub faces: u64,
    /// Wall seconds.
    pub secs: f64,
}

/// Everything a run needs besides the config.
pub struct RunInputs<'a> {
    /// Point files.
    pub inputs: &'a [PathBuf],
    /// Output mesh.
    pub output: &'a Path,
    /// The field of a tile.
    pub field: &'a dyn TileField,
    /// The network's largest neighbourhood (sizes the halo).
    pub max_neighbours: usize,
    /// Progress reporting.
    pub progress: &'a Progress,
}

/// The work directory of a run.
pub fn work_dir(cfg: &Config, output: &Path) -> PathBuf {
    if !cfg.pipeline.work_dir.is_empty() {
        return PathBuf::from(&cfg.pipeline.work_dir);
    }
    let name = output.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    output.with_file_name(format!("{name}.work"))
}

fn tile_file(dir: &Path, t: TileId) -> PathBuf {
    dir.join("tiles").join(format!("tile_{}_{}_{}.bin", t[0], t[1], t[2]))
}

/// The status a tile run leaves (done or failed, seconds, error, who ran it).
fn status_file(dir: &Path, t: TileId) -> PathBuf {
    dir.join("tiles").join(format!("tile_{}_{}_{}.json", t[0], t[1], t[2]))
}

/// The tile's field state (encoded latents): reloading a tile for stitch repairs reads it
/// instead of running the encoder again. Lives with the tile files, so it is invalidated with
/// them.
fn state_file(dir: &Path, t: TileId) -> PathBuf {
    dir.join("tiles").join(format!("state_{}_{}_{}.zst", t[0], t[1], t[2]))
}

pub(crate) fn spill_path(dir: &Path) -> PathBuf {
    dir.join("points.spill")
}

pub(crate) fn spill_index_path(dir: &Path) -> PathBuf {
    dir.join("points.spill.idx")
}

/// Fewest points a run reconstructs from.
const MIN_POINTS: u64 = 10;

/// Points per read batch.
const READ_BATCH: usize = 1 << 18;

/// A stage measured as one busy stretch since `since`.
fn timed_stage(stage: &str, items: u64, since: Instant) -> StageMetrics {
    StageMetrics { stage: stage.into(), items, busy_secs: since.elapsed().as_secs_f64(), ..Default::default() }
}

/// Records a finished stage with the peak memory so far.
fn push_stage(stages: &mut Vec<StageMetrics>, mut m: StageMetrics) {
    m.peak_rss_bytes = peak_rss_bytes();
    stages.push(m);
}

fn add_stats(a: &mut ReadStats, b: &ReadStats) {
    a.records_read += b.records_read;
    a.points_delivered += b.points_delivered;
    a.dropped_nonfinite += b.dropped_nonfinite;
    a.dropped_class += b.dropped_class;
    a.dropped_withheld += b.dropped_withheld;
}

fn alive(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

/// Removes temporary files (`.NAME.PID.tmp`, see [`io::atomic_write`] and the PLY writer) that
/// a killed process left in `dir`, when `keep(NAME)` says they are ours and their process is
/// gone. Live processes' files are left alone (a concurrent `tile` job may be writing).
fn sweep_temps(dir: &Path, ours: &dyn Fn(&str) -> bool) {
    let Ok(rd) = std::fs::read_dir(dir) else { return };
    for e in rd.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(inner) = name.strip_prefix('.').and_then(|n| n.strip_suffix(".tmp")) else { continue };
        let Some((stem, pid)) = inner.rsplit_once('.') else { continue };
        let Ok(pid) = pid.parse::<u32>() else { continue };
        if ours(stem) && !alive(pid) {
            tracing::debug!(file = %e.path().display(), "removing a temporary file of a killed run");
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Sweeps the work directory and the output's directory (only the output's own temporaries).
fn sweep_all(dir: &Path, output: &Path) {
    sweep_temps(dir, &|_| true);
    sweep_temps(&dir.join("tiles"), &|_| true);
    // The block folders (`blocks_<key>`): block files being written, encoder round sums.
    for e in std::fs::read_dir(dir).into_iter().flatten().filter_map(|e| e.ok()) {
        if e.file_name().to_string_lossy().starts_with("blocks_") && e.path().is_dir() {
            sweep_temps(&e.path(), &|_| true);
        }
    }
    let name = output.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let stem = output.file_stem().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let parent = output.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    sweep_temps(parent, &|s: &str| s.starts_with(&format!("{name}.")) || s == format!("{stem}.prj") || s == format!("{stem}.offset.json"));
}

/// Read → bin: one pass over every input into the spill. Reading runs on its own thread and
/// hands batches over a channel of two, so decoding overlaps binning in bounded memory.
fn bin(
    inputs: &[PathBuf],
    cfg: &Config,
    spill_path: &Path,
    cell: f64,
    stages: &mut Vec<StageMetrics>,
) -> Result<(Spill, ReadStats, Option<String>), Error> {
    let opts = ReadOptions {
        classes_dropped: cfg.input.classes_dropped.clone(),
        allow_truncated: cfg.input.allow_truncated,
        keep_all_records: false,
    };
    let mut has_rgb = false;
    let mut crs: Option<String> = None;
    for p in inputs {
        let src = io::open(p, &opts)?;
        has_rgb |= src.info().attributes.iter().any(|a| a == "rgb");
        if crs.is_none() {
            crs = src.info().crs_wkt.clone();
        }
    }
    let buffer = spill_buffer_bytes(cfg) as usize;
    let mut writer = SpillWriter::create(spill_path, cell, buffer, has_rgb)?;
    // Full batches go down `tx`; emptied ones come back on `free_tx`, so three batches are
    // all the reading ever allocates.
    let (tx, rx) = bounded::<PointBatch>(2);
    let (free_tx, free_rx) = bounded::<PointBatch>(3);
    for _ in 0..3 {
        let _ = free_tx.send(PointBatch::default());
    }
    let back_tx = free_tx.clone();
    let mut bin_m = StageMetrics { stage: "bin".into(), ..Default::default() };
    let result = std::thread::scope(|s| -> Result<(ReadStats, StageMetrics), Error> {
        let reader = s.spawn(move || -> Result<(ReadStats, StageMetrics), Error> {
            let mut read_m = StageMetrics { stage: "read".into(), ..Default::default() };
            let mut total = ReadStats::default();
            for p in inputs {
                let mut src = io::open(p, &opts)?;
                loop {
                    let t = Instant::now();
                    let Ok(mut batch) = free_rx.recv() else { return Ok((total, read_m)) };
                    read_m.blocked_secs += t.elapsed().as_secs_f64();
                    let t = Instant::now();
                    let n = src.fill(&mut batch, READ_BATCH)?;
                    read_m.busy_secs += t.elapsed().as_secs_f64();
                    if n == 0 {
                        let _ = back_tx.send(batch);
                        break;
                    }
                    read_m.items += 1;
                    read_m.bytes += (batch.len() * 24) as u64;
                    let t = Instant::now();
                    if tx.send(batch).is_err() {
                        return Ok((total, read_m));
                    }
                    read_m.blocked_secs += t.elapsed().as_secs_f64();
                }
                add_stats(&mut total, &src.stats());
            }
            Ok((total, read_m))
        });
        let mut write_err = None;
        loop {
            let t = Instant::now();
            let Ok(batch) = rx.recv() else { break };
            bin_m.blocked_secs += t.elapsed().as_secs_f64();
            let t = Instant::now();
            if write_err.is_none()
                && let Err(e) = writer.push(&batch.positions, &batch.rgb)
            {
                write_err = Some(e);
            }
            bin_m.busy_secs += t.elapsed().as_secs_f64();
            bin_m.items += 1;
            bin_m.bytes += (batch.len() * 24) as u64;
            let _ = free_tx.send(batch);
        }
        let (stats, read_m) = reader.join().map_err(|_| MeshError::Occupancy("reader thread panicked".into()))??;
        if let Some(e) = write_err {
            return Err(e.into());
        }
        Ok((stats, read_m))
    });
    let (stats, read_m) = result?;
    push_stage(stages, read_m);
    push_stage(stages, bin_m);
    let spill = writer.finish()?;
    Ok((spill, stats, crs))
}

/// Median nearest-neighbour distance of the spill's sample points (chosen by position hash)
/// to all points: exact for each sample, so the estimate — and with it the lattice — does not
/// depend on the binning or the tile size.
fn spacing(spill: &Spill) -> Result<f64, Error> {
    let mut d = Vec::with_capacity(spill.samples.len());
    for s in &spill.samples {
        let mut r = spill.cell_size() / 8.0;
        for _ in 0..6 {
            let g = spill
                .gather(s.map(|v| v - r), s.map(|v| v + r))
                .map_err(|e| WriteError::Io { path: spill.path().to_path_buf(), source: e })?;
            let nn = g
                .positions
                .iter()
                .map(|q| ((q[0] - s[0]).powi(2) + (q[1] - s[1]).powi(2) + (q[2] - s[2]).powi(2)).sqrt())
                .filter(|&x| x > 0.0)
                .fold(f64::INFINITY, f64::min);
            // Exact once the nearest point lies within the box's inscribed ball.
            if nn <= r {
                d.push(nn);
                break;
            }
            r *= 2.0;
        }
    }
    if d.is_empty() {
        return Ok(f64::NAN);
    }
    d.sort_by(f64::total_cmp);
    Ok(d[d.len() / 2])
}

/// The tiles to run, with their core point counts (one pass over the spill). A tile runs when
/// it owns a corner of a seed cell (a cell holding points, dilated): the surface can pass
/// through a tile whose core holds no point, just past the last points of a scan.
fn assign_tiles(plan: &mut Plan, spill: &Spill) -> Result<(), Error> {
    let mut counts: std::collections::BTreeMap<TileId, u64> = Default::default();
    let mut g = Gathered::default();
    let d = plan.seed_dilation_cells;
    let mut last: Option<([i64; 3], [i64; 3])> = None;
    let mut touched = Vec::new();
    for k in spill.cells() {
        g.positions.clear();
        g.rgb.clear();
        spill.read_cell(k, &mut g).map_err(|e| WriteError::Io { path: spill.path().to_path_buf(), source: e })?;
        for p in &g.positions {
            let c = plan.lattice.cell_of(*p);
            *counts.entry(plan.owner(c)).or_default() += 1;
            let (lo, hi) = (c.map(|v| v - d), c.map(|v| v + d + 1));
            let span = (plan.owner(lo), plan.owner(hi));
            if last == Some(span) {
                continue;
            }
            last = Some(span);
            plan.tiles_in_box(lo, hi, &mut touched);
            for &t in &touched {
                counts.entry(t).or_default();
            }
        }
    }
    plan.tiles = counts.keys().copied().collect();
    plan.tile_points = counts.values().copied().collect();
    Ok(())
}

/// Bytes a loaded tile costs per point it sees (points, thinned copy, k-d trees, latents and
/// their projection, batch buffers), measured roughly on the cpu profile.
const TILE_BYTES_PER_POINT: u64 = 600;

/// Estimated bytes of tile `t` loaded with `core` points (its halo adds points in proportion).
fn tile_bytes(plan: &Plan, t: TileId, core: u64) -> u64 {
    let edge = plan.core_cells(t) as f64 * plan.h();
    let grow = (1.0 + 2.0 * plan.halo / edge).powi(3);
    (core as f64 * grow) as u64 * TILE_BYTES_PER_POINT
}

/// The largest estimated tile: (tile, core points, bytes).
fn largest_tile(plan: &Plan) -> (TileId, u64, u64) {
    plan.tiles.iter().zip(&plan.tile_points).map(|(&t, &n)| (t, n, tile_bytes(plan, t, n))).max_by_key(|e| e.2).unwrap_or(([0; 3], 0, 0))
}

/// Bytes one tile may take: the budget less the spill buffer, shared by `workers` running
/// tiles and two queued.
fn tile_byte_budget(cfg: &Config, workers: usize) -> u64 {
    (cfg.pipeline.memory_budget_bytes - spill_buffer_bytes(cfg)) / (workers as u64 + 2)
}

/// Whether a tile is over its budgets: estimated bytes or `max_tile_points` core points.
fn over_budget(plan: &Plan, cfg: &Config, workers: usize, t: TileId, core: u64) -> bool {
    let cap = cfg.pipeline.max_tile_points;
    (cap > 0 && core > cap) || tile_bytes(plan, t, core) > tile_byte_budget(cfg, workers)
}

/// Adaptive splitting (DESIGN §2 plan): while a tile is over its budget, its grid tile is
/// split in two along every axis (each split a pass over the spill to recount), down to tiles
/// of one lattice point per edge. Splitting changes which tile owns a lattice point, never the
/// lattice, so the mesh does not depend on it. Returns the split grid tiles.
fn split_tiles(plan: &mut Plan, spill: &Spill, cfg: &Config, workers: usize) -> Result<usize, Error> {
    for _ in 0..16 {
        let mut grow: std::collections::BTreeMap<TileId, i64> = plan.splits.iter().copied().collect();
        let mut changed = false;
        for (&t, &n) in plan.tiles.iter().zip(&plan.tile_points) {
            if !over_budget(plan, cfg, workers, t, n) {
                continue;
            }
            let (g, s) = plan.split_parts(t);
            // Below the halo's width a split adds more halo than it removes core.
            let halves = plan.core_cells(t) as f64 * plan.h() / 2.0 >= plan.halo;
            if (halves || cfg.pipeline.max_tile_points > 0) && s * 2 <= plan.tile_cells && grow.get(&g).copied().unwrap_or(1) == s {
                grow.insert(g, s * 2);
                changed = true;
            }
        }
        if !changed {
            break;
        }
        plan.set_splits(grow.into_iter().collect());
        assign_tiles(plan, spill)?;
        tracing::info!(
            split_tiles = plan.splits.len(),
            finest = plan.split_scale,
            tiles = plan.tiles.len(),
            "tiles over their point budget split"
        );
    }
    Ok(plan.splits.len())
}

/// Bytes of neighbour rows an encoder convolution holds at once: a sixty-fourth of the budget
/// (32 MiB of the default 2 GiB). A block's keyed pass grows with the points the scan puts in
/// the block (an interior block of the 10M block: 224 MB of rows at level 0), so without a
/// bound the encoder, not `--memory`, set the tile stage's peak; past the bound a conv
/// recomputes its earlier passes group by group (same rows, more encoder time). A thirty-second
/// (session 21): five interior 10M tiles with their blocks encoded peaked at 226.3 MB against
/// 190.7 MB at a sixty-fourth, for ~5 % more time (BENCHMARKS.md).
pub fn encoder_row_bytes(cfg: &Config) -> usize {
    match cfg.pipeline.encoder_bytes {
        0 => (cfg.pipeline.memory_budget_bytes / 64) as usize,
        b => b as usize,
    }
}

/// Estimated peak bytes of the tile stage: `workers` tiles running, two queued, the spill
/// buffer.
fn tile_stage_bytes(plan: &Plan, cfg: &Config, workers: usize) -> u64 {
    largest_tile(plan).2 * (workers as u64 + 2) + spill_buffer_bytes(cfg)
}

/// Bytes of points the bin stage buffers before it compresses them into the spill: a
/// thirty-second of the budget (64 MiB of the default 2 GiB). The buffer fills on any scan
/// larger than it, so its share is what the bin stage adds to the peak however large the scan;
/// at a tenth (214 MB) the 50M block's bin stage set the stand-in run's peak (337 MB against
/// 279 MB for its stitch), above the network's tile stage (BENCHMARKS.md, session 16). A
/// smaller buffer cuts the chunks smaller (the fullest cells are flushed first): the 50M bin
/// stage took 24.4 s against 22.8 s, the mesh the same bytes.
fn spill_buffer_bytes(cfg: &Config) -> u64 {
    cfg.pipeline.memory_budget_bytes / 32
}

/// Refuses a budget too small for the largest tile (exit 64) before any tile runs: what
/// splitting could not bring under the budget cannot be honoured.
fn check_budget(plan: &Plan, cfg: &Config, workers: usize) -> Result<(), Error> {
    let (_, max_core, per_tile) = largest_tile(plan);
    let need = tile_stage_bytes(plan, cfg, workers);
    if need > cfg.pipeline.memory_budget_bytes {
        return Err(ConfigError::Invalid {
            key: "pipeline.memory_budget_bytes".into(),
            value: cfg.pipeline.memory_budget_bytes.to_string(),
            reason: format!(
                "too small: the largest tile holds {max_core} core points (~{} MB loaded, {workers} workers + 2 queued) and needs about {} MB; \
                 raise --memory, lower --tile or --threads",
                per_tile >> 20,
                need >> 20
            ),
        }
        .into());
    }
    Ok(())
}

fn threads_of(cfg: &Config) -> usize {
    if cfg.pipeline.threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { cfg.pipeline.threads as usize }
}

fn in_pool<T: Send>(cfg: &Config, f: impl FnOnce(usize) -> Result<T, Error> + Send) -> Result<T, Error> {
    let threads = threads_of(cfg);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| ConfigError::Invalid {
        key: "pipeline.threads".into(),
        value: threads.to_string(),
        reason: e.to_string(),
    })?;
    pool.install(|| f(threads))
}

/// Growth settings of the tiles and the stitch.
fn grow_config(cfg: &Config) -> GrowConfig {
    GrowConfig {
        refine_iterations: cfg.mesh.refine_iterations,
        min_component_faces: cfg.mesh.min_component_faces,
        batch_queries: cfg.mesh.batch_queries as usize,
        max_evaluations: cfg.pipeline.max_tile_evaluations,
        domain: None,
        // The low-pass is `recon`'s only: a tile's values would need its neighbours' raw field.
        smooth_sigma_voxels: 0.0,
        // So is tunnel closing: a tile sees only part of a tunnel's rim.
        tunnel_logit: 0.0,
    }
}

/// A plan and its open spill.
pub struct Planned {
    /// The manifest (written to the work directory).
    pub manifest: Manifest,
    /// The spill.
    pub spill: Spill,
    /// Whether the spill of an earlier plan was reused.
    pub spill_reused: bool,
}

/// Reads the tile states from the work directory's files into the manifest.
fn refresh_states(m: &mut Manifest, dir: &Path) {
    for rec in &mut m.tiles {
        let key = u64::from_str_radix(&rec.key, 16).unwrap_or(0);
        rec.state = TileState::Pending;
        rec.secs = None;
        rec.error = None;
        if let Some(r) = std::fs::read(tile_file(dir, rec.id)).ok().and_then(|b| TileResult::from_bytes(&b))
            && r.key == key
        {
            rec.state = TileState::Done;
            rec.secs = Some(r.stats.secs);
            continue;
        }
        if let Some(s) = std::fs::read(status_file(dir, rec.id)).ok().and_then(|b| serde_json::from_slice::<TileStatus>(&b).ok())
            && s.key == rec.key
            && s.state == TileState::Failed
        {
            rec.state = TileState::Failed;
            rec.secs = Some(s.secs);
            rec.error = s.error;
        }
    }
}

/// Plan: inputs → spill (reused when the inputs, the input filters and the fine-cell size are
/// unchanged and the spill is complete), spacing, lattice, tiles, per-tile keys → manifest.
/// The caller holds the work-directory lock.
fn plan_in(ri: &RunInputs<'_>, cfg: &Config, dir: &Path, stages: &mut Vec<StageMetrics>) -> Result<Planned, Error> {
    std::fs::create_dir_all(dir.join("tiles")).map_err(|e| WriteError::Create { path: dir.to_path_buf(), source: e })?;
    sweep_all(dir, ri.output);
    let inputs: Vec<manifest::InputRecord> = ri.inputs.iter().map(|p| manifest::input_record(p)).collect::<Result<_, _>>()?;
    // Fine cells of half a tile: a tile's gather reads a few of them.
    let fine = (cfg.tiling.tile_size / 2.0).max(1e-9);
    let spill_key = manifest::hex_hash(
        format!(
            "{}|{}|{}|{}",
            env!("CARGO_PKG_VERSION"),
            serde_json::to_string(&inputs).unwrap_or_default(),
            serde_json::to_string(&cfg.input).unwrap_or_default(),
            fine.to_bits()
        )
        .as_bytes(),
    );
    let old = Manifest::load(dir).ok();
    let reuse = old
        .as_ref()
        .filter(|m| m.spill_key == spill_key)
        .and_then(|m| Spill::open(&spill_path(dir), &spill_index_path(dir)).map(|s| (s, m.read, m.crs.clone())));
    let spill_reused = reuse.is_some();
    let (spill, read, crs) = match reuse {
        Some(r) => {
            tracing::info!(points = r.0.points, "reusing the spill of an earlier run (inputs unchanged)");
            r
        }
        None => {
            ri.progress.phase("read", ri.inputs.len() as u64);
            // A stale index must never describe a new spill: remove it before writing.
            let _ = std::fs::remove_file(spill_index_path(dir));
            let (spill, read, crs) = bin(ri.inputs, cfg, &spill_path(dir), fine, stages)?;
            spill.save_index(&spill_index_path(dir))?;
            (spill, read, crs)
        }
    };
    if spill.points < MIN_POINTS {
        return Err(ReadError::BadData {
            path: ri.inputs[0].clone(),
            what: format!("only {} usable points after filtering; a surface needs at least {MIN_POINTS}", spill.points),
        }
        .into());
    }
    let sp = spacing(&spill)?;
    let params = PlanParams::from_config(&cfg.tiling, ri.max_neighbours);
    let mut plan = Plan::new(spill.bounds, sp, &params);
    assign_tiles(&mut plan, &spill)?;
    split_tiles(&mut plan, &spill, cfg, threads_of(cfg))?;
    tracing::info!(
        points = spill.points,
        median_spacing = plan.spacing,
        voxel_size = plan.h(),
        tile_size = plan.tile_size(),
        requested_tile_size = cfg.tiling.tile_size,
        halo = plan.halo,
        tiles = plan.tiles.len(),
        "plan (tile edge snapped to a multiple of the voxel size)"
    );
    // What every tile's result depends on besides its own points. The evaluation cap is left
    // out: raising it must not invalidate tiles that finished under it.
    let gkey = GrowConfig { max_evaluations: 0, ..grow_config(cfg) };
    let tile_key = manifest::hex_hash(
        format!(
            "{}|{}|{}|{:?}",
            env!("CARGO_PKG_VERSION"),
            ri.field.describe(),
            serde_json::to_string(&plan.tile_invariant()).unwrap_or_default(),
            gkey
        )
        .as_bytes(),
    );
    let tiles: Vec<TileRecord> = plan
        .tiles
        .iter()
        .zip(&plan.tile_points)
        .enumerate()
        .map(|(index, (&id, &core_points))| {
            let (lo, hi) = plan.gather_box(id);
            let (lo, hi) = ri.field.context_box(&plan, lo, hi);
            // The core is in the key: a split changes a tile's extent under the same id.
            let k = fnv64(format!("{tile_key}|{id:?}|{:?}|{:016x}", plan.core(id), spill.content_key(lo, hi)).as_bytes()).max(1);
            TileRecord { index, id, core_points, key: format!("{k:016x}"), state: TileState::Pending, secs: None, error: None }
        })
        .collect();
    let mut m = Manifest {
        format: manifest::FORMAT,
        version: env!("CARGO_PKG_VERSION").into(),
        field: ri.field.describe(),
        config: cfg.clone(),
        config_hash: manifest::hex_hash(cfg.to_toml().as_bytes()),
        inputs,
        spill_key,
        output: ri.output.to_path_buf(),
        crs,
        read,
        tile_key,
        plan,
        tiles,
    };
    refresh_states(&mut m, dir);
    m.save(dir)?;
    Ok(Planned { manifest: m, spill, spill_reused })
}

/// Outcome of running one tile.
#[derive(Debug, Clone, PartialEq)]
pub enum TileOutcome {
    /// Its result was already there (same key): nothing run.
    AlreadyDone,
    /// Ran and finished.
    Done,
    /// Ran and failed (for example its evaluation cap, DESIGN §6): recorded, not fatal.
    Failed(String),
}

fn me() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_string()).unwrap_or_default();
    format!("{}@{host}", std::process::id())
}

/// Runs one tile on gathered points and records the outcome in the work directory. Errors
/// that are the tile's own (a runaway growth hitting the cap) become `Failed`; anything else
/// (I/O, signals) stops the run.
fn run_tile(m: &Manifest, rec: &TileRecord, g: Gathered, field: &dyn TileField, dir: &Path) -> Result<(TileOutcome, TileResult), Error> {
    let gcfg = grow_config(&m.config);
    let t0 = Instant::now();
    let key = u64::from_str_radix(&rec.key, 16).unwrap_or(0);
    match tile::run_gathered(&m.plan, field, rec.id, g, &gcfg, Some(&state_file(dir, rec.id))) {
        Ok(mut r) => {
            r.key = key;
            r.write(&tile_file(dir, rec.id))?;
            let st = TileStatus { key: rec.key.clone(), state: TileState::Done, secs: r.stats.secs, error: None, by: me() };
            io::atomic_write(&status_file(dir, rec.id), &serde_json::to_vec(&st).unwrap_or_default())?;
            Ok((TileOutcome::Done, r))
        }
        Err(e @ Error::Mesh(MeshError::EvaluationCap { .. })) => {
            let msg = e.to_string();
            tracing::warn!(index = rec.index, tile = ?rec.id, "tile failed: {msg}");
            let st = TileStatus {
                key: rec.key.clone(),
                state: TileState::Failed,
                secs: t0.elapsed().as_secs_f64(),
                error: Some(msg.clone()),
                by: me(),
            };
            io::atomic_write(&status_file(dir, rec.id), &serde_json::to_vec(&st).unwrap_or_default())?;
            Ok((TileOutcome::Failed(msg), TileResult::default()))
        }
        Err(e) => {
            // An error while a signal is pending is the signal's (exit 75 / 130), not the tile's.
            crate::signal::check()?;
            Err(e)
        }
    }
}

/// `plan`: bins the inputs and writes the manifest; returns it (tile states included).
pub fn plan(ri: &RunInputs<'_>, cfg: &Config) -> Result<Manifest, Error> {
    let dir = work_dir(cfg, ri.output);
    std::fs::create_dir_all(&dir).map_err(|e| WriteError::Create { path: dir.clone(), source: e })?;
    let _lock = lock::WorkLock::acquire(&dir)?;
    let mut stages = Vec::new();
    let p = in_pool(cfg, |_| plan_in(ri, cfg, &dir, &mut stages))?;
    Ok(p.manifest)
}

/// `tile --index N`: runs tile `index` of the manifest in `dir` unless its current result is
/// already there. Takes no lock: array tasks run concurrently, and a tile run twice writes the
/// same bytes (atomic renames). `threads` overrides the manifest's thread count (0 = keep).
pub fn tile_index(dir: &Path, index: usize, field: &dyn TileField, threads: u32) -> Result<TileOutcome, Error> {
    let mut m = Manifest::load(dir)?;
    if threads > 0 {
        m.config.pipeline.threads = threads;
    }
    let Some(rec) = m.tiles.get(index).cloned() else {
        return Err(ConfigError::Invalid {
            key: "--index".into(),
            value: index.to_string(),
            reason: format!("the plan in {} has {} tiles (indices 0..{})", dir.display(), m.tiles.len(), m.tiles.len().saturating_sub(1)),
        }
        .into());
    };
    if field.describe() != m.field {
        return Err(ConfigError::Invalid {
            key: "model".into(),
            value: field.describe(),
            reason: format!("the plan was made for {}; tile jobs use the plan's model", m.field),
        }
        .into());
    }
    let key = u64::from_str_radix(&rec.key, 16).unwrap_or(0);
    if std::fs::read(tile_file(dir, rec.id)).ok().and_then(|b| TileResult::from_bytes(&b)).is_some_and(|r| r.key == key) {
        tracing::info!(index, tile = ?rec.id, "tile already done");
        return Ok(TileOutcome::AlreadyDone);
    }
    let spill = Spill::open(&spill_path(dir), &spill_index_path(dir))
        .ok_or_else(|| ReadError::BadData { path: spill_path(dir), what: "the spill is missing or incomplete; rerun `plan`".into() })?;
    // Before the tile's work, not after it: a `tiles/` folder removed since the plan (a
    // cleaned work directory) failed the write at the end of a long tile.
    let tiles = dir.join("tiles");
    std::fs::create_dir_all(&tiles).map_err(|e| WriteError::Create { path: tiles, source: e })?;
    let cfg = m.config.clone();
    field.attach(dir)?;
    in_pool(&cfg, |_| {
        let (lo, hi) = m.plan.gather_box(rec.id);
        let g = spill.gather(lo, hi).map_err(|e| WriteError::Io { path: spill.path().to_path_buf(), source: e })?;
        let (o, r) = run_tile(&m, &rec, g, field, dir)?;
        if o == TileOutcome::Done {
            tracing::info!(index, tile = ?rec.id, points = r.stats.points_seen, secs = r.stats.secs, "tile done");
        }
        Ok(o)
    })
}

/// Settings a `stitch` may change after the plan.
#[derive(Debug, Clone, Copy, Default)]
pub struct StitchOverrides {
    /// Mesh even when tiles failed (their regions become holes), exit 2.
    pub allow_partial: bool,
    /// Write a mesh that fails validation.
    pub allow_open: bool,
    /// Threads (0 = keep the plan's).
    pub threads: u32,
}

/// `stitch`: merges the tiles of the plan in `dir` and writes the mesh to the plan's output.
pub fn stitch_dir(dir: &Path, field: &dyn TileField, ov: StitchOverrides, progress: &Progress) -> Result<RunSummary, Error> {
    let t0 = Instant::now();
    let _lock = lock::WorkLock::acquire(dir)?;
    let mut m = Manifest::load(dir)?;
    apply_overrides(&mut m.config, ov);
    sweep_all(dir, &m.output.clone());
    let spill = Spill::open(&spill_path(dir), &spill_index_path(dir))
        .ok_or_else(|| ReadError::BadData { path: spill_path(dir), what: "the spill is missing or incomplete; rerun `plan`".into() })?;
    let cfg = m.config.clone();
    in_pool(&cfg, |_| stitch_in(&mut m, &spill, field, dir, (Vec::new(), None), None, true, progress, t0))
}

fn apply_overrides(cfg: &mut Config, ov: StitchOverrides) {
    cfg.pipeline.allow_partial |= ov.allow_partial;
    cfg.mesh.allow_open |= ov.allow_open;
    if ov.threads > 0 {
        cfg.pipeline.threads = ov.threads;
    }
}

/// Runs the whole job; returns the summary (also written to the work directory).
pub fn run(ri: &RunInputs<'_>, cfg: &Config) -> Result<RunSummary, Error> {
    let t0 = Instant::now();
    let dir = work_dir(cfg, ri.output);
    std::fs::create_dir_all(&dir).map_err(|e| WriteError::Create { path: dir.clone(), source: e })?;
    let _lock = lock::WorkLock::acquire(&dir)?;
    in_pool(cfg, |threads| {
        let mut stages = Vec::new();
        let Planned { mut manifest, spill, spill_reused } = plan_in(ri, cfg, &dir, &mut stages)?;
        check_budget(&manifest.plan, cfg, threads)?;
        let mut todo: Vec<usize> = manifest.unfinished();
        let reused = manifest.tiles.len() - todo.len();
        // The stitch's strip order: neighbours run close together and share encoder blocks.
        todo.sort_by_key(|&i| stitch::strip_key(&manifest.plan, manifest.tiles[i].id));
        let (tile_m, infer_m) = run_tiles(&manifest, &spill, ri.field, &todo, &dir, threads, ri.progress)?;
        let blocks_tiles = if todo.is_empty() { None } else { ri.field.block_stats() };
        push_stage(&mut stages, tile_m);
        push_stage(&mut stages, infer_m);
        crate::signal::check()?;
        let mut s = stitch_in(&mut manifest, &spill, ri.field, &dir, (stages, blocks_tiles), Some(reused), spill_reused, ri.progress, t0)?;
        s.spill_reused = spill_reused;
        Ok(s)
    })
}

/// Stitch, validate, write, summary. The caller holds the lock. `earlier`: the stages run
/// before and the tile stage's block counters.
#[allow(clippy::too_many_arguments)]
fn stitch_in(
    m: &mut Manifest,
    spill: &Spill,
    field: &dyn TileField,
    dir: &Path,
    earlier: (Vec<StageMetrics>, Option<blocks::BlockStats>),
    reused: Option<usize>,
    spill_reused: bool,
    progress: &Progress,
    t0: Instant,
) -> Result<RunSummary, Error> {
    let (mut stages, blocks_tiles) = earlier;
    refresh_states(m, dir);
    m.save(dir)?;
    let cfg = m.config.clone();
    let plan = &m.plan;
    let failed: Vec<&TileRecord> = m.tiles.iter().filter(|t| t.state != TileState::Done).collect();
    let failed_idx: Vec<usize> = failed.iter().map(|t| t.index).collect();
    let reused = reused.unwrap_or(m.tiles.len() - failed.len());
    if !failed.is_empty() {
        let list: Vec<String> = failed
            .iter()
            .take(20)
            .map(|t| {
                format!(
                    "{} {:?}: {}",
                    t.index,
                    t.id,
                    t.error.as_deref().unwrap_or(if t.state == TileState::Pending { "not run" } else { "failed" })
                )
            })
            .collect();
        for l in &list {
            tracing::warn!("tile {l}");
        }
        if !cfg.pipeline.allow_partial {
            return Err(Error::Partial {
                failed: failed.len(),
                tiles: m.tiles.len(),
                first: list.join("; "),
                manifest: manifest::path(dir),
            });
        }
    }
    progress.phase("stitch", 1);
    let done: Vec<TileId> = m.tiles.iter().filter(|t| t.state == TileState::Done).map(|t| t.id).collect();
    let load_result = |t: TileId| -> Result<TileResult, Error> {
        let p = tile_file(dir, t);
        let bytes = std::fs::read(&p).map_err(|e| ReadError::Io { path: p.clone(), source: e })?;
        Ok(TileResult::from_bytes(&bytes).ok_or_else(|| MeshError::Occupancy(format!("corrupt tile file {}", p.display())))?)
    };
    // The largest tile's point count sizes the repair cache (from the manifest: no file read).
    let max_seen = m.tiles.iter().map(|t| tile_bytes(plan, t.id, t.core_points) / TILE_BYTES_PER_POINT).max().unwrap_or(1);
    // Owner tiles reloaded for repairs stay cached within an eighth of the budget (estimated at
    // 600 bytes per point a tile sees, the tile stage's rate; a loaded owner holds about a fifth
    // of that, heaptrack). Repairs visit one owner at a time until its frontier is empty, so two
    // hold the owner and the neighbour a cell's corners reach into: at 10M a quarter (4 owners)
    // took 55 loads, an eighth (2) 97 (BENCHMARKS.md, session 18).
    let per_tile = max_seen.max(1) * TILE_BYTES_PER_POINT;
    let cached_tiles = ((cfg.pipeline.memory_budget_bytes / 8) / per_tile).clamp(2, 256) as usize;
    let failed_ids: BTreeSet<TileId> = failed.iter().map(|t| t.id).collect();
    // The per-tile cap is the tiles' own; repairs are bounded by their waves.
    let grow = GrowConfig { max_evaluations: u64::MAX, ..grow_config(&cfg) };
    // All-zero colour fields (LAS formats with RGB that nobody filled) are no colour.
    let colors = (spill.has_rgb && spill.rgb_max > 0 && cfg.output.vertex_colors).then_some(spill.rgb_max);
    // The stitch's caches: decoded tile shells and tile cores, a thirty-second of the budget
    // (64 MiB of the default 2 GiB). They fill on any scan of more than a few strips of tiles,
    // so their share is what the peak grows by from small scans to large ones: the 10M stitch
    // took 390 MB / 68.7 s with a sixteenth and four owner tiles, 248 MB / 96.6 s with a
    // thirty-second and two, 200 MB / 125.3 s with a sixty-fourth and two (BENCHMARKS.md,
    // session 18).
    let scfg = StitchConfig {
        grow,
        max_repair_waves: cfg.pipeline.max_repair_waves,
        cached_tiles,
        cache_bytes: match cfg.pipeline.stitch_cache_bytes {
            0 => cfg.pipeline.memory_budget_bytes / 32,
            n => n,
        },
        // The stitch's own additions grow with the scan (10M block: ~25 MB of them); 4 MiB (a
        // 512th of the default budget) in memory, the rest in the work directory. The 10M stitch
        // alone: 236 MB all in memory, 221 / 215 / 209 / 207 MB with 16 / 8 / 4 / 1 MiB, the same
        // time down to 4 MiB (~200 files written) and +35 % at 1 MiB (14,768), BENCHMARKS.md.
        added_bytes: match cfg.pipeline.stitch_added_bytes {
            0 => (cfg.pipeline.memory_budget_bytes / 512).max(4 << 20),
            n => n,
        },
        added_dir: dir.join("stitch_added"),
        failed: failed_ids,
        colors,
    };
    let ts = Instant::now();
    let state_of = |t: TileId| Some(state_file(dir, t));
    field.attach(dir)?;
    // The mesh streams into temporary files next to the output; the output appears only once
    // every window validated (or `allow_open`).
    let mut writer = mesh_writer(&m.output, &cfg, plan, colors.is_some())?;
    let (sstats, totals, report, failure) = stitch::stitch(plan, spill, field, &done, &load_result, &scfg, &state_of, &mut writer)?;
    push_stage(&mut stages, timed_stage("stitch", report.faces as u64, ts));
    crate::signal::check()?;
    if totals.core_cut > 0 {
        // The halo is sized for the median spacing; a much sparser part of the scan has
        // neighbourhoods wider than that, and the values there depend on the tiling.
        let need = plan.halo + totals.halo_short;
        let fraction = need / plan.tile_size();
        let fix = if fraction <= 1.0 {
            // Rounded up, so that the suggestion covers them.
            format!("tiling.halo_fraction = {:.3} covers them", (fraction * 1000.0).ceil() / 1000.0)
        } else {
            // Isolated points far from the rest: more than a tile's edge of halo.
            format!(
                "the halo needed, {need:.4}, is more than tiling.halo_fraction = 1 gives at this tile edge; \
                 with halo_fraction = 1, a --tile of at least {need:.4} gives that halo"
            )
        };
        tracing::warn!(
            values = totals.core_cut,
            halo = plan.halo,
            halo_needed = need,
            "owned values had neighbourhoods reaching past their tile's halo (the scan is sparse there); \
             the mesh there may depend on the tiling: {fix}"
        );
    }
    if let Some(f) = &failure {
        if !cfg.mesh.allow_open {
            return Err(MeshError::Invalid { summary: f.clone() }.into());
        }
        tracing::warn!("mesh fails validation, written anyway (allow_open): {f}");
    }
    progress.advance(1);
    let tw = Instant::now();
    writer.finish()?;
    write_sidecars(&m.output, &cfg, plan, m.crs.as_deref())?;
    push_stage(
        &mut stages,
        StageMetrics {
            stage: "write".into(),
            items: report.vertices as u64,
            bytes: std::fs::metadata(&m.output).map(|x| x.len()).unwrap_or(0),
            busy_secs: tw.elapsed().as_secs_f64(),
            ..Default::default()
        },
    );
    let summary = RunSummary {
        version: env!("CARGO_PKG_VERSION").into(),
        field: field.describe(),
        inputs: m.inputs.iter().map(|i| i.path.clone()).collect(),
        read: m.read,
        voxel_size: plan.h(),
        median_spacing: plan.spacing,
        tile_size: plan.tile_size(),
        halo: plan.halo,
        tiles: plan.tiles.len(),
        split_tiles: plan.splits.len(),
        finest_split: plan.split_scale,
        tiles_reused: reused,
        failed_tiles: failed_idx.clone(),
        spill_reused,
        tile_totals: totals,
        stitch: sstats,
        blocks_tiles,
        blocks_stitch: field.block_stats(),
        stages,
        vertices: report.vertices as u64,
        faces: report.faces as u64,
        secs: t0.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_vec_pretty(&summary).unwrap_or_default();
    io::atomic_write(&dir.join("summary.json"), &json)?;
    if failed_idx.is_empty() {
        // The spill is only needed again for failed tiles; a rerun re-reads the inputs.
        if cfg.pipeline.remove_work_dir {
            let _ = std::fs::remove_dir_all(dir);
        } else if !cfg.pipeline.keep_spill {
            let _ = std::fs::remove_file(spill_index_path(dir));
            let _ = std::fs::remove_file(spill_path(dir));
        }
    }
    Ok(summary)
}

/// What `--dry-run` prints: the plan, per tile and in total, with estimates.
pub fn describe_plan(m: &Manifest, field: &dyn TileField) -> String {
    let plan = &m.plan;
    let threads = threads_of(&m.config);
    let spp = field.core_secs_per_point();
    let mut s = format!(
        "plan: {} tiles, tile edge {:.6} (requested {}), voxel h {:.6} (median spacing {:.6}), halo {:.6}\n",
        m.tiles.len(),
        plan.tile_size(),
        m.config.tiling.tile_size,
        plan.h(),
        plan.spacing,
        plan.halo
    );
    s.push_str("index  tile                 core_points  state    est_secs  est_MB\n");
    let mut total_secs = 0.0;
    for t in &m.tiles {
        // The rates were measured per input point of whole runs (halos included).
        let secs = t.core_points as f64 * spp;
        total_secs += if t.state == TileState::Done { 0.0 } else { secs };
        s.push_str(&format!(
            "{:<6} {:<20} {:>11}  {:<8} {:>8.1}  {:>6}\n",
            t.index,
            format!("{:?}", t.id),
            t.core_points,
            format!("{:?}", t.state).to_lowercase(),
            secs,
            tile_bytes(plan, t.id, t.core_points) >> 20
        ));
    }
    let done = m.tiles.iter().filter(|t| t.state == TileState::Done).count();
    s.push_str(&format!(
        "total: {} points, {} tiles ({} done), estimated {:.0} s for the remaining tiles on {} threads, peak memory ~{} MB of {} MB budget\n",
        m.read.points_delivered,
        m.tiles.len(),
        done,
        total_secs / threads as f64,
        threads,
        tile_stage_bytes(plan, &m.config, threads) >> 20,
        m.config.pipeline.memory_budget_bytes >> 20
    ));
    s
}

/// Tile load → infer → tile files. A loader thread gathers points (bounded channel of two
/// tiles ahead), `workers` threads run tiles; results go straight to their files, so finishing
/// order does not matter. A tile that fails on its own (evaluation cap) is recorded and the
/// others go on; any other error stops the stage.
fn run_tiles(
    m: &Manifest,
    spill: &Spill,
    field: &dyn TileField,
    todo: &[usize],
    dir: &Path,
    workers: usize,
    progress: &Progress,
) -> Result<(StageMetrics, StageMetrics), Error> {
    let mut infer_m = StageMetrics { stage: "infer".into(), ..Default::default() };
    progress.phase("tiles", todo.len() as u64);
    if todo.is_empty() {
        return Ok((StageMetrics { stage: "tile_load".into(), ..Default::default() }, infer_m));
    }
    field.attach(dir)?;
    /// Ends the tile stage (on errors and panics too), or one tile's part in it.
    struct Stage<'a>(&'a dyn TileField, bool);
    impl Drop for Stage<'_> {
        fn drop(&mut self) {
            if self.1 { self.0.tile_stage(false) } else { self.0.tile_done() }
        }
    }
    field.tile_stage(true);
    let _stage = Stage(field, true);
    let plan = &m.plan;
    let (tx, rx) = bounded::<(usize, Gathered)>(2);
    let load_m = std::thread::scope(|s| -> Result<StageMetrics, Error> {
        let loader = s.spawn(move || -> Result<StageMetrics, Error> {
            let mut load_m = StageMetrics { stage: "tile_load".into(), ..Default::default() };
            for &i in todo {
                if crate::signal::pending().is_some() {
                    break;
                }
                let tt = Instant::now();
                let (lo, hi) = plan.gather_box(m.tiles[i].id);
                let g = spill.gather(lo, hi).map_err(|e| WriteError::Io { path: spill.path().to_path_buf(), source: e })?;
                load_m.busy_secs += tt.elapsed().as_secs_f64();
                load_m.items += 1;
                load_m.bytes += (g.positions.len() * 24) as u64;
                let tt = Instant::now();
                if tx.send((i, g)).is_err() {
                    break;
                }
                load_m.blocked_secs += tt.elapsed().as_secs_f64();
            }
            Ok(load_m)
        });
        let mut handles = Vec::new();
        for _ in 0..workers {
            let rx = rx.clone();
            handles.push(s.spawn(move || -> Result<StageMetrics, Error> {
                let mut wm = StageMetrics::default();
                loop {
                    let tw = Instant::now();
                    let Ok((i, g)) = rx.recv() else { break };
                    wm.blocked_secs += tw.elapsed().as_secs_f64();
                    crate::signal::check()?;
                    let tb = Instant::now();
                    // Dropped after the result: the tile holds back other workers' encodes
                    // until then.
                    let _tile = Stage(field, false);
                    let (_, r) = run_tile(m, &m.tiles[i], g, field, dir)?;
                    tracing::debug!(
                        index = i,
                        tile = ?m.tiles[i].id,
                        points = r.stats.points_seen,
                        secs = r.stats.secs,
                        peak_rss_mb = peak_rss_bytes() >> 20,
                        "tile done"
                    );
                    wm.busy_secs += tb.elapsed().as_secs_f64();
                    wm.items += 1;
                    wm.bytes += (r.values.len() * 28) as u64;
                    progress.advance(1);
                }
                Ok(wm)
            }));
        }
        drop(rx);
        let mut first_err = None;
        for h in handles {
            match h.join() {
                Ok(Ok(wm)) => {
                    infer_m.items += wm.items;
                    infer_m.bytes += wm.bytes;
                    infer_m.busy_secs += wm.busy_secs;
                    infer_m.blocked_secs += wm.blocked_secs;
                }
                Ok(Err(e)) => first_err = first_err.or(Some(e)),
                Err(_) => first_err = first_err.or(Some(MeshError::Occupancy("tile worker panicked".into()).into())),
            }
        }
        let load_m = match loader.join() {
            Ok(Ok(lm)) => lm,
            Ok(Err(e)) => return Err(first_err.unwrap_or(e)),
            Err(_) => return Err(first_err.unwrap_or_else(|| MeshError::Occupancy("tile loader panicked".into()).into())),
        };
        first_err.map_or(Ok(load_m), Err)
    })?;
    Ok((load_m, infer_m))
}

/// A sidecar next to the output: `scan.ply` → `scan.prj`, `scan.offset.json`.
pub fn sidecar(output: &Path, ext: &str) -> PathBuf {
    output.with_extension(ext)
}

/// The streaming writer of the output mesh: double world coordinates, or float minus the
/// lattice origin (recorded in a PLY comment and `OUTPUT.offset.json`).
fn mesh_writer(output: &Path, cfg: &Config, plan: &Plan, colors: bool) -> Result<io::ply_writer::PlyMeshWriter, Error> {
    let offset = if cfg.output.double_coordinates { [0.0; 3] } else { plan.lattice.origin };
    let opts = PlyWriteOptions { double_coordinates: cfg.output.double_coordinates, offset, colors, ..Default::default() };
    Ok(io::ply_writer::PlyMeshWriter::create(output, opts)?)
}

/// `OUTPUT.offset.json` (float coordinates) and the input's CRS as `OUTPUT.prj`.
fn write_sidecars(output: &Path, cfg: &Config, plan: &Plan, crs: Option<&str>) -> Result<(), Error> {
    if !cfg.output.double_coordinates {
        let json = serde_json::json!({ "offset": plan.lattice.origin, "note": "world = vertex + offset" });
        io::atomic_write(&sidecar(output, "offset.json"), json.to_string().as_bytes())?;
    }
    if let Some(wkt) = crs {
        io::atomic_write(&sidecar(output, "prj"), wkt.as_bytes())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sweep_removes_dead_runs_temporaries_in_block_folders_only() {
        // An encoder round file of a killed run (a pid above Linux's `pid_max` ceiling, 2²²),
        // one of this live process, and a finished block file.
        let dir = tempfile::tempdir().unwrap();
        let blocks = dir.path().join("blocks_0123456789abcdef");
        std::fs::create_dir_all(&blocks).unwrap();
        let dead = blocks.join(".encode-round-Ab12Cd.4194999.tmp");
        let live = blocks.join(format!(".encode-round-Ef34Gh.{}.tmp", std::process::id()));
        let done = blocks.join("block_0_0_0_00000000000000aa.rows");
        for f in [&dead, &live, &done] {
            std::fs::write(f, b"x").unwrap();
        }
        sweep_all(dir.path(), &dir.path().join("out.ply"));
        assert!(!dead.exists(), "a killed run's round file is removed");
        assert!(live.exists(), "a running process's file is kept");
        assert!(done.exists(), "block files are kept");
    }
}
