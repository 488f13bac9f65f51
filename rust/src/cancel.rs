//! Stopping engine calls early when the user interrupts (Ctrl-C in Python).
//!
//! The binding releases the GIL while the engine runs, so Python cannot deliver `SIGINT` until the
//! call returns: a 1M-hypothesis RANSAC on noise took a minute to notice Ctrl-C. The binding now
//! watches for signals while it waits and, on one, calls [`request_stop`]; the engine's long loops
//! call [`check`] (or [`stop_requested`] inside parallel work) between steps and return
//! [`EngineError::Interrupted`]. One flag for the process: Ctrl-C stops every call in flight, as a
//! user pressing it expects. Nothing here knows about Python.

use std::sync::atomic::{AtomicBool, Ordering};

use crate::EngineError;

static STOP: AtomicBool = AtomicBool::new(false);

/// Asks every engine call in flight to stop at its next check.
pub fn request_stop() {
    STOP.store(true, Ordering::SeqCst);
}

/// Clears the request (the caller that made it, once its call has returned).
pub fn clear_stop() {
    STOP.store(false, Ordering::SeqCst);
}

/// Whether a stop was requested (cheap: one relaxed load).
#[inline]
pub fn stop_requested() -> bool {
    STOP.load(Ordering::Relaxed)
}

/// `Err(EngineError::Interrupted)` when a stop was requested.
#[inline]
pub fn check() -> Result<(), EngineError> {
    if stop_requested() {
        Err(EngineError::Interrupted)
    } else {
        Ok(())
    }
}
