//! Thin binary: parse arguments, init logging, run, map errors to exit codes.

use clap::Parser;

// Freed buffers go back to the system instead of staying in per-thread arenas (peak RSS is a
// hard budget, DESIGN.md §3).
#[cfg(feature = "jemalloc")]
#[global_allocator]
static GLOBAL: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

// One arena instead of jemalloc's four per CPU: the workers' encoder and tile buffers come and
// go in turns, and with several arenas the peak was higher (1M block: 414 → 395 MB, the same
// mesh; BENCHMARKS.md). Freed pages go back after a second instead of jemalloc's ten: the
// stitch of a large scan frees owner tiles, cores and decoded tile files several times a
// second, and what ten seconds of that retained set its peak (the 50M block's stitch alone:
// 213.8 MB with ten seconds, 194.0 MB with one, 162.5 MB with none but 1.9x the time; the 1M
// block's: 174.3 / 164.1 / 147.8 MB; BENCHMARKS.md, session 25). `_RJEM_MALLOC_CONF` still
// overrides it.
#[cfg(feature = "jemalloc")]
#[allow(non_upper_case_globals, unsafe_code)]
#[unsafe(export_name = "_rjem_malloc_conf")]
static malloc_conf: &[u8; 30] = b"narenas:1,dirty_decay_ms:1000\0";

fn main() -> std::process::ExitCode {
    let cli = match ppsurf_stream::cli::Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 64 } else { 0 };
            let _ = e.print();
            return std::process::ExitCode::from(code);
        }
    };
    ppsurf_stream::logging::init(cli.global.log_format, cli.global.verbose, cli.global.quiet);
    match ppsurf_stream::app::run(cli) {
        Ok(code) => std::process::ExitCode::from(code as u8),
        Err(e) => {
            tracing::error!("{e}");
            std::process::ExitCode::from(e.exit_code() as u8)
        }
    }
}
