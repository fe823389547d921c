//! The commands of `mowam-run`, as library functions returning text reports.

pub mod cameras;
pub mod collect;
pub mod doctor;
#[cfg(unix)]
pub mod emulate;
pub mod engines;
pub mod eval;
pub mod eval_dump;
pub mod eval_select;
pub mod export_lerobot;
pub mod infer;
pub mod inspect;
pub mod placement;
pub mod profile;
pub mod replay;
pub mod run;
pub mod serve;

use crate::{
    bundle::{Bundle, Language},
    policy::PolicyError,
};

/// The language embedding and text of `instruction`, or of the bundle's first instruction.
pub(crate) fn instruction_language(
    bundle: &Bundle,
    instruction: Option<&str>,
) -> Result<(Language, String), PolicyError> {
    let found = match instruction {
        Some(t) => bundle.instruction(t).ok_or_else(|| {
            PolicyError::Request(format!(
                "instruction {t:?} is not in the bundle; it lists: {}",
                bundle.instruction_list()
            ))
        })?,
        None => bundle.instructions.first().ok_or_else(|| {
            PolicyError::Request("the bundle lists no instructions; pass --instruction".into())
        })?,
    };
    Ok((found.language.clone(), found.text.clone()))
}
