//! The main job: `source → bin → plan → tile load → infer → stitch → write` over bounded
//! crossbeam channels (DESIGN.md §2). Tiles are independent: each owns its lattice points and
//! writes one self-contained file into the work directory; the stitch merges them on the global
//! lattice, so the mesh does not depend on the tiling, the thread count or the finishing order.

pub mod field;
pub mod lock;
pub mod plan;
pub mod spill;
pub mod stitch;
pub mod tile;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crossbeam_channel::bounded;
use serde::Serialize;

use crate::config::Config;
use crate::error::{ConfigError, Error, MeshError, ReadError, WriteError};
use crate::io::{self, PointBatch, ReadOptions, ReadStats, ply_writer::PlyWriteOptions};
use crate::mesh::TriMesh;
use crate::mesh::grow::GrowConfig;
use field::TileField;
use plan::{Plan, PlanParams, TileId};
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
    /// Tiles run.
    pub tiles: usize,
    /// Tiles reused from an earlier run.
    pub tiles_reused: usize,
    /// Sum of the tiles' counters.
    pub tile_totals: TileStats,
    /// Stitch counters.
    pub stitch: StitchStats,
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

/// The tile's field state (encoded latents): reloading a tile for stitch repairs reads it
/// instead of running the encoder again. Lives with the tile files, so it is invalidated with
/// them.
fn state_file(dir: &Path, t: TileId) -> PathBuf {
    dir.join("tiles").join(format!("state_{}_{}_{}.zst", t[0], t[1], t[2]))
}

/// Fewest points a run reconstructs from.
const MIN_POINTS: u64 = 10;

/// Points per read batch.
const READ_BATCH: usize = 1 << 18;

fn add_stats(a: &mut ReadStats, b: &ReadStats) {
    a.records_read += b.records_read;
    a.points_delivered += b.points_delivered;
    a.dropped_nonfinite += b.dropped_nonfinite;
    a.dropped_class += b.dropped_class;
    a.dropped_withheld += b.dropped_withheld;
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
    // A tenth of the budget buffers points before they are compressed into the spill.
    let buffer = (cfg.pipeline.memory_budget_bytes / 10) as usize;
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
    stages.push(read_m);
    stages.push(bin_m);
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
    for k in spill.cells() {
        g.positions.clear();
        g.rgb.clear();
        spill.read_cell(k, &mut g).map_err(|e| WriteError::Io { path: spill.path().to_path_buf(), source: e })?;
        for p in &g.positions {
            let c = plan.lattice.cell_of(*p);
            *counts.entry(plan.owner(c)).or_default() += 1;
            let lo = plan.owner(c.map(|v| v - d));
            let hi = plan.owner(c.map(|v| v + d + 1));
            if last == Some((lo, hi)) {
                continue;
            }
            last = Some((lo, hi));
            for x in lo[0]..=hi[0] {
                for y in lo[1]..=hi[1] {
                    for z in lo[2]..=hi[2] {
                        counts.entry([x, y, z]).or_default();
                    }
                }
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

/// Refuses a budget too small for the largest tile (exit 64) before any tile runs: tiles are
/// not split yet, so a smaller budget cannot be honoured.
fn check_budget(plan: &Plan, cfg: &Config, workers: usize) -> Result<(), Error> {
    let max_core = plan.tile_points.iter().copied().max().unwrap_or(0);
    let grow = (1.0 + 2.0 * plan.halo / plan.tile_size()).powi(3);
    let per_tile = (max_core as f64 * grow) as u64 * TILE_BYTES_PER_POINT;
    let need = per_tile * (workers as u64 + 2) + cfg.pipeline.memory_budget_bytes / 10;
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

/// Runs the whole job; returns the summary (also written to the work directory).
pub fn run(ri: &RunInputs<'_>, cfg: &Config) -> Result<RunSummary, Error> {
    let t0 = Instant::now();
    let threads =
        if cfg.pipeline.threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { cfg.pipeline.threads as usize };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| ConfigError::Invalid {
        key: "pipeline.threads".into(),
        value: threads.to_string(),
        reason: e.to_string(),
    })?;
    pool.install(|| run_in_pool(ri, cfg, threads, t0))
}

fn run_in_pool(ri: &RunInputs<'_>, cfg: &Config, threads: usize, t0: Instant) -> Result<RunSummary, Error> {
    let dir = work_dir(cfg, ri.output);
    std::fs::create_dir_all(dir.join("tiles")).map_err(|e| WriteError::Create { path: dir.clone(), source: e })?;
    let _lock = lock::WorkLock::acquire(&dir)?;
    let mut stages = Vec::new();
    // Fine cells of half a tile: a tile's gather reads a few of them.
    let fine = (cfg.tiling.tile_size / 2.0).max(1e-9);
    let (spill, read, crs) = bin(ri.inputs, cfg, &dir.join("points.spill"), fine, &mut stages)?;
    if spill.points < MIN_POINTS {
        return Err(ReadError::BadData {
            path: ri.inputs[0].clone(),
            what: format!("only {} usable points after filtering; a surface needs at least {MIN_POINTS}", spill.points),
        }
        .into());
    }
    let sp = spacing(&spill)?;
    let params = PlanParams {
        tile_size: cfg.tiling.tile_size,
        voxel_size: cfg.tiling.voxel_size,
        voxel_spacing_ratio: cfg.tiling.voxel_spacing_ratio,
        max_distance_voxels: cfg.tiling.max_distance_voxels,
        halo_fraction: cfg.tiling.halo_fraction,
        margin_voxels: cfg.tiling.margin_voxels,
        seed_dilation_cells: cfg.tiling.seed_dilation_cells,
        max_neighbours: ri.max_neighbours,
    };
    let mut plan = Plan::new(spill.bounds, sp, &params);
    assign_tiles(&mut plan, &spill)?;
    check_budget(&plan, cfg, threads)?;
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
    let gcfg = GrowConfig {
        refine_iterations: cfg.mesh.refine_iterations,
        min_component_faces: cfg.mesh.min_component_faces,
        batch_queries: cfg.mesh.batch_queries as usize,
        max_evaluations: 200_000_000,
        domain: None,
    };
    // Tiles of an earlier run with the same plan and field are reused.
    // Inputs by size and modification time (a changed file invalidates every tile).
    let inputs_id: Vec<String> = ri
        .inputs
        .iter()
        .map(|p| {
            let m = std::fs::metadata(p).ok();
            let mtime = m.as_ref().and_then(|m| m.modified().ok()).and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
            format!("{}:{}:{:?}", p.display(), m.map_or(0, |m| m.len()), mtime)
        })
        .collect();
    let key = format!(
        "{}|{}|{}|{:?}|{:?}",
        env!("CARGO_PKG_VERSION"),
        ri.field.describe(),
        serde_json::to_string(&plan).unwrap_or_default(),
        gcfg,
        inputs_id
    );
    let key_hash = format!("{:016x}", fnv64(key.as_bytes()));
    let key_path = dir.join("tiles").join("KEY");
    if std::fs::read_to_string(&key_path).ok().as_deref() != Some(key_hash.as_str()) {
        let _ = std::fs::remove_dir_all(dir.join("tiles"));
        std::fs::create_dir_all(dir.join("tiles")).map_err(|e| WriteError::Create { path: dir.clone(), source: e })?;
        io::atomic_write(&key_path, key_hash.as_bytes())?;
    }
    let todo: Vec<TileId> = plan
        .tiles
        .iter()
        .copied()
        .filter(|t| std::fs::read(tile_file(&dir, *t)).ok().and_then(|b| TileResult::from_bytes(&b)).is_none())
        .collect();
    let reused = plan.tiles.len() - todo.len();
    let workers = threads.max(1);
    let (tile_m, infer_m) = run_tiles(&plan, &spill, ri.field, &todo, &gcfg, &dir, workers)?;
    stages.push(tile_m);
    stages.push(infer_m);
    crate::signal::check()?;
    // Stitch: tile files in sorted order.
    let mut totals = TileStats::default();
    let mut results = Vec::with_capacity(plan.tiles.len());
    for t in &plan.tiles {
        let p = tile_file(&dir, *t);
        let bytes = std::fs::read(&p).map_err(|e| WriteError::Io { path: p.clone(), source: e })?;
        let r = TileResult::from_bytes(&bytes).ok_or_else(|| MeshError::Occupancy(format!("corrupt tile file {}", p.display())))?;
        totals.points_seen += r.stats.points_seen;
        totals.points_used += r.stats.points_used;
        totals.lattice_evaluations += r.stats.lattice_evaluations;
        totals.margin_evaluations += r.stats.margin_evaluations;
        totals.capped += r.stats.capped;
        totals.refine_evaluations += r.stats.refine_evaluations;
        totals.cells += r.stats.cells;
        totals.secs += r.stats.secs;
        results.push(r);
    }
    // Owner tiles reloaded for repairs stay cached within a quarter of the budget (a loaded
    // tile costs roughly 600 bytes per point it sees: points, k-d trees, latents).
    let per_tile = results.iter().map(|r| r.stats.points_used).max().unwrap_or(1).max(1) * 600;
    let cached_tiles = ((cfg.pipeline.memory_budget_bytes / 4) / per_tile).clamp(2, 256) as usize;
    let scfg = StitchConfig { grow: gcfg.clone(), max_repair_waves: cfg.pipeline.max_repair_waves, cached_tiles };
    let ts = Instant::now();
    let state_of = |t: TileId| Some(state_file(&dir, t));
    let (mesh, sstats) = stitch::stitch(&plan, &spill, ri.field, results, &scfg, &state_of)?;
    stages.push(StageMetrics {
        stage: "stitch".into(),
        items: mesh.triangles.len() as u64,
        busy_secs: ts.elapsed().as_secs_f64(),
        ..Default::default()
    });
    let tv = Instant::now();
    let report = crate::mesh::validate::validate(&mesh);
    stages.push(StageMetrics {
        stage: "validate".into(),
        items: mesh.triangles.len() as u64,
        busy_secs: tv.elapsed().as_secs_f64(),
        ..Default::default()
    });
    if !report.is_valid() {
        if !cfg.mesh.allow_open {
            return Err(MeshError::Invalid { summary: report.failures() }.into());
        }
        tracing::warn!("mesh fails validation, written anyway (allow_open): {}", report.failures());
    }
    crate::signal::check()?;
    let tw = Instant::now();
    write_mesh(&mesh, ri.output, cfg, &plan, crs.as_deref())?;
    stages.push(StageMetrics {
        stage: "write".into(),
        items: mesh.positions.len() as u64,
        bytes: std::fs::metadata(ri.output).map(|m| m.len()).unwrap_or(0),
        busy_secs: tw.elapsed().as_secs_f64(),
        ..Default::default()
    });
    let summary = RunSummary {
        version: env!("CARGO_PKG_VERSION").into(),
        field: ri.field.describe(),
        inputs: ri.inputs.to_vec(),
        read,
        voxel_size: plan.h(),
        median_spacing: plan.spacing,
        tile_size: plan.tile_size(),
        halo: plan.halo,
        tiles: plan.tiles.len(),
        tiles_reused: reused,
        tile_totals: totals,
        stitch: sstats,
        stages,
        vertices: mesh.positions.len() as u64,
        faces: mesh.triangles.len() as u64,
        secs: t0.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_vec_pretty(&summary).unwrap_or_default();
    io::atomic_write(&dir.join("summary.json"), &json)?;
    drop(spill);
    if cfg.pipeline.remove_work_dir {
        let _ = std::fs::remove_dir_all(&dir);
    } else {
        let _ = std::fs::remove_file(dir.join("points.spill"));
    }
    Ok(summary)
}

/// Tile load → infer → tile files. A loader thread gathers points (bounded channel of two
/// tiles ahead), `workers` threads run tiles; results go straight to their files, so finishing
/// order does not matter.
fn run_tiles(
    plan: &Plan,
    spill: &Spill,
    field: &dyn TileField,
    todo: &[TileId],
    gcfg: &GrowConfig,
    dir: &Path,
    workers: usize,
) -> Result<(StageMetrics, StageMetrics), Error> {
    let mut infer_m = StageMetrics { stage: "infer".into(), ..Default::default() };
    if todo.is_empty() {
        return Ok((StageMetrics { stage: "tile_load".into(), ..Default::default() }, infer_m));
    }
    let (tx, rx) = bounded::<(TileId, Gathered)>(2);
    let total = todo.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let t_start = Instant::now();
    let last_log = std::sync::Mutex::new(Instant::now());
    let load_m = std::thread::scope(|s| -> Result<StageMetrics, Error> {
        let loader = s.spawn(move || -> Result<StageMetrics, Error> {
            let mut load_m = StageMetrics { stage: "tile_load".into(), ..Default::default() };
            for &t in todo {
                if crate::signal::pending().is_some() {
                    break;
                }
                let tt = Instant::now();
                let (lo, hi) = plan.gather_box(t);
                let g = spill.gather(lo, hi).map_err(|e| WriteError::Io { path: spill.path().to_path_buf(), source: e })?;
                load_m.busy_secs += tt.elapsed().as_secs_f64();
                load_m.items += 1;
                load_m.bytes += (g.positions.len() * 24) as u64;
                let tt = Instant::now();
                if tx.send((t, g)).is_err() {
                    break;
                }
                load_m.blocked_secs += tt.elapsed().as_secs_f64();
            }
            Ok(load_m)
        });
        let mut handles = Vec::new();
        for _ in 0..workers {
            let rx = rx.clone();
            let (done, last_log) = (&done, &last_log);
            handles.push(s.spawn(move || -> Result<StageMetrics, Error> {
                let mut m = StageMetrics::default();
                loop {
                    let tw = Instant::now();
                    let Ok((t, g)) = rx.recv() else { break };
                    m.blocked_secs += tw.elapsed().as_secs_f64();
                    crate::signal::check()?;
                    let tb = Instant::now();
                    let r = tile::run_gathered(plan, field, t, g, gcfg, Some(&state_file(dir, t)))?;
                    r.write(&tile_file(dir, t))?;
                    m.busy_secs += tb.elapsed().as_secs_f64();
                    m.items += 1;
                    m.bytes += (r.values.len() * 28) as u64;
                    let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                    let mut ll = last_log.lock().unwrap_or_else(|e| e.into_inner());
                    if ll.elapsed() > Duration::from_secs(5) || n == total {
                        *ll = Instant::now();
                        let el = t_start.elapsed().as_secs_f64();
                        let eta = el / n as f64 * (total - n) as f64;
                        tracing::info!(done = n, of = total, elapsed_secs = el.round(), eta_secs = eta.round(), "tiles");
                    }
                }
                Ok(m)
            }));
        }
        drop(rx);
        let mut first_err = None;
        for h in handles {
            match h.join() {
                Ok(Ok(m)) => {
                    infer_m.items += m.items;
                    infer_m.bytes += m.bytes;
                    infer_m.busy_secs += m.busy_secs;
                    infer_m.blocked_secs += m.blocked_secs;
                }
                Ok(Err(e)) => first_err = first_err.or(Some(e)),
                Err(_) => first_err = first_err.or(Some(MeshError::Occupancy("tile worker panicked".into()).into())),
            }
        }
        let load_m = match loader.join() {
            Ok(Ok(m)) => m,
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

/// Writes the mesh (double world coordinates, or float minus an offset recorded in a PLY
/// comment and `OUTPUT.offset.json`) and the input's CRS as `OUTPUT.prj`.
fn write_mesh(mesh: &TriMesh, output: &Path, cfg: &Config, plan: &Plan, crs: Option<&str>) -> Result<(), Error> {
    let offset = if cfg.output.double_coordinates { [0.0; 3] } else { plan.lattice.origin };
    let opts = PlyWriteOptions { double_coordinates: cfg.output.double_coordinates, offset, ..Default::default() };
    if !cfg.output.double_coordinates {
        let json = serde_json::json!({ "offset": offset, "note": "world = vertex + offset" });
        io::atomic_write(&sidecar(output, "offset.json"), json.to_string().as_bytes())?;
    }
    if let Some(wkt) = crs {
        io::atomic_write(&sidecar(output, "prj"), wkt.as_bytes())?;
    }
    mesh.write_ply(output, opts)?;
    Ok(())
}
