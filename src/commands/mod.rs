//! The commands of `mowam-run`, as library functions returning text reports.

pub mod collect;
pub mod doctor;
#[cfg(unix)]
pub mod emulate;
pub mod eval;
pub mod infer;
pub mod inspect;
pub mod run;
#[cfg(unix)]
pub mod run_serial;
