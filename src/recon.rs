//! `recon`: one object, no tiling, normalised as the reference does (bounding-box centre,
//! largest side × 1.05). The field is the mean over `model.rotations` rotated encodings
//! ([`crate::model::engine::Ensemble`]; one by default), overruled where the scan's free space
//! is plain (`mesh.carve_escape`, `mesh.fill_enclosed`, [`crate::mesh::visibility`]); region
//! growing runs on a lattice of `resolution` cells per side over its Gaussian low-pass
//! (`mesh.smooth_sigma`, [`crate::mesh::smooth`]); the holes the field nearly closes are closed
//! by membranes (`mesh.tunnel_logit`, [`crate::mesh::topology`]), the components no input point
//! supports removed (`mesh.unsupported_radii`, [`crate::mesh::support`]) and so are voids
//! (`mesh.remove_voids`); output in input coordinates. This is the path compared with the
//! paper's tables.

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::config::Config;
use crate::error::{Error, ExitCode, MeshError, ModelError, Result};
use crate::io::{self, ReadOptions, ply_writer::PlyWriteOptions};
use crate::mesh::grow::{GrowConfig, reconstruct};
use crate::mesh::support::remove_unsupported;
use crate::mesh::visibility::{Visibility, remove_voids};
use crate::mesh::{Lattice, Occupancy, validate::validate};
use crate::model::engine::Ensemble;
use crate::model::weights;

/// A shipped weights file `name` (under `models/`): next to the executable's crate, or beside
/// the executable.
fn shipped(name: &str) -> Option<PathBuf> {
    let mut c = vec![Path::new(env!("CARGO_MANIFEST_DIR")).join("models").join(name)];
    if let Some(d) = std::env::current_exe().ok().as_deref().and_then(Path::parent) {
        c.push(d.join("models").join(name));
    }
    c.into_iter().find(|p| p.exists())
}

/// The shipped model of tiled runs: `models/default.ppsw`.
pub fn default_weights() -> Option<PathBuf> {
    shipped("default.ppsw")
}

/// The shipped model of `recon`: `models/recon.ppsw`, else the tiled runs' model. Two models
/// because each path is best served by a different one (measured, BENCHMARKS.md session 40):
/// the single-object fine-tune reproduces four of the five genus checks against the tiled
/// model's two, but leaves 560 components / genus 2,118 on the 1M block against 146 / 626.
pub fn default_recon_weights() -> Option<PathBuf> {
    shipped("recon.ppsw").or_else(default_weights)
}

/// The weights a config selects for tiled runs.
pub fn weights_path(cfg: &Config) -> Result<PathBuf> {
    chosen(cfg, default_weights())
}

/// The weights a config selects for `recon`.
pub fn recon_weights_path(cfg: &Config) -> Result<PathBuf> {
    chosen(cfg, default_recon_weights())
}

fn chosen(cfg: &Config, shipped: Option<PathBuf>) -> Result<PathBuf> {
    if !cfg.model.weights.is_empty() {
        return Ok(PathBuf::from(&cfg.model.weights));
    }
    shipped.ok_or_else(|| {
        Error::Model(ModelError::Other("no shipped model (models/default.ppsw) in this build yet; pass --weights FILE".into()))
    })
}

struct EngineField<'a> {
    engine: &'a mut Ensemble,
    batch: usize,
    buf: Vec<[f32; 3]>,
    carve: Option<&'a Visibility>,
    fill: bool,
    carved: u64,
    filled: u64,
}

impl Occupancy for EngineField<'_> {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> std::result::Result<(), MeshError> {
        self.buf.clear();
        self.buf.extend(points.iter().map(|p| p.map(|c| c as f32)));
        self.engine.occupancy(&self.buf, out, self.batch);
        if let Some(v) = self.carve {
            let (c, f) = v.carve(points, out, self.fill);
            self.carved += c;
            self.filled += f;
        }
        Ok(())
    }
}

/// The reference's frame of one object: points relative to the bounding box's centre, divided
/// by its largest side × 1.05. Returns the points in that frame, the centre and the scale.
pub fn normalise(points: &[[f64; 3]]) -> (Vec<[f32; 3]>, [f64; 3], f64) {
    let (lo, hi) = crate::mesh::bounds(points);
    let centre = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
    let scale = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max).max(1e-12) * 1.05;
    (points.iter().map(|p| [0, 1, 2].map(|a| ((p[a] - centre[a]) / scale) as f32)).collect(), centre, scale)
}

/// Runs `recon`.
pub fn run(input: &Path, output: &Path, cfg: &Config) -> Result<ExitCode> {
    let t0 = Instant::now();
    let opts = ReadOptions {
        classes_dropped: cfg.input.classes_dropped.clone(),
        allow_truncated: cfg.input.allow_truncated,
        keep_all_records: false,
    };
    let (_, batch, stats) = io::read_all(input, &opts)?;
    if batch.len() < 10 {
        return Err(io::read_all(input, &opts).err().map(Error::from).unwrap_or_else(|| {
            Error::Read(crate::error::ReadError::BadData {
                path: input.to_path_buf(),
                what: format!("only {} usable points (need at least 10)", batch.len()),
            })
        }));
    }
    let (model_pts, centre, scale) = normalise(&batch.positions);
    let wpath = recon_weights_path(cfg)?;
    let (model, header) = weights::load(&wpath, None, &burn::tensor::Device::flex())?;
    let dropped = stats.dropped_class + stats.dropped_withheld + stats.dropped_nonfinite;
    let rotations = cfg.model.rotations as usize;
    tracing::info!(points = model_pts.len(), dropped, rotations, weights = %wpath.display(), profile = %header.profile, "encoding");
    let mut engine = Ensemble::new(&model, &header.net, &model_pts, rotations, cfg.model.tta_rounds_recon() as usize, cfg.model.seed);
    let t_enc = t0.elapsed().as_secs_f64();
    let res = cfg.mesh.resolution as i64;
    let h = 1.0 / res as f64;
    let lattice = Lattice { origin: [-0.5; 3], h };
    let gcfg = GrowConfig {
        refine_iterations: cfg.mesh.refine_iterations,
        min_component_faces: cfg.mesh.min_component_faces,
        batch_queries: cfg.mesh.batch_queries as usize,
        max_evaluations: 50_000_000,
        domain: Some(([0; 3], [res; 3])),
        smooth_sigma_voxels: cfg.mesh.smooth_sigma * res as f64,
        tunnel_logit: cfg.mesh.tunnel_logit as f32,
    };
    let seeds: Vec<[f64; 3]> = model_pts.iter().map(|p| p.map(f64::from)).collect();
    let carve = (cfg.mesh.carve_escape > 0.0 || cfg.mesh.fill_enclosed)
        .then(|| Visibility::new(&seeds, [-0.5; 3], 1.0, cfg.mesh.carve_escape))
        .flatten();
    let mut field = EngineField {
        engine: &mut engine,
        batch: cfg.mesh.batch_queries as usize,
        buf: Vec::new(),
        carve: carve.as_ref(),
        fill: cfg.mesh.fill_enclosed,
        carved: 0,
        filled: 0,
    };
    let (mesh, gs) = reconstruct(lattice, &seeds, &mut field, &gcfg)?;
    let (carved, filled) = (field.carved, field.filled);
    let (mesh, support) = remove_unsupported(mesh, &seeds, cfg.mesh.unsupported_radii);
    let (mut mesh, voids, _) = if cfg.mesh.remove_voids { remove_voids(mesh) } else { (mesh, 0, 0) };
    for p in &mut mesh.positions {
        *p = [0, 1, 2].map(|a| p[a] * scale + centre[a]);
    }
    let report = validate(&mesh);
    tracing::info!(
        lattice_evaluations = gs.lattice_evaluations,
        refine_evaluations = gs.refine_evaluations,
        smoothing_evaluations = gs.smoothing_evaluations,
        faces = mesh.triangles.len(),
        unsupported_components = support.removed_components,
        unsupported_faces = support.removed_faces,
        tunnel_points = gs.tunnels.kept,
        tunnel_voids = gs.tunnels.cavities_removed,
        carved_points = carved,
        filled_points = filled,
        voids_removed = voids,
        encode_secs = t_enc,
        total_secs = t0.elapsed().as_secs_f64(),
        "meshed"
    );
    if !report.is_valid() {
        if !cfg.mesh.allow_open {
            return Err(MeshError::Invalid { summary: report.failures() }.into());
        }
        tracing::warn!("mesh fails validation, written anyway (--allow-open): {}", report.failures());
    }
    let opts = PlyWriteOptions {
        double_coordinates: cfg.output.double_coordinates,
        offset: if cfg.output.double_coordinates { [0.0; 3] } else { centre },
        ..Default::default()
    };
    mesh.write_ply(output, opts)?;
    Ok(ExitCode::Ok)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recon_and_tiled_runs_default_to_their_own_shipped_model_and_both_take_weights() {
        let cfg = Config::default();
        assert!(recon_weights_path(&cfg).unwrap().ends_with("models/recon.ppsw"));
        assert!(weights_path(&cfg).unwrap().ends_with("models/default.ppsw"));
        let mut cfg = Config::default();
        cfg.model.weights = "w.ppsw".into();
        assert_eq!(recon_weights_path(&cfg).unwrap(), PathBuf::from("w.ppsw"));
        assert_eq!(weights_path(&cfg).unwrap(), PathBuf::from("w.ppsw"));
    }
}
