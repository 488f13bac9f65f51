//! Stopping an engine call early when the user interrupts it (Ctrl-C in Python).
//!
//! The binding releases the GIL while the engine runs, so Python cannot deliver `SIGINT` until the
//! call returns: a 10M-hypothesis RANSAC on noise took a minute to notice Ctrl-C. The binding now
//! runs a long call on a thread of its own, with a stop flag of that call's own
//! ([`with_stop_flag`]), watches for signals while it waits and, on one, sets the flag. The
//! engine's long loops check it between steps ([`check`]) and return
//! [`EngineError::Interrupted`]; parallel work gets it as a [`Stop`] taken on the call's thread
//! (rayon's threads do not see that thread's flag).
//!
//! A flag belongs to one call and is never cleared while the call runs, so every check of a call
//! reads the same answer once it is set (work skipped on the request is never taken for work
//! done), and a call in another thread is never stopped by this one's interrupt. Calls without a
//! flag (short ones, which the binding runs inline, and any Rust caller) never stop. Nothing here
//! knows about Python.

use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use crate::EngineError;

thread_local! {
    static CURRENT: RefCell<Option<Arc<AtomicBool>>> = const { RefCell::new(None) };
}

/// Runs `work` with `flag` as this thread's stop request (the previous one restored after).
pub fn with_stop_flag<T>(flag: Arc<AtomicBool>, work: impl FnOnce() -> T) -> T {
    struct Restore(Option<Arc<AtomicBool>>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let previous = self.0.take();
            CURRENT.with(|current| *current.borrow_mut() = previous);
        }
    }
    let _restore = Restore(CURRENT.with(|current| current.replace(Some(flag))));
    work()
}

/// The stop request of the call running on this thread, to hand to parallel work.
#[derive(Debug, Clone, Default)]
pub struct Stop(Option<Arc<AtomicBool>>);

impl Stop {
    /// This thread's request (none outside [`with_stop_flag`]).
    pub fn current() -> Stop {
        Stop(CURRENT.with(|current| current.borrow().clone()))
    }

    /// Whether the call was asked to stop (one relaxed load).
    #[inline]
    pub fn requested(&self) -> bool {
        self.0.as_ref().is_some_and(|flag| flag.load(Ordering::Relaxed))
    }

    /// `Err(EngineError::Interrupted)` once the call was asked to stop.
    #[inline]
    pub fn check(&self) -> Result<(), EngineError> {
        if self.requested() {
            Err(EngineError::Interrupted)
        } else {
            Ok(())
        }
    }
}

/// [`Stop::check`] of this thread's call.
pub fn check() -> Result<(), EngineError> {
    Stop::current().check()
}

/// [`Stop::requested`] of this thread's call.
pub fn stop_requested() -> bool {
    Stop::current().requested()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flag_belongs_to_its_call_and_thread() {
        assert!(check().is_ok());
        let flag = Arc::new(AtomicBool::new(false));
        with_stop_flag(flag.clone(), || {
            assert!(check().is_ok());
            let handed = Stop::current();
            flag.store(true, Ordering::SeqCst);
            assert_eq!(check(), Err(EngineError::Interrupted));
            // Another thread (a rayon worker, another call) does not see this thread's flag,
            // only the Stop handed to it.
            std::thread::scope(|s| {
                s.spawn(|| {
                    assert!(check().is_ok());
                    assert!(handed.requested());
                });
            });
        });
        assert!(check().is_ok(), "restored after the call");
    }
}
