//! SIGINT / SIGTERM: the handler only records the signal; long stages poll [`pending`] between
//! units of work (tiles, the stitch, the write) and stop cleanly — finished tile files are kept,
//! nothing is written at the output path. SIGINT maps to exit 130, SIGTERM (a scheduler's
//! pre-emption) to 75 "retry". The second unsafe place of the crate (with `io/mmap.rs`).

use std::sync::atomic::{AtomicI32, Ordering};

static PENDING: AtomicI32 = AtomicI32::new(0);

extern "C" fn record(sig: libc::c_int) {
    // Async-signal-safe: one atomic store.
    PENDING.store(sig, Ordering::SeqCst);
}

/// Installs the handlers (idempotent).
#[allow(unsafe_code)]
pub fn install() {
    let handler = record as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: `record` only performs an atomic store, which is async-signal-safe; `signal` is
    // called with valid signal numbers and a valid handler address.
    unsafe {
        libc::signal(libc::SIGINT, handler);
        libc::signal(libc::SIGTERM, handler);
    }
}

/// The signal received, if any.
pub fn pending() -> Option<i32> {
    match PENDING.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// The error for a received signal: interrupted (130) or pre-empted (75).
pub fn check() -> Result<(), crate::error::Error> {
    match pending() {
        None => Ok(()),
        Some(s) if s == libc::SIGTERM => Err(crate::error::Error::Preempted),
        Some(_) => Err(crate::error::Error::Interrupted),
    }
}
