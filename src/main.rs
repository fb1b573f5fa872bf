//! Thin binary: parse arguments, init logging, run, map errors to exit codes.

use clap::Parser;

// Freed buffers go back to the system instead of staying in per-thread arenas (peak RSS is a
// hard budget, DESIGN.md §3).
#[cfg(feature = "jemalloc")]
#[global_allocator]
static GLOBAL: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

// One arena instead of jemalloc's four per CPU: the workers' encoder and tile buffers come and
// go in turns, and with several arenas the peak was higher (1M block: 414 → 395 MB, the same
// mesh; BENCHMARKS.md). `_RJEM_MALLOC_CONF` still overrides it.
#[cfg(feature = "jemalloc")]
#[allow(non_upper_case_globals, unsafe_code)]
#[unsafe(export_name = "_rjem_malloc_conf")]
static malloc_conf: &[u8; 10] = b"narenas:1\0";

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
