//! Command line (clap derive). `ppsurf-stream INPUT... -o OUTPUT` is the same as `run`.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::config::{Config, parse_bytes};

/// Streaming PPSurf reconstruction of huge raw scans into one watertight mesh.
#[derive(Debug, Parser)]
#[command(name = "ppsurf-stream", version, about, subcommand_negates_reqs = true)]
pub struct Cli {
    /// Subcommand; without one, the main job (`run`).
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Main-job arguments when no subcommand is given.
    #[command(flatten)]
    pub run: RunArgs,
    /// Global options.
    #[command(flatten)]
    pub global: GlobalArgs,
}

/// Options every command takes.
#[derive(Debug, Args, Clone)]
pub struct GlobalArgs {
    /// Configuration file (TOML, see pipeline.toml); flags override it.
    #[arg(long, global = true, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Print the effective configuration and exit.
    #[arg(long, global = true)]
    pub dump_config: bool,
    /// More log output (-v debug, -vv trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    /// Less log output (-q warnings, -qq errors only).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub quiet: u8,
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Human)]
    pub log_format: LogFormat,
    /// Worker threads (0 = all available).
    #[arg(long, global = true, value_name = "N")]
    pub threads: Option<u32>,
}

/// Log formats.
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum LogFormat {
    /// Human-readable lines.
    Human,
    /// JSON lines.
    Json,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// The main job: tiled reconstruction of INPUT... into one mesh (= plan, tile, stitch).
    Run(RunArgs),
    /// Array jobs, step 1: bin the inputs into the work directory and write its manifest;
    /// prints the tile count (or the plan with --dry-run).
    Plan(RunArgs),
    /// Array jobs, step 2: run one tile of a planned work directory (safe to run twice).
    Tile(TileArgs),
    /// Array jobs, step 3: merge the tiles of a planned work directory and write the mesh.
    Stitch(StitchArgs),
    /// Describe point files: format, counts, bounds, CRS and unit.
    Info(InfoArgs),
    /// Check a mesh: closed, manifold, oriented, no degenerate/duplicate faces, no self-intersections.
    Validate(ValidateArgs),
    /// The network: sizes, parameters, cost.
    #[command(subcommand)]
    Model(ModelCommand),
    /// Train the network on generated data (settings in [train] of the config); resumes.
    Train(TrainArgs),
    /// Single-object reconstruction (no tiling), normalised as the reference does.
    Recon(ReconArgs),
    /// The paper's metrics of a reconstruction against a ground-truth mesh.
    Eval(EvalArgs),
    /// Virtual time-of-flight scan of a mesh (normalised to the unit cube first).
    Scan(ScanArgs),
    /// Write generated training samples for inspection (points PLY + labelled queries).
    Synth(SynthArgs),
}

/// `tile` arguments.
#[derive(Debug, Args)]
pub struct TileArgs {
    /// Work directory written by `plan` (shared by all tasks).
    #[arg(long, value_name = "DIR")]
    pub work_dir: PathBuf,
    /// Tile index; default from SLURM_ARRAY_TASK_ID, JOB_COMPLETION_INDEX (Kubernetes Indexed
    /// Jobs) or AWS_BATCH_JOB_ARRAY_INDEX.
    #[arg(long, value_name = "N")]
    pub index: Option<usize>,
}

/// `stitch` arguments.
#[derive(Debug, Args)]
pub struct StitchArgs {
    /// Work directory written by `plan`.
    #[arg(long, value_name = "DIR")]
    pub work_dir: PathBuf,
    /// Mesh even if tiles failed (holes where they were); exits 2.
    #[arg(long)]
    pub allow_partial: bool,
    /// Write the mesh even if it fails validation.
    #[arg(long)]
    pub allow_open: bool,
    /// Append progress as JSON lines to FILE.
    #[arg(long, value_name = "FILE")]
    pub progress: Option<PathBuf>,
}

/// `synth` arguments.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output directory.
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// Number of samples.
    #[arg(long, default_value_t = 4)]
    pub count: u64,
    /// First sample index.
    #[arg(long, default_value_t = 0)]
    pub start: u64,
    /// Run seed (as `[train] seed`).
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Queries per sample.
    #[arg(long, default_value_t = 2000)]
    pub queries: usize,
}

/// `scan` arguments.
#[derive(Debug, Args)]
pub struct ScanArgs {
    /// Mesh to scan (PLY, OBJ, OFF).
    #[arg(value_name = "MESH")]
    pub mesh: PathBuf,
    /// Output points (binary PLY, normalised frame).
    #[arg(short, long, value_name = "POINTS")]
    pub output: PathBuf,
    /// Noise/density variant of the paper: none, med, high, sparse, dense.
    #[arg(long, default_value = "med")]
    pub variant: String,
    /// Seed of the scanner poses and noise.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Also write the normalised mesh (the ground truth in the points' frame).
    #[arg(long, value_name = "FILE")]
    pub normalized_mesh: Option<PathBuf>,
}

/// `eval` arguments.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Reconstructed mesh.
    #[arg(value_name = "REC")]
    pub rec: PathBuf,
    /// Ground-truth mesh.
    #[arg(value_name = "GT")]
    pub gt: PathBuf,
    /// Samples per mesh and volume points (100,000 in the paper).
    #[arg(long, default_value_t = 100_000)]
    pub samples: usize,
    /// JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `recon` arguments.
#[derive(Debug, Args)]
pub struct ReconArgs {
    /// Input point file.
    #[arg(value_name = "INPUT")]
    pub input: PathBuf,
    /// Output mesh (binary PLY, input coordinates).
    #[arg(short, long, value_name = "OUTPUT")]
    pub output: PathBuf,
    /// Lattice cells along the largest side.
    #[arg(long, value_name = "N")]
    pub resolution: Option<u32>,
    /// Weights file (default: the shipped single-object model, models/recon.ppsw).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Mean field over this many encodings in random rotations (model.rotations; N× the time).
    #[arg(long, value_name = "N")]
    pub rotations: Option<u32>,
    /// Write the mesh even if it fails validation (exit 0 with a warning).
    #[arg(long)]
    pub allow_open: bool,
    /// Input filtering.
    #[command(flatten)]
    pub input_args: InputArgs,
}

/// `train` arguments (the rest comes from `[train]` in the config).
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Stop after this many steps in this invocation (checkpointed; rerun to continue).
    #[arg(long, value_name = "N")]
    pub max_steps: Option<u64>,
}

/// `model` subcommands.
#[derive(Debug, Subcommand)]
pub enum ModelCommand {
    /// Parameters per branch and in total, MFLOP per query, sizes.
    Info(ModelInfoArgs),
    /// Parameter-wise mean of weights files of one network (checkpoints of one run).
    Average(ModelAverageArgs),
}

/// `model average` arguments.
#[derive(Debug, Args)]
pub struct ModelAverageArgs {
    /// Weights files to average (same profile and sizes).
    #[arg(required = true, num_args = 1.., value_name = "FILE")]
    pub inputs: Vec<PathBuf>,
    /// The averaged weights file.
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
}

/// `model info` arguments.
#[derive(Debug, Args)]
pub struct ModelInfoArgs {
    /// A built-in profile (paper, cpu).
    #[arg(long, value_name = "NAME", conflicts_with = "weights")]
    pub profile: Option<String>,
    /// A weights file (its own profile and sizes).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Options that select and filter input records.
#[derive(Debug, Args, Clone, Default)]
pub struct InputArgs {
    /// LAS classes to drop, comma-separated (default 7,18; "none" keeps all).
    #[arg(long, value_name = "LIST")]
    pub classes: Option<String>,
    /// Read the valid prefix of truncated files (with a warning) instead of failing.
    #[arg(long)]
    pub allow_truncated: bool,
}

/// Main-job arguments.
#[derive(Debug, Args, Clone, Default)]
pub struct RunArgs {
    /// Input point files (LAS, LAZ, PLY, XYZ).
    #[arg(value_name = "INPUT", required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output mesh (binary PLY).
    #[arg(short, long, value_name = "OUTPUT", required = true)]
    pub output: Option<PathBuf>,
    /// Tile edge length in the input's horizontal unit.
    #[arg(long, value_name = "SIZE")]
    pub tile: Option<f64>,
    /// Lattice voxel size (default: derived from the median point spacing).
    #[arg(long, value_name = "SIZE")]
    pub voxel_size: Option<f64>,
    /// Hard memory budget, e.g. 2GiB.
    #[arg(long, value_name = "BYTES", value_parser = parse_bytes)]
    pub memory: Option<u64>,
    /// Write float coordinates minus an offset instead of doubles.
    #[arg(long)]
    pub float_with_offset: bool,
    /// No vertex colours, even when the input has colour.
    #[arg(long)]
    pub no_colors: bool,
    /// Work directory (spill, tile files, summary; default OUTPUT.work).
    #[arg(long, value_name = "DIR")]
    pub work_dir: Option<PathBuf>,
    /// Weights file (default: the shipped model of tiled runs, models/default.ppsw).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Write the mesh even if it fails validation (exit 0 with a warning).
    #[arg(long)]
    pub allow_open: bool,
    /// Mesh even if some tiles failed (holes where they were); exits 2.
    #[arg(long)]
    pub allow_partial: bool,
    /// Append progress as JSON lines to FILE (phase, done, of, ETA).
    #[arg(long, value_name = "FILE")]
    pub progress: Option<PathBuf>,
    /// Read and plan, print the tiles with estimated time and memory, run nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Testing: an analytic stand-in instead of the network ("balls").
    #[arg(long, value_name = "NAME", hide = true)]
    pub stand_in: Option<String>,
    /// Input filtering.
    #[command(flatten)]
    pub input: InputArgs,
}

/// `info` arguments.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// Point files.
    #[arg(value_name = "FILE", required = true)]
    pub files: Vec<PathBuf>,
    /// One JSON object per file on stdout.
    #[arg(long)]
    pub json: bool,
    /// Read the valid prefix of truncated files.
    #[arg(long)]
    pub allow_truncated: bool,
}

/// `validate` arguments.
#[derive(Debug, Args)]
pub struct ValidateArgs {
    /// Mesh file (PLY, OBJ, OFF).
    #[arg(value_name = "MESH")]
    pub mesh: PathBuf,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Parses `--classes`.
pub fn parse_classes(s: &str) -> Result<Vec<u8>, String> {
    if s.trim().eq_ignore_ascii_case("none") || s.trim().is_empty() {
        return Ok(Vec::new());
    }
    s.split(',').map(|t| t.trim().parse::<u8>().map_err(|_| format!("--classes: {t:?} is not a class code 0-255"))).collect()
}

impl GlobalArgs {
    /// Applies the global flags on top of `cfg`.
    pub fn apply(&self, cfg: &mut Config) {
        if let Some(t) = self.threads {
            cfg.pipeline.threads = t;
        }
    }
}

impl InputArgs {
    /// Applies input flags on top of `cfg`.
    pub fn apply(&self, cfg: &mut Config) -> Result<(), String> {
        if let Some(c) = &self.classes {
            cfg.input.classes_dropped = parse_classes(c)?;
        }
        if self.allow_truncated {
            cfg.input.allow_truncated = true;
        }
        Ok(())
    }
}

impl RunArgs {
    /// Applies main-job flags on top of `cfg`.
    pub fn apply(&self, cfg: &mut Config) -> Result<(), String> {
        if let Some(t) = self.tile {
            cfg.tiling.tile_size = t;
        }
        if let Some(v) = self.voxel_size {
            cfg.tiling.voxel_size = v;
        }
        if let Some(m) = self.memory {
            cfg.pipeline.memory_budget_bytes = m;
        }
        if self.float_with_offset {
            cfg.output.double_coordinates = false;
        }
        if self.no_colors {
            cfg.output.vertex_colors = false;
        }
        if let Some(d) = &self.work_dir {
            cfg.pipeline.work_dir = d.to_string_lossy().into_owned();
        }
        if let Some(w) = &self.weights {
            cfg.model.weights = w.to_string_lossy().into_owned();
        }
        if self.allow_open {
            cfg.mesh.allow_open = true;
        }
        if self.allow_partial {
            cfg.pipeline.allow_partial = true;
        }
        if let Some(s) = &self.stand_in {
            cfg.model.stand_in = s.clone();
        }
        self.input.apply(cfg)
    }
}
