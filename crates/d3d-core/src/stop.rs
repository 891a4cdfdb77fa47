//! Stopping a long run cleanly on SIGINT (Ctrl-C) or SIGTERM (`kill`, Slurm's `scancel`, a
//! preemption or a time limit): the first signal is only recorded ([`StopSignal::requested`]),
//! so the run can stop at its next step with a checkpoint; a second Ctrl-C exits at once with
//! code 130. A SIGINT ignored when the process started (a background job of a non-interactive
//! shell) stays ignored, as other Unix tools leave it.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

pub use signal_hook::consts::{SIGINT, SIGTERM};

/// A stop request: the number of the signal that asked for it, shared with the handlers that
/// [`StopSignal::install`] registers. Clones share the request.
#[derive(Debug, Clone, Default)]
pub struct StopSignal {
    signal: Arc<AtomicUsize>,
}

impl StopSignal {
    /// A request that only [`StopSignal::request`] makes (for libraries and tests).
    pub fn new() -> Self {
        Self::default()
    }

    /// Handlers for SIGINT and SIGTERM that record the signal; once one came, a further
    /// SIGINT ends the process at once (exit code 130).
    pub fn install() -> std::io::Result<Self> {
        let stop = Self::new();
        let armed = Arc::new(AtomicBool::new(false));
        for sig in [SIGINT, SIGTERM] {
            if sig == SIGINT {
                if ignored(SIGINT) {
                    continue;
                }
                // registered first, so it sees the flag as the previous signal left it
                signal_hook::flag::register_conditional_shutdown(
                    SIGINT,
                    exit_code(SIGINT).into(),
                    Arc::clone(&armed),
                )?;
            }
            signal_hook::flag::register(sig, Arc::clone(&armed))?;
            signal_hook::flag::register_usize(sig, Arc::clone(&stop.signal), sig as usize)?;
        }
        Ok(stop)
    }

    /// Asks to stop, as signal `signal` would.
    pub fn request(&self, signal: i32) {
        self.signal.store(signal.max(1) as usize, Ordering::SeqCst);
    }

    /// The signal that asked to stop, if one did.
    pub fn requested(&self) -> Option<i32> {
        match self.signal.load(Ordering::SeqCst) {
            0 => None,
            s => Some(s as i32),
        }
    }
}

/// The exit code of a process a signal stopped, as shells report one it killed: 128 + the
/// signal's number (130 for SIGINT, 143 for SIGTERM).
pub fn exit_code(signal: i32) -> u8 {
    (128 + signal.clamp(1, 127)) as u8
}

/// `SIGINT`, `SIGTERM`, ... (`signal N` for one without a name).
pub fn signal_name(signal: i32) -> String {
    signal_hook::low_level::signal_name(signal)
        .map_or_else(|| format!("signal {signal}"), str::to_string)
}

/// The error of a run stopped by a signal: `message` says where it stopped and what is kept.
/// Front ends exit with [`exit_code`]`(signal)`.
#[derive(Debug, Clone, thiserror::Error)]
#[error("stopped by {}: {message}", signal_name(*signal))]
pub struct Interrupted {
    pub signal: i32,
    pub message: String,
}

/// Whether `signal` is ignored (SIG_IGN) in this process.
#[cfg(unix)]
fn ignored(signal: i32) -> bool {
    // SAFETY: a null new action only reads the current one into `old`.
    unsafe {
        let mut old: libc::sigaction = std::mem::zeroed();
        libc::sigaction(signal, std::ptr::null(), &mut old) == 0
            && old.sa_sigaction == libc::SIG_IGN
    }
}

#[cfg(not(unix))]
fn ignored(_signal: i32) -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_is_shared_by_clones_and_names_its_signal() {
        let stop = StopSignal::new();
        let seen = stop.clone();
        assert_eq!(seen.requested(), None);
        stop.request(SIGTERM);
        assert_eq!(seen.requested(), Some(SIGTERM));
        assert_eq!(exit_code(SIGTERM), 143);
        assert_eq!(exit_code(SIGINT), 130);
        let e = Interrupted {
            signal: SIGINT,
            message: "at step 7".into(),
        };
        assert_eq!(e.to_string(), "stopped by SIGINT: at step 7");
    }
}
