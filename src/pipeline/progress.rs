//! Progress of a long run: a bar with ETA on a terminal, a log line every few seconds otherwise
//! (cron), and, with `--progress FILE`, one JSON object per line for monitoring
//! (`{"phase","done","of","elapsed_secs","eta_secs","unix_secs"}`; the last line has phase
//! `"done"` or `"failed"`).

use std::io::Write;
use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::error::WriteError;

struct Phase {
    name: String,
    total: u64,
    done: u64,
    start: Instant,
    last_log: Instant,
}

/// The progress reporter of one run (shared by its threads).
pub struct Progress {
    file: Option<Mutex<std::fs::File>>,
    path: Option<std::path::PathBuf>,
    bar: Option<indicatif::ProgressBar>,
    phase: Mutex<Phase>,
    t0: Instant,
    log_every: Duration,
}

impl Progress {
    /// Reports nothing but the periodic log lines.
    pub fn quiet() -> Progress {
        Progress::build(None, None, false)
    }

    /// `file`: JSON lines appended there (created if missing). `bar`: draw a bar on stderr
    /// (callers pass whether stderr is a terminal and human logs are on).
    pub fn new(file: Option<&Path>, bar: bool) -> Result<Progress, WriteError> {
        let f = match file {
            Some(p) => Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(p)
                    .map_err(|e| WriteError::Create { path: p.to_path_buf(), source: e })?,
            ),
            None => None,
        };
        Ok(Progress::build(f, file.map(Path::to_path_buf), bar))
    }

    fn build(file: Option<std::fs::File>, path: Option<std::path::PathBuf>, bar: bool) -> Progress {
        let now = Instant::now();
        let bar = bar.then(|| {
            let b = indicatif::ProgressBar::new(0);
            if let Ok(style) = indicatif::ProgressStyle::with_template("{msg:>8} [{bar:40}] {pos}/{len} {elapsed_precise} ETA {eta}") {
                b.set_style(style.progress_chars("=> "));
            }
            b
        });
        Progress {
            file: file.map(Mutex::new),
            path,
            bar,
            phase: Mutex::new(Phase { name: String::new(), total: 0, done: 0, start: now, last_log: now }),
            t0: now,
            log_every: Duration::from_secs(5),
        }
    }

    fn line(&self, ph: &Phase) {
        let Some(f) = &self.file else { return };
        let el = ph.start.elapsed().as_secs_f64();
        let eta = if ph.done > 0 && ph.total >= ph.done { el / ph.done as f64 * (ph.total - ph.done) as f64 } else { f64::NAN };
        let unix = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        let v = serde_json::json!({
            "phase": ph.name, "done": ph.done, "of": ph.total,
            "elapsed_secs": (self.t0.elapsed().as_secs_f64() * 1000.0).round() / 1000.0,
            "eta_secs": if eta.is_finite() { serde_json::json!((eta * 10.0).round() / 10.0) } else { serde_json::Value::Null },
            "unix_secs": (unix * 1000.0).round() / 1000.0,
        });
        let mut f = f.lock().unwrap_or_else(|e| e.into_inner());
        // Progress is advisory: a full disk must not fail the run here (the run's own writes
        // report it).
        if writeln!(f, "{v}").and_then(|_| f.flush()).is_err() {
            tracing::debug!(path = ?self.path, "cannot append to the progress file");
        }
    }

    /// Starts a phase of `total` items.
    pub fn phase(&self, name: &str, total: u64) {
        let mut ph = self.phase.lock().unwrap_or_else(|e| e.into_inner());
        let now = Instant::now();
        *ph = Phase { name: name.into(), total, done: 0, start: now, last_log: now };
        if let Some(b) = &self.bar {
            b.reset();
            b.set_length(total);
            b.set_position(0);
            b.set_message(name.to_string());
        }
        self.line(&ph);
    }

    /// `n` more items of the current phase are done.
    pub fn advance(&self, n: u64) {
        let mut ph = self.phase.lock().unwrap_or_else(|e| e.into_inner());
        ph.done += n;
        if let Some(b) = &self.bar {
            b.set_position(ph.done);
        } else if ph.last_log.elapsed() >= self.log_every || ph.done == ph.total {
            ph.last_log = Instant::now();
            let el = ph.start.elapsed().as_secs_f64();
            let eta = if ph.done > 0 { el / ph.done as f64 * ph.total.saturating_sub(ph.done) as f64 } else { 0.0 };
            tracing::info!(phase = %ph.name, done = ph.done, of = ph.total, elapsed_secs = el.round(), eta_secs = eta.round(), "progress");
        }
        self.line(&ph);
    }

    /// The run ended (`ok` or not): the last JSON line, the bar cleared.
    pub fn finish(&self, ok: bool) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
        let mut ph = self.phase.lock().unwrap_or_else(|e| e.into_inner());
        ph.name = if ok { "done" } else { "failed" }.into();
        self.line(&ph);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_lines_carry_phase_counts_and_the_end() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("progress.jsonl");
        let pr = Progress::new(Some(&p), false).unwrap();
        pr.phase("tiles", 3);
        pr.advance(1);
        pr.advance(2);
        pr.finish(true);
        let lines: Vec<serde_json::Value> =
            std::fs::read_to_string(&p).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 4);
        assert_eq!(lines[0]["phase"], "tiles");
        assert_eq!(lines[0]["of"], 3);
        assert_eq!(lines[2]["done"], 3);
        assert_eq!(lines[2]["eta_secs"], 0.0);
        assert_eq!(lines[3]["phase"], "done");
    }
}
