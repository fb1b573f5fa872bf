//! Command dispatch: resolves the config once and runs one command, returning its exit code.

use std::io::Write;

use crate::cli::{Cli, Command, RunArgs};
use crate::config::Config;
use crate::error::{ConfigError, Error, ExitCode, Result};

/// Base config: defaults, then `--config FILE`.
fn base_config(cli: &Cli) -> Result<Config> {
    let mut cfg = match &cli.global.config {
        Some(p) => Config::from_file(p)?,
        None => Config::default(),
    };
    cli.global.apply(&mut cfg);
    Ok(cfg)
}

fn usage(key: &str, msg: String) -> Error {
    Error::Config(ConfigError::Invalid { key: key.into(), value: String::new(), reason: msg })
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> Result<ExitCode> {
    let cfg = base_config(&cli)?;
    match &cli.command {
        None => run_main(&cli, &cli.run, cfg, false),
        Some(Command::Run(args)) => run_main(&cli, args, cfg, false),
        Some(Command::Plan(args)) => run_main(&cli, args, cfg, true),
        Some(Command::Tile(args)) => tile_cmd(&cli, args),
        Some(Command::Stitch(args)) => stitch_cmd(&cli, args),
        Some(Command::Info(args)) => {
            if cli.global.dump_config {
                return dump(&cfg);
            }
            let mut failed: Option<Error> = None;
            let stdout = std::io::stdout();
            for f in &args.files {
                match crate::info::file_info(f, args.allow_truncated || cfg.input.allow_truncated) {
                    Ok(info) => {
                        let mut out = stdout.lock();
                        let text = if args.json { serde_json::to_string(&info).unwrap_or_default() } else { info.to_text() };
                        let _ = writeln!(out, "{text}");
                    }
                    Err(e) => {
                        tracing::error!("{e}");
                        failed.get_or_insert(e.into());
                    }
                }
            }
            match failed {
                Some(e) => Err(e),
                None => Ok(ExitCode::Ok),
            }
        }
        Some(Command::Model(crate::cli::ModelCommand::Info(args))) => model_info(args),
        Some(Command::Model(crate::cli::ModelCommand::Average(args))) => model_average(args),
        Some(Command::Recon(args)) => {
            let mut cfg = cfg;
            args.input_args.apply(&mut cfg).map_err(|m| usage("--classes", m))?;
            if let Some(r) = args.resolution {
                cfg.mesh.resolution = r;
            }
            if let Some(w) = &args.weights {
                cfg.model.weights = w.display().to_string();
            }
            if let Some(n) = args.rotations {
                cfg.model.rotations = n;
            }
            if args.allow_open {
                cfg.mesh.allow_open = true;
            }
            cfg.validate()?;
            if cli.global.dump_config {
                return dump(&cfg);
            }
            recon(&args.input, &args.output, &cfg)
        }
        Some(Command::Eval(args)) => eval(args),
        Some(Command::Scan(args)) => scan(args),
        Some(Command::Synth(args)) => {
            cfg.validate()?;
            synth(args, &cfg)
        }
        Some(Command::Train(args)) => {
            if cli.global.dump_config {
                return dump(&cfg);
            }
            train(&cfg, args.max_steps)
        }
        Some(Command::Validate(args)) => {
            if cli.global.dump_config {
                return dump(&cfg);
            }
            cfg.validate()?;
            crate::mesh::validate::run_cli(&args.mesh, args.json)
        }
    }
}

fn dump(cfg: &Config) -> Result<ExitCode> {
    cfg.validate()?;
    print!("{}", cfg.to_toml());
    Ok(ExitCode::Ok)
}

/// The field a config names: the network, or a stand-in for tests.
fn field_for(cfg: &Config) -> Result<(Box<dyn crate::pipeline::field::TileField>, usize)> {
    match cfg.model.stand_in.as_str() {
        "balls" => Ok((Box::new(crate::pipeline::field::Balls { radius_voxels: 1.5 }), 32)),
        _ => learned_field(cfg),
    }
}

/// A bar on an interactive stderr with human logs; JSON lines to `file` when asked.
fn progress_for(cli: &Cli, file: Option<&std::path::Path>) -> Result<crate::pipeline::progress::Progress> {
    use std::io::IsTerminal;
    let bar = std::io::stderr().is_terminal() && cli.global.log_format == crate::cli::LogFormat::Human && cli.global.quiet == 0;
    Ok(crate::pipeline::progress::Progress::new(file, bar)?)
}

fn run_main(cli: &Cli, args: &RunArgs, mut cfg: Config, plan_only: bool) -> Result<ExitCode> {
    args.apply(&mut cfg).map_err(|m| usage("--classes", m))?;
    cfg.fit_memory_to_cgroup(crate::config::cgroup_memory_limit());
    cfg.validate()?;
    if cli.global.dump_config {
        return dump(&cfg);
    }
    for input in &args.inputs {
        // Fail early and clearly on inputs that cannot be read.
        crate::io::detect_format(input)?;
    }
    let output = args.output.as_deref().ok_or_else(|| usage("--output", "an output mesh is required".into()))?;
    let (field, max_neighbours) = field_for(&cfg)?;
    let progress = progress_for(cli, args.progress.as_deref())?;
    let ri = crate::pipeline::RunInputs { inputs: &args.inputs, output, field: field.as_ref(), max_neighbours, progress: &progress };
    // The pipeline commands stop cleanly on SIGINT/SIGTERM; other commands keep the default.
    crate::signal::install();
    if plan_only || args.dry_run {
        let m = crate::pipeline::plan(&ri, &cfg);
        progress.finish(m.is_ok());
        let m = m?;
        if args.dry_run {
            print!("{}", crate::pipeline::describe_plan(&m, field.as_ref()));
        } else {
            println!("{}", m.tiles.len());
        }
        tracing::info!(tiles = m.tiles.len(), unfinished = m.unfinished().len(), work_dir = %crate::pipeline::work_dir(&cfg, output).display(), "planned");
        return Ok(ExitCode::Ok);
    }
    let s = crate::pipeline::run(&ri, &cfg);
    progress.finish(s.as_ref().is_ok_and(|s| s.failed_tiles.is_empty()));
    let s = s?;
    tracing::info!(
        output = %output.display(),
        vertices = s.vertices,
        faces = s.faces,
        tiles = s.tiles,
        secs = s.secs,
        points_per_sec = (s.read.points_delivered as f64 / s.secs).round(),
        "done"
    );
    Ok(partial_code(&s))
}

/// Exit 2 when the mesh was written with holes (`--allow-partial`).
fn partial_code(s: &crate::pipeline::RunSummary) -> ExitCode {
    if s.failed_tiles.is_empty() {
        return ExitCode::Ok;
    }
    tracing::warn!(
        failed = s.failed_tiles.len(),
        tiles = s.tiles,
        points_outside = s.stitch.failed_tile_points,
        "mesh written with holes where tiles failed (--allow-partial): indices {:?}",
        s.failed_tiles
    );
    ExitCode::Partial
}

/// `tile` and `stitch` run with the settings recorded by `plan` (every task must agree).
fn plan_settings_notice(cli: &Cli) {
    if cli.global.config.is_some() {
        tracing::warn!("--config is ignored here: tile and stitch use the settings the plan recorded in manifest.json");
    }
}

fn array_index() -> Option<(usize, &'static str)> {
    ["SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX", "AWS_BATCH_JOB_ARRAY_INDEX"]
        .into_iter()
        .find_map(|k| std::env::var(k).ok().and_then(|v| v.trim().parse().ok()).map(|n| (n, k)))
}

fn tile_cmd(cli: &Cli, args: &crate::cli::TileArgs) -> Result<ExitCode> {
    let index = match args.index {
        Some(i) => i,
        None => array_index()
            .map(|(i, k)| {
                tracing::debug!(index = i, "tile index from {k}");
                i
            })
            .ok_or_else(|| usage("--index", "no tile index: pass --index N or set SLURM_ARRAY_TASK_ID / JOB_COMPLETION_INDEX".into()))?,
    };
    let m = crate::pipeline::manifest::Manifest::load(&args.work_dir)?;
    if cli.global.dump_config {
        return dump(&m.config);
    }
    plan_settings_notice(cli);
    if index >= m.tiles.len() {
        // Array jobs are often sized generously; an index past the plan has nothing to do.
        tracing::warn!(index, tiles = m.tiles.len(), "index beyond the plan: nothing to do");
        return Ok(ExitCode::Ok);
    }
    let (field, _) = field_for(&m.config)?;
    crate::signal::install();
    match crate::pipeline::tile_index(&args.work_dir, index, field.as_ref(), cli.global.threads.unwrap_or(0))? {
        crate::pipeline::TileOutcome::Failed(msg) => {
            tracing::error!(index, "tile failed (recorded for the stitch): {msg}");
            Ok(ExitCode::Partial)
        }
        _ => Ok(ExitCode::Ok),
    }
}

fn stitch_cmd(cli: &Cli, args: &crate::cli::StitchArgs) -> Result<ExitCode> {
    let m = crate::pipeline::manifest::Manifest::load(&args.work_dir)?;
    if cli.global.dump_config {
        return dump(&m.config);
    }
    plan_settings_notice(cli);
    let (field, _) = field_for(&m.config)?;
    let progress = progress_for(cli, args.progress.as_deref())?;
    let ov = crate::pipeline::StitchOverrides {
        allow_partial: args.allow_partial,
        allow_open: args.allow_open,
        threads: cli.global.threads.unwrap_or(0),
    };
    crate::signal::install();
    let s = crate::pipeline::stitch_dir(&args.work_dir, field.as_ref(), ov, &progress);
    progress.finish(s.as_ref().is_ok_and(|s| s.failed_tiles.is_empty()));
    let s = s?;
    tracing::info!(output = %m.output.display(), vertices = s.vertices, faces = s.faces, tiles = s.tiles, secs = s.secs, "stitched");
    Ok(partial_code(&s))
}

#[cfg(feature = "model")]
fn learned_field(cfg: &Config) -> Result<(Box<dyn crate::pipeline::field::TileField>, usize)> {
    let w = crate::recon::weights_path(cfg)?;
    let f =
        crate::pipeline::field::Learned::load(&w, cfg.model.tta_rounds_tiled() as usize, cfg.model.seed, cfg.mesh.batch_queries as usize)?
            .with_blocks(cfg.model.block_units, cfg.model.block_halo_units)
            .with_block_cap(cfg.model.block_max_points as usize)
            .with_encoder_budget(crate::pipeline::encoder_row_bytes(cfg));
    let k = f.max_neighbours();
    Ok((Box::new(f), k))
}

#[cfg(not(feature = "model"))]
fn learned_field(_cfg: &Config) -> Result<(Box<dyn crate::pipeline::field::TileField>, usize)> {
    Err(Error::Config(ConfigError::Unsupported("this build has no network (feature `model`); use model.stand_in".into())))
}

#[cfg(feature = "model")]
fn model_info(args: &crate::cli::ModelInfoArgs) -> Result<ExitCode> {
    use crate::model::net::{NetConfig, PpsurfNet, mflop_per_query};
    let device = burn::tensor::Device::flex();
    let (name, cfg, note) = match (&args.weights, &args.profile) {
        (Some(w), _) => {
            let (h, _, _) = crate::model::weights::read_header(w)?;
            (h.profile.clone(), h.net.clone(), h.note.clone())
        }
        (None, p) => {
            let name = p.clone().unwrap_or_else(|| "cpu".into());
            let cfg = NetConfig::by_name(&name).ok_or_else(|| usage("--profile", format!("unknown profile {name:?} (paper, cpu)")))?;
            (name, cfg, String::new())
        }
    };
    let net = PpsurfNet::new(&cfg, &device);
    let counts = net.param_counts();
    let mflop = mflop_per_query(&cfg);
    // What the fused CPU kernels execute after their exact rewrites (folds, pooled projections).
    let fused = crate::model::fused::FusedNet::new(&net, &cfg);
    let mflop_cpu = fused.mflop_per_query();
    // A closed pipe (`| head`) ends the listing quietly.
    if args.json {
        let v = serde_json::json!({
            "profile": name, "parameters": counts.total, "parameters_per_branch": counts,
            "mflop_per_query": mflop, "mflop_per_query_cpu_kernels": mflop_cpu,
            "cpu_kernels": fused.kernels(), "config": cfg, "note": note,
        });
        let _ = writeln!(std::io::stdout(), "{v}");
    } else {
        let _ = writeln!(
            std::io::stdout(),
            "profile {name}: {} parameters (encoder {}, decoder {}, local {}, head {}); {mflop:.2} MFLOP per query \
             ({mflop_cpu:.2} executed by the fused CPU kernels, {})",
            counts.total,
            counts.encoder,
            counts.decoder,
            counts.local,
            counts.head,
            fused.kernels()
        );
        let _ = writeln!(std::io::stdout(), "{}", serde_json::to_string_pretty(&cfg).unwrap_or_default());
    }
    Ok(ExitCode::Ok)
}

#[cfg(feature = "model")]
fn model_average(args: &crate::cli::ModelAverageArgs) -> Result<ExitCode> {
    let device = burn::tensor::Device::flex();
    let paths: Vec<&std::path::Path> = args.inputs.iter().map(std::path::PathBuf::as_path).collect();
    let (model, header) = crate::model::weights::average(&paths, &device)?;
    crate::model::weights::save(&args.output, &model, header)?;
    tracing::info!(inputs = paths.len(), output = %args.output.display(), "averaged weights written");
    Ok(ExitCode::Ok)
}

#[cfg(not(feature = "model"))]
fn model_average(_args: &crate::cli::ModelAverageArgs) -> Result<ExitCode> {
    Err(Error::Config(ConfigError::Unsupported("this build has no model (feature `model` off)".into())))
}

#[cfg(not(feature = "model"))]
fn model_info(_args: &crate::cli::ModelInfoArgs) -> Result<ExitCode> {
    Err(Error::Config(ConfigError::Unsupported("this build has no model (feature `model` off)".into())))
}

#[cfg(feature = "model")]
fn train(cfg: &Config, max_steps: Option<u64>) -> Result<ExitCode> {
    crate::model::trainloop::run(&cfg.train, max_steps)?;
    Ok(ExitCode::Ok)
}

#[cfg(not(feature = "model"))]
fn train(_cfg: &Config, _max_steps: Option<u64>) -> Result<ExitCode> {
    Err(Error::Config(ConfigError::Unsupported("this build has no model (feature `model` off)".into())))
}

#[cfg(feature = "model")]
fn recon(input: &std::path::Path, output: &std::path::Path, cfg: &Config) -> Result<ExitCode> {
    crate::recon::run(input, output, cfg)
}

#[cfg(not(feature = "model"))]
fn recon(_i: &std::path::Path, _o: &std::path::Path, _cfg: &Config) -> Result<ExitCode> {
    Err(Error::Config(ConfigError::Unsupported("this build has no model (feature `model` off)".into())))
}

#[cfg(feature = "model")]
fn eval(args: &crate::cli::EvalArgs) -> Result<ExitCode> {
    let rec = crate::mesh::meshio::read_mesh(&args.rec)?;
    let gt = crate::mesh::meshio::read_mesh(&args.gt)?;
    let m = crate::eval::evaluate(&rec, &gt, args.samples);
    if args.json {
        println!("{}", serde_json::to_string(&m).unwrap_or_default());
    } else {
        println!(
            "chamfer x100 {:.4}  IoU {:.4}  F1 {:.4}  normal error {:.4} rad  closed {}  manifold {}  components {}  genus {:?}",
            m.chamfer_x100, m.iou, m.f1, m.normal_error, m.closed, m.manifold, m.components, m.genus
        );
    }
    Ok(ExitCode::Ok)
}

#[cfg(not(feature = "model"))]
fn eval(_args: &crate::cli::EvalArgs) -> Result<ExitCode> {
    Err(Error::Config(ConfigError::Unsupported("this build has no model (feature `model` off)".into())))
}

#[cfg(feature = "model")]
fn scan(args: &crate::cli::ScanArgs) -> Result<ExitCode> {
    use crate::io::ply_writer::{PlyMeshWriter, PlyWriteOptions};
    let cfg = crate::synth::variant(&args.variant)
        .ok_or_else(|| usage("--variant", format!("unknown variant {:?} (none, med, high, sparse, dense)", args.variant)))?;
    let mesh = crate::mesh::meshio::read_mesh(&args.mesh)?;
    let (pts, norm) = crate::synth::scan_mesh(&mesh, &cfg, args.seed);
    let mut w = PlyMeshWriter::create(&args.output, PlyWriteOptions { double_coordinates: true, ..Default::default() })?;
    for p in &pts {
        w.push_vertex(*p, None)?;
    }
    w.finish()?;
    if let Some(m) = &args.normalized_mesh {
        norm.write_ply(m, PlyWriteOptions { double_coordinates: true, ..Default::default() })?;
    }
    tracing::info!(points = pts.len(), variant = %args.variant, "scanned {}", args.mesh.display());
    Ok(ExitCode::Ok)
}

#[cfg(not(feature = "model"))]
fn scan(_args: &crate::cli::ScanArgs) -> Result<ExitCode> {
    Err(Error::Config(ConfigError::Unsupported("this build has no model (feature `model` off)".into())))
}

#[cfg(feature = "model")]
fn synth(args: &crate::cli::SynthArgs, cfg: &Config) -> Result<ExitCode> {
    use crate::io::ply_writer::{PlyMeshWriter, PlyWriteOptions};
    let mk = |e: std::io::Error| Error::Write(crate::error::WriteError::Create { path: args.output.clone(), source: e });
    std::fs::create_dir_all(&args.output).map_err(mk)?;
    // The training run's data: its scan count and variation (`[train]` of the config).
    let t = &cfg.train;
    let scan = crate::synth::scanner::ScanConfig { scans: (5, t.scans_max.max(5)), ..Default::default() };
    let variation = crate::synth::Variation::of_run(t);
    for i in args.start..args.start + args.count {
        let g = crate::synth::generate_with(args.seed, i, &scan, args.queries, variation);
        let pts = args.output.join(format!("sample_{i:06}.ply"));
        let mut w = PlyMeshWriter::create(&pts, PlyWriteOptions { double_coordinates: false, ..Default::default() })?;
        for p in &g.sample.points {
            w.push_vertex(p.map(f64::from), None)?;
        }
        w.finish()?;
        // Queries as text: x y z label (1 = inside).
        let text: String =
            g.sample.queries.iter().zip(&g.sample.labels).map(|(q, l)| format!("{} {} {} {l}\n", q[0], q[1], q[2])).collect();
        let qp = args.output.join(format!("sample_{i:06}_queries.txt"));
        std::fs::write(&qp, text).map_err(|e| Error::Write(crate::error::WriteError::Io { path: qp.clone(), source: e }))?;
        tracing::info!(index = i, points = g.num_points, "wrote {}", pts.display());
    }
    Ok(ExitCode::Ok)
}

#[cfg(not(feature = "model"))]
fn synth(_args: &crate::cli::SynthArgs, _cfg: &Config) -> Result<ExitCode> {
    Err(Error::Config(ConfigError::Unsupported("this build has no model (feature `model` off)".into())))
}
