//! Effective configuration: built-in defaults < `--config FILE` < command-line flags.
//!
//! Every section denies unknown keys, so a typo is an error that names the key. The committed
//! `pipeline.toml` documents every setting with its default; a test asserts it parses to exactly
//! [`Config::default`]. Lengths are in the input CRS's horizontal unit (metres or feet).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Input filtering.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InputConfig {
    /// LAS classification codes dropped before reconstruction (withheld points always are).
    pub classes_dropped: Vec<u8>,
    /// Read the valid prefix of a truncated file (with a warning) instead of failing.
    pub allow_truncated: bool,
}

impl Default for InputConfig {
    fn default() -> Self {
        InputConfig { classes_dropped: vec![7, 18], allow_truncated: false }
    }
}

/// Tiling of the main job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TilingConfig {
    /// Tile edge, snapped to a multiple of the voxel size.
    pub tile_size: f64,
    /// Lattice voxel size; 0 = derived from the median point spacing.
    pub voxel_size: f64,
    /// Derived voxel size = this × the median point spacing.
    pub voxel_spacing_ratio: f64,
    /// Tiles are thinned to a spacing of voxel / this, and the model frame is scaled so that
    /// this spacing lands on the training spacing (the network is not scale-invariant). Equal
    /// to `voxel_spacing_ratio`, the input's median density is the operating density; smaller,
    /// the network sees fewer points per voxel.
    pub thin_ratio: f64,
    /// Growth stops this many voxels from the nearest input point (farther lattice points are
    /// outside, unevaluated).
    pub max_distance_voxels: f64,
    /// Minimum halo as a fraction of the tile edge (the halo also covers growth and the
    /// network's neighbourhoods).
    pub halo_fraction: f64,
    /// Voxels beyond its core that a tile evaluates only to steer its growth across the seam
    /// (the stored value of every lattice point is its owner's; 0 = owners only, the stitch
    /// repairs what growth could not reach).
    pub margin_voxels: u32,
    /// Growth starts from the cells holding points dilated by this many cells (0 = the cells
    /// holding points only, as `recon` does). Growth follows the surface from any seed cell it
    /// crosses, so dilation only adds seeds, most of them cells the surface does not cross:
    /// on the 1M block 1 cell cost a third more lattice evaluations for the same mesh less a
    /// few small floaters, and no fewer stitch repairs (BENCHMARKS.md, session 23).
    pub seed_dilation_cells: u32,
}

impl Default for TilingConfig {
    fn default() -> Self {
        TilingConfig {
            tile_size: 1.0,
            voxel_size: 0.0,
            voxel_spacing_ratio: 4.0,
            thin_ratio: 2.0,
            max_distance_voxels: 6.0,
            halo_fraction: 0.1,
            margin_voxels: 2,
            seed_dilation_cells: 0,
        }
    }
}

/// Meshing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MeshConfig {
    /// Lattice cells along the largest side of an object (`recon`).
    pub resolution: u32,
    /// Regula-falsi refinement evaluations per vertex (0 = linear interpolation only). The
    /// default is 0: on the learned field, refinement left Chamfer distance unchanged and made
    /// the normal error worse (the vertices follow the field's noise) on every test set, at
    /// about a third of all evaluations (BENCHMARKS.md, session 23).
    pub refine_iterations: u32,
    /// Connected components with fewer faces than this are removed.
    pub min_component_faces: u32,
    /// Accept meshes that fail validation (written with a warning) instead of exit 70.
    pub allow_open: bool,
    /// Queries per occupancy batch.
    pub batch_queries: u32,
    /// `recon`: standard deviation of a Gaussian low-pass over the lattice values, in the
    /// normalised frame of `resolution` (the object's largest side × 1.05 = 1, so one lattice
    /// step is 1 / resolution); 0 = the raw field. It removes the bubbles and small handles
    /// that the learned field's roughness at the point-spacing scale leaves; in this frame,
    /// not in lattice steps, because that roughness has a size in the object, whatever the
    /// lattice. The default, 2 / 256 (two lattice steps at the default resolution), took the
    /// 20 test scans' means from 290.6 components / genus 164.6 to 2.2 / 2.1 and the normal
    /// error from 0.564 to 0.316, Chamfer×100 0.767 → 0.672, at 1.8× the time
    /// (BENCHMARKS.md, session 38). The stencil is 4σ wide, so its cost grows with the
    /// resolution: the raw field is evaluated over the growth's band widened by 2σ each side.
    pub smooth_sigma: f64,
    /// `recon`: a connected component whose median vertex lies farther from the input than this
    /// many local radii (a vertex's distance to its nearest point over that point's distance to
    /// its 8th nearest, itself included) is removed, the largest always kept
    /// ([`crate::mesh::support`]); 0 = keep all. Such a surface was seen by no scan: on the
    /// learned field, voids deep inside solids (fandisk's: 2.59–3.07, with noise 1.46–1.60),
    /// while over 80 reconstructions of the 20 test scans no other component exceeded 0.93 and
    /// no largest one 0.64 (BENCHMARKS.md, session 40). Not applied by the tiled pipeline, whose components span
    /// tiles.
    pub unsupported_radii: f64,
    /// `recon`: holes through the surface across which the field stays below this logit are
    /// closed by a one-point-thick membrane, without adding any component or handle and
    /// without moving the surface elsewhere ([`crate::mesh::topology`]); 0 = off. The default,
    /// 1, left 18 of the 20 test scans' meshes as they were and closed a handle on an abc shape
    /// and on rotor and a void of fandisk at high noise (means: genus 1.0 → 0.9, components
    /// 1.4 → 1.35, Chamfer×100 0.659 → 0.658; BENCHMARKS.md, session 43).
    pub tunnel_logit: f64,
    /// `recon`: a lattice point outside the input's blocking band (voxels of half a local
    /// radius, the band 2 voxels wide) from which at least this share of 64 straight rays
    /// leaves the object's box unblocked is outside, whatever the network says
    /// ([`crate::mesh::visibility`]); 0 = off. It empties the open containers the network fills
    /// (rotor's thin-walled cup: Chamfer×100 3.302 → 1.121, IoU 0.260 → 0.576; BENCHMARKS.md,
    /// session 44).
    pub carve_escape: f64,
    /// `recon`: a lattice point outside that band from which every one of the 64 rays is
    /// blocked, and every one of 256 finer confirming rays too, is inside, whatever the network
    /// says, and so is a point in the band near the core of such a hollow
    /// ([`crate::mesh::visibility::Visibility::fills`]): no scanner sees into a closed hollow.
    /// With it all five noise-free genus checks pass (rotor 1 / 6 → 1 / 1, IoU 0.576 → 0.721);
    /// on the 10 abc shapes mean Chamfer×100 / IoU 1.235 / 0.744 → 1.126 / 0.777 against their
    /// ground truth (BENCHMARKS.md, sessions 44–45).
    pub fill_enclosed: bool,
    /// `recon`: closed components facing inward (voids inside the object) are removed
    /// ([`crate::mesh::visibility::remove_voids`]): no scan sees into a closed hollow, so a
    /// void is the network's (fandisk at high noise: 6 components → 1; session 44).
    pub remove_voids: bool,
}

impl Default for MeshConfig {
    fn default() -> Self {
        MeshConfig {
            resolution: 256,
            refine_iterations: 0,
            min_component_faces: 7,
            allow_open: false,
            batch_queries: 16384,
            smooth_sigma: 2.0 / 256.0,
            unsupported_radii: 1.25,
            tunnel_logit: 1.0,
            carve_escape: 0.1,
            fill_enclosed: true,
            remove_voids: true,
        }
    }
}

/// Resources.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// Worker threads; 0 = all the CPUs the process may use.
    pub threads: u32,
    /// Hard budget on peak resident memory.
    pub memory_budget_bytes: u64,
    /// Work directory (spill, tile files, manifest, summary); empty = `OUTPUT.work`.
    pub work_dir: String,
    /// Repair waves at the stitch before missing lattice points are capped as outside. The
    /// repairs are bounded anyway by the distance cap (they evaluate only near the points), and
    /// a cap hollows the solid behind the surface it stops (the capped points are inside), so
    /// the default lets them finish: a filled shadow crossing a few tiles needs over 100.
    pub max_repair_waves: u64,
    /// Delete the work directory after a successful run.
    pub remove_work_dir: bool,
    /// Keep the spill after a successful run, so a rerun with changed settings skips reading
    /// the inputs (costs about 24 bytes per point of disk).
    pub keep_spill: bool,
    /// Core points a tile may hold before it is split (adaptive splitting); 0 = the memory
    /// budget alone decides.
    pub max_tile_points: u64,
    /// Per-tile cap on evaluated lattice points: a runaway tile (vegetation foam) fails alone
    /// instead of stalling the job (DESIGN §6).
    pub max_tile_evaluations: u64,
    /// Mesh even when some tiles failed (their regions become holes); the exit code is 2.
    pub allow_partial: bool,
    /// Memory for the stitch's own additions (repair values and cells, edges refined at the
    /// stitch) before the least recently used tiles' go to the work directory; 0 = a 512th of
    /// `memory_budget_bytes`, at least 4 MiB.
    pub stitch_added_bytes: u64,
    /// Bytes of decoded tile shells (three quarters) and tile cores (a quarter) the stitch keeps
    /// in memory; they fill on any scan of more than a few strips of tiles; 0 = a thirty-second of
    /// `memory_budget_bytes`.
    pub stitch_cache_bytes: u64,
    /// Bytes of neighbour rows one encoder convolution holds at once; past it the conv runs
    /// in groups and recomputes its cheap passes (the same rows, more encoder time); 0 = a
    /// sixty-fourth of `memory_budget_bytes`.
    pub encoder_bytes: u64,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            threads: 0,
            memory_budget_bytes: 2 << 30,
            work_dir: String::new(),
            max_repair_waves: 4096,
            remove_work_dir: false,
            keep_spill: false,
            max_tile_points: 0,
            max_tile_evaluations: 200_000_000,
            allow_partial: false,
            stitch_added_bytes: 0,
            stitch_cache_bytes: 0,
            encoder_bytes: 0,
        }
    }
}

/// Output file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputConfig {
    /// Write `double` world coordinates; false writes `float` minus an offset recorded in the file.
    pub double_coordinates: bool,
    /// Vertex colours from the nearest input point, when the input has colour.
    pub vertex_colors: bool,
}

impl Default for OutputConfig {
    fn default() -> Self {
        OutputConfig { double_coordinates: true, vertex_colors: true }
    }
}

/// The model at inference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Weights file; empty = the shipped `models/default.ppsw` for tiled runs and
    /// `models/recon.ppsw` for `recon` (a fine-tune for single objects; BENCHMARKS.md, session 40).
    pub weights: String,
    /// Test-time augmentation: every point is encoded in at least this many random subsamples;
    /// 0 (the default) = [`TTA_ROUNDS_RECON`] for `recon`, [`TTA_ROUNDS_TILED`] for tiled runs.
    pub tta_rounds: u32,
    /// Seed of the subsampling (and of the rotations of `rotations`).
    pub seed: u64,
    /// `recon`: the field is the mean over this many encodings of the cloud, each in its own
    /// rotation (the first unrotated; [`crate::model::engine::Ensemble`]); the TTA rounds are
    /// shared out among them. 1 = one frame; N costs N times the decoder work.
    pub rotations: u32,
    /// Tiled runs: edge of the encoder blocks in model units (the latents of a point come from
    /// the block of a fixed world grid that owns it, whatever the tiling; 0 = encode each tile
    /// on its own points, as before).
    pub block_units: f64,
    /// Context around each encoder block, in model units.
    pub block_halo_units: f64,
    /// A block whose context (core plus halo, after thinning) holds more points than this is
    /// encoded in parts (octree cells of its core, each with the same halo); 0 = never. An
    /// encode's memory grows with its context (~0.27 kB per own point plus ~0.16 kB per context
    /// point, measured), so this bounds it; the field changes only in blocks over it.
    pub block_max_points: u64,
    /// Replace the network by an analytic stand-in (testing): "" = the network, "balls" = the
    /// distance to the union of balls of radius 1.5 h around each tile's points.
    pub stand_in: String,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            weights: String::new(),
            tta_rounds: 0,
            seed: 42,
            rotations: 1,
            block_units: 4.0,
            block_halo_units: 1.0,
            block_max_points: 1_000_000,
            stand_in: String::new(),
        }
    }
}

/// TTA rounds of `recon` when `model.tta_rounds` is 0: the reference's 10. On one object the
/// encoder is a small part of the time (4 rounds saved 13 %), so the reference setting stays.
pub const TTA_ROUNDS_RECON: u32 = 10;

/// TTA rounds of tiled runs when `model.tta_rounds` is 0. A tile's encoder sees every point of
/// its blocks and their halo at the operating density, and at 10 rounds the encodes took two
/// thirds of the 1M block's wall time. With 4, Chamfer distance, IoU, F1 and normal error of
/// `recon` on 20 test scans moved by at most 2 % and the input-to-mesh distance of the 1M block
/// by under 2 %; the meshes carry more small handles (1M block: genus 499 and 525 with two seeds at 10
/// rounds, 626 and 637 at 4). BENCHMARKS.md, session 23.
pub const TTA_ROUNDS_TILED: u32 = 4;

impl ModelConfig {
    /// TTA rounds of `recon`.
    pub fn tta_rounds_recon(&self) -> u32 {
        if self.tta_rounds == 0 { TTA_ROUNDS_RECON } else { self.tta_rounds }
    }

    /// TTA rounds of tiled runs (`run`, `tile`, `stitch`).
    pub fn tta_rounds_tiled(&self) -> u32 {
        if self.tta_rounds == 0 { TTA_ROUNDS_TILED } else { self.tta_rounds }
    }
}

/// Training (`ppsurf-stream train`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Network profile (`cpu` or `paper`).
    pub profile: String,
    /// Planned optimiser steps (the learning rate drops ×0.1 at 50 % and 83 %).
    pub steps: u64,
    /// Generated shapes per step.
    pub batch_shapes: usize,
    /// Labelled queries per shape (half uniform, half near the surface).
    pub queries_per_shape: usize,
    /// Initial AdamW learning rate.
    pub learning_rate: f64,
    /// Run seed: sample i of the run is generated from hash(seed, i).
    pub seed: u64,
    /// Checkpoint directory (model, optimiser state, progress); a rerun resumes from it.
    pub checkpoint_dir: String,
    /// Seconds between checkpoints.
    pub checkpoint_every_secs: u64,
    /// Steps between validations on the abc_minimal train split (0 = never).
    pub validate_every_steps: u64,
    /// abc_minimal directory for validation ("" = ../shared/data/abc_minimal when present).
    pub validation_dir: String,
    /// Where the final weights are written.
    pub output: String,
    /// Most scans per generated object (the fewest is 5).
    pub scans_max: usize,
    /// Fraction of the generated samples that are tile crops (`synth::generate_with`).
    pub crop_fraction: f64,
    /// Fraction of the generated solids that are thin shapes (tubes close to each other, open
    /// thin shells: `synth::shapes::thin_shape`).
    pub thin_fraction: f64,
    /// Share of the thin shapes that are open shells (the rest are tubes).
    pub thin_shell_share: f64,
    /// Wall thickness range of the open shells, before normalisation (objects ≈ unit size).
    pub thin_wall_min: f64,
    /// Upper end of [`TrainConfig::thin_wall_min`]'s range.
    pub thin_wall_max: f64,
    /// Most range noise σ of a thin shape's scans (0: the scanner's whole range, as for every
    /// other solid), so that walls thinner than the noise do not teach a blur.
    pub thin_noise_max: f64,
    /// Weights to start from when the checkpoint directory is empty ("" = random init): a
    /// fine-tuning run.
    pub init_from: String,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            profile: "cpu".into(),
            steps: 20_000,
            batch_shapes: 4,
            queries_per_shape: 1000,
            learning_rate: 1e-3,
            seed: 42,
            checkpoint_dir: "train.work".into(),
            checkpoint_every_secs: 300,
            validate_every_steps: 500,
            validation_dir: String::new(),
            output: "models/default.ppsw".into(),
            scans_max: 30,
            crop_fraction: 0.0,
            thin_fraction: 0.0,
            thin_shell_share: 0.5,
            thin_wall_min: 0.015,
            thin_wall_max: 0.06,
            thin_noise_max: 0.0,
            init_from: String::new(),
        }
    }
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// `[input]`
    pub input: InputConfig,
    /// `[tiling]`
    pub tiling: TilingConfig,
    /// `[mesh]`
    pub mesh: MeshConfig,
    /// `[pipeline]`
    pub pipeline: PipelineConfig,
    /// `[output]`
    pub output: OutputConfig,
    /// `[model]`
    pub model: ModelConfig,
    /// `[train]`
    pub train: TrainConfig,
}

impl Config {
    /// Parses TOML text; `origin` names the file in errors.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Config, ConfigError> {
        toml::from_str(text)
            .map_err(|e| ConfigError::Parse { path: origin.to_path_buf(), message: e.message().to_string() + &span_hint(text, e.span()) })
    }

    /// Reads a config file.
    pub fn from_file(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Config::from_toml(&text, path)
    }

    /// The effective config as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# cannot serialise config: {e}\n"))
    }

    /// Cross-field checks, once, after merging.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let inv = |key: &str, value: String, reason: &str| Err(ConfigError::Invalid { key: key.into(), value, reason: reason.into() });
        if !(self.tiling.tile_size.is_finite() && self.tiling.tile_size > 0.0) {
            return inv("tiling.tile_size", self.tiling.tile_size.to_string(), "must be a positive length");
        }
        if !(self.tiling.voxel_size.is_finite() && self.tiling.voxel_size >= 0.0) {
            return inv("tiling.voxel_size", self.tiling.voxel_size.to_string(), "must be 0 (derive) or a positive length");
        }
        if self.tiling.voxel_size > 0.0 && self.tiling.voxel_size > self.tiling.tile_size {
            return inv("tiling.voxel_size", self.tiling.voxel_size.to_string(), "must not exceed tiling.tile_size");
        }
        if !(8..=4096).contains(&self.mesh.resolution) {
            return inv("mesh.resolution", self.mesh.resolution.to_string(), "must be in 8..=4096");
        }
        if self.mesh.refine_iterations > 50 {
            return inv("mesh.refine_iterations", self.mesh.refine_iterations.to_string(), "must be at most 50");
        }
        if !(self.mesh.unsupported_radii.is_finite() && self.mesh.unsupported_radii >= 0.0) {
            return inv(
                "mesh.unsupported_radii",
                self.mesh.unsupported_radii.to_string(),
                "must be a finite number >= 0 (local radii; 0 = keep all)",
            );
        }
        if !(self.mesh.tunnel_logit.is_finite() && (0.0..=10.0).contains(&self.mesh.tunnel_logit)) {
            return inv("mesh.tunnel_logit", self.mesh.tunnel_logit.to_string(), "must be in 0..=10 (a logit)");
        }
        if !(self.mesh.carve_escape.is_finite() && (0.0..=1.0).contains(&self.mesh.carve_escape)) {
            return inv("mesh.carve_escape", self.mesh.carve_escape.to_string(), "must be in 0..=1 (a share of the rays; 0 = off)");
        }
        if !(self.mesh.smooth_sigma.is_finite() && (0.0..=0.05).contains(&self.mesh.smooth_sigma)) {
            return inv("mesh.smooth_sigma", self.mesh.smooth_sigma.to_string(), "must be in 0..=0.05 (of the object's size)");
        }
        if self.mesh.batch_queries == 0 {
            return inv("mesh.batch_queries", "0".into(), "must be positive");
        }
        if !(self.tiling.voxel_spacing_ratio.is_finite() && self.tiling.voxel_spacing_ratio >= 0.5) {
            return inv("tiling.voxel_spacing_ratio", self.tiling.voxel_spacing_ratio.to_string(), "must be at least 0.5");
        }
        if !(self.tiling.thin_ratio.is_finite() && self.tiling.thin_ratio >= 0.5) {
            return inv("tiling.thin_ratio", self.tiling.thin_ratio.to_string(), "must be at least 0.5");
        }
        if !(self.tiling.max_distance_voxels.is_finite() && self.tiling.max_distance_voxels >= 1.0) {
            return inv("tiling.max_distance_voxels", self.tiling.max_distance_voxels.to_string(), "must be at least 1");
        }
        if !(self.tiling.halo_fraction.is_finite() && (0.0..=1.0).contains(&self.tiling.halo_fraction)) {
            return inv("tiling.halo_fraction", self.tiling.halo_fraction.to_string(), "must be in 0..=1");
        }
        if self.tiling.margin_voxels > 64 {
            return inv("tiling.margin_voxels", self.tiling.margin_voxels.to_string(), "must be at most 64");
        }
        if self.tiling.seed_dilation_cells > 8 {
            return inv("tiling.seed_dilation_cells", self.tiling.seed_dilation_cells.to_string(), "must be at most 8");
        }
        if !(self.model.block_units >= 0.0 && self.model.block_units.is_finite()) {
            return inv("model.block_units", self.model.block_units.to_string(), "must be a finite number ≥ 0");
        }
        if self.model.block_units > 0.0 && !(self.model.block_halo_units >= 0.0 && self.model.block_halo_units.is_finite()) {
            return inv("model.block_halo_units", self.model.block_halo_units.to_string(), "must be a finite number ≥ 0");
        }
        if !(1..=64).contains(&self.model.rotations) {
            return inv("model.rotations", self.model.rotations.to_string(), "must be in 1..=64");
        }
        if !["", "balls"].contains(&self.model.stand_in.as_str()) {
            return inv("model.stand_in", self.model.stand_in.clone(), "must be \"\" (the network) or \"balls\"");
        }
        for (key, v) in [
            ("train.crop_fraction", self.train.crop_fraction),
            ("train.thin_fraction", self.train.thin_fraction),
            ("train.thin_shell_share", self.train.thin_shell_share),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return inv(key, v.to_string(), "must be a fraction in 0..=1");
            }
        }
        let (w0, w1) = (self.train.thin_wall_min, self.train.thin_wall_max);
        if !(w0 > 0.0 && w0 <= w1 && w1 < 0.5) {
            return inv("train.thin_wall_min", format!("{w0} (max {w1})"), "must satisfy 0 < thin_wall_min ≤ thin_wall_max < 0.5");
        }
        if !(self.train.thin_noise_max >= 0.0 && self.train.thin_noise_max.is_finite()) {
            return inv("train.thin_noise_max", self.train.thin_noise_max.to_string(), "must be a finite number ≥ 0 (0: no cap)");
        }
        if self.pipeline.max_tile_evaluations == 0 {
            return inv("pipeline.max_tile_evaluations", "0".into(), "must be positive");
        }
        if self.pipeline.memory_budget_bytes < 64 << 20 {
            return inv("pipeline.memory_budget_bytes", self.pipeline.memory_budget_bytes.to_string(), "too small to run (minimum 64 MiB)");
        }
        Ok(())
    }
}

fn span_hint(text: &str, span: Option<std::ops::Range<usize>>) -> String {
    match span {
        Some(r) => {
            let line = text[..r.start.min(text.len())].matches('\n').count() + 1;
            format!(" (line {line})")
        }
        None => String::new(),
    }
}

/// Parses a byte size such as `2GiB`, `512M`, `1000000`.
pub fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let v: f64 = num.parse().map_err(|_| format!("{s:?} is not a size (examples: 2GiB, 512M, 1000000)"))?;
    let mult: f64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kib" => 1024.0,
        "kb" => 1e3,
        "m" | "mib" => 1024.0 * 1024.0,
        "mb" => 1e6,
        "g" | "gib" => 1024.0 * 1024.0 * 1024.0,
        "gb" => 1e9,
        "t" | "tib" => 1024f64.powi(4),
        "tb" => 1e12,
        u => return Err(format!("unknown size unit {u:?} in {s:?}")),
    };
    Ok((v * mult) as u64)
}

/// The memory limit of this process's cgroup (v2 `memory.max`, or v1 `memory.limit_in_bytes`),
/// when one is set.
pub fn cgroup_memory_limit() -> Option<u64> {
    ["/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"]
        .iter()
        .filter_map(|p| std::fs::read_to_string(p).ok())
        .filter_map(|s| s.trim().parse::<u64>().ok())
        // "max" does not parse; v1 reports "no limit" as a number near i64::MAX.
        .find(|&v| v < 1 << 60)
}

impl Config {
    /// Lowers a default memory budget to 80 % of the cgroup's limit (a container or a Slurm
    /// job smaller than the default), so the default never exceeds what the process may use.
    /// An explicit `--memory` or config value is left alone.
    pub fn fit_memory_to_cgroup(&mut self, limit: Option<u64>) {
        if self.pipeline.memory_budget_bytes != PipelineConfig::default().memory_budget_bytes {
            return;
        }
        if let Some(l) = limit {
            let fit = l / 10 * 8;
            if fit < self.pipeline.memory_budget_bytes {
                tracing::info!(cgroup_limit = l, budget = fit, "memory budget lowered to 80 % of the cgroup limit");
                self.pipeline.memory_budget_bytes = fit.max(64 << 20);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_budget_fits_a_smaller_cgroup_and_explicit_budgets_stay() {
        let mut c = Config::default();
        c.fit_memory_to_cgroup(Some(1 << 30));
        assert_eq!(c.pipeline.memory_budget_bytes, (1u64 << 30) / 10 * 8);
        let mut c = Config::default();
        c.fit_memory_to_cgroup(None);
        assert_eq!(c.pipeline.memory_budget_bytes, 2 << 30);
        let mut c = Config::default();
        c.fit_memory_to_cgroup(Some(64 << 30));
        assert_eq!(c.pipeline.memory_budget_bytes, 2 << 30, "a larger cgroup does not raise the default");
        let mut c = Config::default();
        c.pipeline.memory_budget_bytes = 3 << 30;
        c.fit_memory_to_cgroup(Some(1 << 30));
        assert_eq!(c.pipeline.memory_budget_bytes, 3 << 30, "explicit budgets are the user's");
    }

    #[test]
    fn the_support_limit_must_be_a_finite_count_of_radii() {
        let mut c = Config::default();
        assert!(c.validate().is_ok());
        c.mesh.unsupported_radii = 0.0;
        assert!(c.validate().is_ok(), "0 turns the removal off");
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            c.mesh.unsupported_radii = bad;
            match c.validate() {
                Err(ConfigError::Invalid { key, .. }) => assert_eq!(key, "mesh.unsupported_radii"),
                other => panic!("{bad}: {other:?}"),
            }
        }
    }

    #[test]
    fn thin_walls_need_an_ordered_positive_range_and_the_noise_cap_a_finite_sigma() {
        let key_of = |c: &Config| match c.validate() {
            Err(ConfigError::Invalid { key, .. }) => key,
            other => panic!("{other:?}"),
        };
        for (w0, w1) in [(0.0, 0.01), (0.02, 0.01), (0.01, 0.6), (f64::NAN, 0.01)] {
            let mut c = Config::default();
            (c.train.thin_wall_min, c.train.thin_wall_max) = (w0, w1);
            assert_eq!(key_of(&c), "train.thin_wall_min", "{w0}..{w1}");
        }
        for bad in [-0.001, f64::INFINITY, f64::NAN] {
            let mut c = Config::default();
            c.train.thin_noise_max = bad;
            assert_eq!(key_of(&c), "train.thin_noise_max", "{bad}");
        }
        let mut c = Config::default();
        (c.train.thin_wall_min, c.train.thin_wall_max, c.train.thin_noise_max) = (0.005, 0.005, 0.005);
        assert!(c.validate().is_ok());
    }

    /// Whether a default config changed by `set` validates; a refusal must name `key`.
    fn accepted(set: impl FnOnce(&mut Config), key: &str) -> bool {
        let mut c = Config::default();
        set(&mut c);
        match c.validate() {
            Ok(()) => true,
            Err(ConfigError::Invalid { key: k, .. }) => {
                assert_eq!(k, key);
                false
            }
            Err(e) => panic!("{key}: {e:?}"),
        }
    }

    #[test]
    fn rotations_must_be_one_to_sixty_four_and_zero_is_not_silently_one() {
        for (n, ok) in [(0, false), (1, true), (8, true), (64, true), (65, false)] {
            assert_eq!(accepted(|c| c.model.rotations = n, "model.rotations"), ok, "{n}");
        }
        assert_eq!(Config::default().model.rotations, 1);
    }

    #[test]
    fn tunnel_logit_must_be_a_finite_logit_from_zero_to_ten() {
        for (v, ok) in [(-0.5, false), (0.0, true), (1.0, true), (10.0, true), (10.5, false), (f64::NAN, false)] {
            assert_eq!(accepted(|c| c.mesh.tunnel_logit = v, "mesh.tunnel_logit"), ok, "{v}");
        }
    }

    #[test]
    fn carve_escape_must_be_a_share_of_the_rays() {
        for (v, ok) in [(-0.1, false), (0.0, true), (0.1, true), (1.0, true), (1.01, false), (f64::NAN, false), (f64::INFINITY, false)] {
            assert_eq!(accepted(|c| c.mesh.carve_escape = v, "mesh.carve_escape"), ok, "{v}");
        }
    }
}
