//! Ctrl-C and SIGTERM as a flag the run loop polls, so a stopped run still finishes its file.

use std::sync::{
    atomic::{AtomicBool, Ordering},
    Arc, Mutex, OnceLock,
};

use signal_hook::consts::signal::{SIGINT, SIGTERM};

use super::RecordError;

/// Set by the first SIGINT/SIGTERM once any handler of this module is installed; read by
/// [`interrupted`] wherever a long computation can stop early (between denoising steps).
static PROCESS_FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();

/// The flag [`interrupt_flag`] hands out, installed once per process.
static SHARED: Mutex<Option<Arc<AtomicBool>>> = Mutex::new(None);

/// Installs SIGINT and SIGTERM handlers and returns the flag they set.
///
/// The run loop polls the flag (`flag.load(Ordering::Relaxed)`) once per step; when it is set it
/// leaves the loop and calls [`Recorder::finish`](super::Recorder::finish). A second signal while
/// the flag is already set exits at once with status 128 + signal (130 for Ctrl-C), for a
/// shutdown that hangs; the recording then keeps what its last flush wrote. Each call installs
/// another pair of handlers with a flag of its own.
pub fn install_interrupt_flag() -> Result<Arc<AtomicBool>, RecordError> {
    let flag = Arc::new(AtomicBool::new(false));
    let process = process_flag();
    for signal in [SIGINT, SIGTERM] {
        // Registered before the setter, so it sees the flag as it was before this signal.
        signal_hook::flag::register_conditional_shutdown(signal, 128 + signal, Arc::clone(&flag))
            .map_err(RecordError::Signal)?;
        signal_hook::flag::register(signal, Arc::clone(&flag)).map_err(RecordError::Signal)?;
        signal_hook::flag::register(signal, Arc::clone(process)).map_err(RecordError::Signal)?;
    }
    Ok(flag)
}

/// The process's one interrupt flag for commands that stop between units of work (eval
/// episodes, collected episodes, profiled chunks): handlers are installed at the first call,
/// later calls return the same flag.
pub fn interrupt_flag() -> Result<Arc<AtomicBool>, RecordError> {
    let mut shared = SHARED.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(f) = shared.as_ref() {
        return Ok(Arc::clone(f));
    }
    let f = install_interrupt_flag()?;
    *shared = Some(Arc::clone(&f));
    Ok(f)
}

fn process_flag() -> &'static Arc<AtomicBool> {
    PROCESS_FLAG.get_or_init(|| Arc::new(AtomicBool::new(false)))
}

/// Whether SIGINT or SIGTERM arrived since a handler was installed ([`install_interrupt_flag`]
/// or [`interrupt_flag`]); always false in a process that installed none.
pub fn interrupted() -> bool {
    PROCESS_FLAG
        .get()
        .is_some_and(|f| f.load(Ordering::Relaxed))
}
