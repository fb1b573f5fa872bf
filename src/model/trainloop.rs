//! `ppsurf-stream train`: generated samples, AdamW with the reference's step schedule,
//! checkpoints that resume bit-for-bit, validation on the abc_minimal train split, progress.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::tensor::Bytes;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::batch::Sample;
use super::knn::mix_seed;
use super::net::NetConfig;
use super::train::Trainer;
use super::weights::{self, WeightsHeader};
use crate::config::TrainConfig;
use crate::error::{ConfigError, Error, ModelError};
use crate::synth::{Variation, generate_with, scanner::ScanConfig};

/// Progress stored with each checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Progress {
    /// Steps done.
    pub step: u64,
    /// CPU seconds (wall × threads is not tracked; wall seconds of training so far).
    pub train_secs: f64,
    /// The config the run started with (a changed config does not silently resume).
    pub config: TrainConfig,
}

/// One line of the training log.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LogLine {
    /// Step index.
    pub step: u64,
    /// Loss.
    pub loss: f32,
    /// Batch accuracy.
    pub accuracy: f32,
    /// Learning rate.
    pub lr: f64,
    /// Wall seconds of training so far.
    pub secs: f64,
    /// Validation accuracy on the abc train split, when measured at this step.
    pub val_accuracy: Option<f32>,
}

/// Learning rate at `step` of `steps`: ×0.1 at 50 % and at 83 %.
pub fn lr_at(base: f64, step: u64, steps: u64) -> f64 {
    let f = step as f64 / steps.max(1) as f64;
    if f >= 0.83 {
        base * 0.01
    } else if f >= 0.5 {
        base * 0.1
    } else {
        base
    }
}

fn io_err(p: &Path, e: impl std::fmt::Display) -> Error {
    Error::Model(ModelError::Other(format!("{}: {e}", p.display())))
}

/// The 7 abc_minimal train-split shapes with their GT queries (never trained on).
pub fn load_validation(dir: &Path) -> Result<Vec<Sample>, Error> {
    let names = std::fs::read_to_string(dir.join("trainset.txt")).map_err(|e| io_err(&dir.join("trainset.txt"), e))?;
    let mut out = Vec::new();
    for name in names.lines().map(str::trim).filter(|l| !l.is_empty()) {
        let (_, pts, _) = crate::io::read_all(&dir.join(format!("04_pts_vis/{name}.xyz.ply")), &crate::io::ReadOptions::default())?;
        let (q, _) = crate::io::npy::read_npy_f32(&dir.join(format!("05_query_pts/{name}.ply.npy")))?;
        let (d, _) = crate::io::npy::read_npy_f32(&dir.join(format!("05_query_dist/{name}.ply.npy")))?;
        out.push(Sample {
            points: pts.positions.iter().map(|p| p.map(|c| c as f32)).collect(),
            queries: q.chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
            labels: d.iter().map(|&v| u8::from(v > 0.0)).collect(),
        });
    }
    Ok(out)
}

struct Paths {
    progress: PathBuf,
    log: PathBuf,
}

fn paths(dir: &Path) -> Paths {
    Paths { progress: dir.join("progress.json"), log: dir.join("log.jsonl") }
}

/// Weights and optimiser files of the checkpoint at `step`. They carry the step in their names
/// and `progress.json`, written last and atomically, names the step: a kill in the middle of a
/// checkpoint leaves the previous one intact. (`model.ppsw` / `optim.bpk.zst` without a step
/// are read for checkpoints made before this layout.)
fn step_files(dir: &Path, step: u64) -> (PathBuf, PathBuf) {
    let (m, o) = (dir.join(format!("model-{step:07}.ppsw")), dir.join(format!("optim-{step:07}.bpk.zst")));
    if !m.exists() && dir.join("model.ppsw").exists() && !o.exists() {
        return (dir.join("model.ppsw"), dir.join("optim.bpk.zst"));
    }
    (m, o)
}

fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    Ok(crate::io::atomic_write(path, bytes)?)
}

fn checkpoint(t: &Trainer, cfg: &TrainConfig, dir: &Path, step: u64, secs: f64) -> Result<(), Error> {
    let p = paths(dir);
    let (model_path, optim_path) = (dir.join(format!("model-{step:07}.ppsw")), dir.join(format!("optim-{step:07}.bpk.zst")));
    // Merge pending running-statistics updates into the shared state first, so the saved
    // record equals what the next step would read.
    let _ = t.model.valid();
    let header = WeightsHeader {
        format_version: 0,
        profile: cfg.profile.clone(),
        net: t.cfg.clone(),
        parameters: 0,
        note: format!("checkpoint at step {step}"),
    };
    weights::save(&model_path, &t.model, header)?;
    let optim = t.optim.into_bytes().map_err(|e| io_err(&optim_path, e))?;
    atomic_write(&optim_path, &zstd::encode_all(&optim[..], 3).map_err(|e| io_err(&optim_path, e))?)?;
    let prog = Progress { step, train_secs: secs, config: cfg.clone() };
    atomic_write(&p.progress, serde_json::to_string_pretty(&prog).unwrap_or_default().as_bytes())?;
    // Older checkpoints are now superseded.
    let keep = [model_path.file_name().map(|n| n.to_os_string()), optim_path.file_name().map(|n| n.to_os_string())];
    for e in std::fs::read_dir(dir).map_err(|e| io_err(dir, e))?.flatten() {
        let name = e.file_name();
        let s = name.to_string_lossy();
        let stale = (s.starts_with("model") && s.ends_with(".ppsw")) || (s.starts_with("optim") && s.ends_with(".bpk.zst"));
        if stale && !keep.iter().any(|k| k.as_deref() == Some(name.as_os_str())) {
            let _ = std::fs::remove_file(e.path());
        }
    }
    Ok(())
}

/// Runs (or resumes) training; returns the final log line.
pub fn run(cfg: &TrainConfig, max_steps_this_run: Option<u64>) -> Result<Option<LogLine>, Error> {
    let net = NetConfig::by_name(&cfg.profile).ok_or_else(|| ConfigError::Invalid {
        key: "train.profile".into(),
        value: cfg.profile.clone(),
        reason: "unknown profile (cpu, paper)".into(),
    })?;
    let dir = PathBuf::from(&cfg.checkpoint_dir);
    std::fs::create_dir_all(&dir).map_err(|e| io_err(&dir, e))?;
    let p = paths(&dir);
    let mut trainer = Trainer::new(net.clone(), cfg.seed);
    let mut start = 0u64;
    let mut secs0 = 0.0;
    if p.progress.exists() {
        let prog: Progress = serde_json::from_str(&std::fs::read_to_string(&p.progress).map_err(|e| io_err(&p.progress, e))?)
            .map_err(|e| io_err(&p.progress, e))?;
        if prog.config != *cfg {
            return Err(ConfigError::Invalid {
                key: "train".into(),
                value: dir.display().to_string(),
                reason: "the checkpoint was made with a different [train] config; use a new checkpoint_dir".into(),
            }
            .into());
        }
        let (model_path, optim_path) = step_files(&dir, prog.step);
        let (model, _) = weights::load(&model_path, Some(&net), &trainer.device)?;
        trainer.model = model;
        let raw =
            zstd::decode_all(&std::fs::read(&optim_path).map_err(|e| io_err(&optim_path, e))?[..]).map_err(|e| io_err(&optim_path, e))?;
        trainer.optim = super::train::adamw().from_bytes(Bytes::from_bytes_vec(raw)).map_err(|e| io_err(&optim_path, e))?;
        start = prog.step;
        secs0 = prog.train_secs;
        tracing::info!(step = start, "resumed from checkpoint {}", dir.display());
        // Drop log lines past the checkpoint (they will be redone identically).
        if let Ok(text) = std::fs::read_to_string(&p.log) {
            let kept: String = text
                .lines()
                .filter(|l| serde_json::from_str::<LogLine>(l).is_ok_and(|x| x.step < start))
                .map(|l| format!("{l}\n"))
                .collect();
            atomic_write(&p.log, kept.as_bytes())?;
        }
    }
    if start == 0 && !cfg.init_from.is_empty() {
        let path = Path::new(&cfg.init_from);
        let (model, _) = weights::load(path, Some(&net), &trainer.device)?;
        trainer.model = model;
        tracing::info!("starting from the weights of {}", path.display());
    }
    let val_dir =
        if cfg.validation_dir.is_empty() { PathBuf::from("../shared/data/abc_minimal") } else { PathBuf::from(&cfg.validation_dir) };
    let validation =
        if cfg.validate_every_steps > 0 && val_dir.join("trainset.txt").exists() { load_validation(&val_dir)? } else { Vec::new() };
    let scan = ScanConfig { scans: (5, cfg.scans_max.max(5)), ..ScanConfig::default() };
    let variation = Variation::of_run(cfg);
    let t0 = Instant::now();
    let mut last_ckpt = Instant::now();
    let mut last = None;
    let end = max_steps_this_run.map_or(cfg.steps, |m| (start + m).min(cfg.steps));
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(&p.log).map_err(|e| io_err(&p.log, e))?;
    for step in start..end {
        let ids: Vec<u64> = (0..cfg.batch_shapes as u64).map(|i| step * cfg.batch_shapes as u64 + i).collect();
        let samples: Vec<Sample> =
            ids.par_iter().map(|&i| generate_with(cfg.seed, i, &scan, cfg.queries_per_shape, variation).sample).collect();
        let seeds: Vec<u64> = ids.iter().map(|&i| mix_seed(cfg.seed ^ 0x5eed, i)).collect();
        // Dropout draws from burn's generator: reseed per step so a resumed run repeats it.
        trainer.device.seed(mix_seed(cfg.seed, step));
        let lr = lr_at(cfg.learning_rate, step, cfg.steps);
        let st = trainer.step(&samples, &seeds, lr);
        let secs = secs0 + t0.elapsed().as_secs_f64();
        let mut line = LogLine { step, loss: st.loss, accuracy: st.accuracy, lr, secs, val_accuracy: None };
        let done = step + 1;
        if !validation.is_empty() && (done % cfg.validate_every_steps == 0 || done == cfg.steps) {
            let vseeds: Vec<u64> = (0..validation.len() as u64).collect();
            let acc: f32 = validation.iter().zip(&vseeds).map(|(s, &sd)| trainer.evaluate(std::slice::from_ref(s), &[sd])).sum::<f32>()
                / validation.len() as f32;
            line.val_accuracy = Some(acc);
            tracing::info!(step = done, val_accuracy = acc, "validation on the abc_minimal train split");
        }
        {
            use std::io::Write;
            let _ = writeln!(log, "{}", serde_json::to_string(&line).unwrap_or_default());
        }
        if done % 10 == 0 || done == end {
            let rate = (done - start) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
            let eta = (cfg.steps - done) as f64 / rate.max(1e-9);
            tracing::info!(
                step = done,
                of = cfg.steps,
                loss = st.loss,
                accuracy = st.accuracy,
                lr,
                steps_per_sec = rate,
                eta_secs = eta as u64,
                "training"
            );
        }
        if last_ckpt.elapsed().as_secs() >= cfg.checkpoint_every_secs || done == end {
            checkpoint(&trainer, cfg, &dir, done, secs)?;
            last_ckpt = Instant::now();
        }
        last = Some(line);
    }
    if end == cfg.steps && start < end || (start == cfg.steps && !Path::new(&cfg.output).exists()) {
        let _ = trainer.model.valid();
        if let Some(parent) = Path::new(&cfg.output).parent() {
            std::fs::create_dir_all(parent).map_err(|e| io_err(parent, e))?;
        }
        let note = format!(
            "trained by `ppsurf-stream train`: {} steps x {} generated shapes x {} queries, seed {}",
            cfg.steps, cfg.batch_shapes, cfg.queries_per_shape, cfg.seed
        );
        weights::save(
            Path::new(&cfg.output),
            &trainer.model,
            WeightsHeader { format_version: 0, profile: cfg.profile.clone(), net, parameters: 0, note },
        )?;
        tracing::info!("wrote {}", cfg.output);
    }
    Ok(last)
}
