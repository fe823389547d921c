//! The commands of `mowam-run`, as library functions returning text reports.

pub mod doctor;
pub mod infer;
pub mod inspect;
pub mod run;
