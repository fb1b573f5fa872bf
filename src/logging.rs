//! Logging through `tracing` to stderr: human lines by default, JSON lines on request.

use crate::cli::LogFormat;

/// Installs the global subscriber. Level: info, raised by `-v`, lowered by `-q`; `RUST_LOG`
/// overrides both.
pub fn init(format: LogFormat, verbose: u8, quiet: u8) {
    let level = match (verbose as i32) - (quiet as i32) {
        i32::MIN..=-2 => "error",
        -1 => "warn",
        0 => "info",
        1 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_env("RUST_LOG").unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false);
    let _ = match format {
        LogFormat::Human => builder.try_init(),
        LogFormat::Json => builder.json().flatten_event(true).try_init(),
    };
}
