//! Ctrl-C and SIGTERM as a flag the run loop polls, so a stopped run still finishes its file.

use std::sync::{atomic::AtomicBool, Arc};

use signal_hook::consts::signal::{SIGINT, SIGTERM};

use super::RecordError;

/// Installs SIGINT and SIGTERM handlers and returns the flag they set.
///
/// The run loop polls the flag (`flag.load(Ordering::Relaxed)`) once per step; when it is set it
/// leaves the loop and calls [`Recorder::finish`](super::Recorder::finish). A second signal while
/// the flag is already set exits at once with status 128 + signal (130 for Ctrl-C), for a
/// shutdown that hangs; the recording then keeps what its last flush wrote. Each call installs
/// another pair of handlers with a flag of its own.
pub fn install_interrupt_flag() -> Result<Arc<AtomicBool>, RecordError> {
    let flag = Arc::new(AtomicBool::new(false));
    for signal in [SIGINT, SIGTERM] {
        // Registered before the setter, so it sees the flag as it was before this signal.
        signal_hook::flag::register_conditional_shutdown(signal, 128 + signal, Arc::clone(&flag))
            .map_err(RecordError::Signal)?;
        signal_hook::flag::register(signal, Arc::clone(&flag)).map_err(RecordError::Signal)?;
    }
    Ok(flag)
}
