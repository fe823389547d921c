//! Errors from opening a bundle.

use std::{fmt, path::PathBuf};

/// One thing wrong with a bundle, located as precisely as we can.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    /// Where: a file, a manifest key, or a graph tensor (`denoiser.onnx: input x_action`).
    pub at: String,
    /// What is wrong, and what to do about it.
    pub message: String,
}

impl Problem {
    pub(crate) fn new(at: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            at: at.into(),
            message: message.into(),
        }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.at, self.message)
    }
}

/// Why a bundle could not be opened.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BundleError {
    /// The path is not a directory with a manifest.
    #[error("{path}: no bundle here ({why}); a bundle is a directory holding mowam.toml, see docs/bundle-format.md")]
    NotFound {
        /// The path given.
        path: PathBuf,
        /// What was missing.
        why: String,
    },
    /// A file of the bundle could not be read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// `mowam.toml` is not valid TOML or does not have the manifest's shape.
    #[error("{path}: {message}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// The parser's message, which names the key and line.
        message: String,
    },
    /// The bundle was read but breaks the contract; every problem found is listed.
    #[error("bundle {} is invalid ({} problem{}):\n{}", dir.display(), problems.len(),
        if problems.len() == 1 { "" } else { "s" }, list(problems))]
    Invalid {
        /// The bundle directory.
        dir: PathBuf,
        /// Everything found wrong.
        problems: Vec<Problem>,
    },
}

fn list(problems: &[Problem]) -> String {
    problems
        .iter()
        .map(|p| format!("  - {p}"))
        .collect::<Vec<_>>()
        .join("\n")
}
