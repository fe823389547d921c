//! What can go wrong while recording or reading a recording back.

use std::{io, path::PathBuf};

/// An error from the recorder, the MCAP writer or the reader.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    /// The recording file could not be created.
    #[error(
        "cannot create recording {}: {source} (check that the directory exists and is writable)",
        path.display()
    )]
    Create {
        /// The file asked for.
        path: PathBuf,
        /// What the operating system said.
        source: io::Error,
    },
    /// The recording file could not be opened for reading.
    #[error("cannot open recording {}: {source}", path.display())]
    Open {
        /// The file asked for.
        path: PathBuf,
        /// What the operating system said.
        source: io::Error,
    },
    /// Writing or syncing the file failed (disk full, device gone, ...).
    #[error("writing recording {} failed: {source}", path.display())]
    Io {
        /// The recording.
        path: PathBuf,
        /// What the operating system said.
        source: io::Error,
    },
    /// The MCAP library refused a write, or found the file damaged beyond its first records.
    #[error("MCAP error in {}: {source}", path.display())]
    Mcap {
        /// The recording.
        path: PathBuf,
        /// The library's error.
        source: mcap::McapError,
    },
    /// The file does not start with the MCAP magic bytes.
    #[error("{} is not an MCAP file (it does not start with the MCAP magic bytes)", path.display())]
    NotMcap {
        /// The file read.
        path: PathBuf,
    },
    /// A message could not be decoded as JSON.
    #[error("message on {topic} in {} is not valid JSON: {source}", path.display())]
    BadMessage {
        /// The recording.
        path: PathBuf,
        /// The message's topic.
        topic: String,
        /// The decoder's error.
        source: serde_json::Error,
    },
    /// A protobuf message could not be decoded (a foreign schema, or damaged bytes).
    #[error("message on {topic} in {} cannot be read: {reason}", path.display())]
    BadProtobuf {
        /// The recording.
        path: PathBuf,
        /// The message's topic.
        topic: String,
        /// What is wrong.
        reason: String,
    },
    /// A message uses an encoding this reader does not decode.
    #[error(
        "topic {topic} in {} uses message encoding {encoding:?}; only \"protobuf\" (mowam's schemas) and \"json\" are read back",
        path.display()
    )]
    UnsupportedEncoding {
        /// The recording.
        path: PathBuf,
        /// The channel's topic.
        topic: String,
        /// The channel's message encoding.
        encoding: String,
    },
    /// The writer thread panicked, so the file may lack its summary and index.
    #[error(
        "the recorder's writer thread panicked; {} may lack its index (read it with read_back)",
        path.display()
    )]
    WriterPanicked {
        /// The recording.
        path: PathBuf,
    },
    /// An action wider than a hot-path record holds.
    #[error("an action of {len} values does not fit a recorded action (at most {max})")]
    ActionTooWide {
        /// The action's length.
        len: usize,
        /// [`crate::record::MAX_ACTION_DIM`].
        max: usize,
    },
    /// The live view's server could not start.
    #[error("cannot start the live view on {addr}: {reason}")]
    Live {
        /// The address asked for.
        addr: String,
        /// What went wrong, and what to do.
        reason: String,
    },
    /// The SIGINT/SIGTERM handler could not be installed.
    #[error("cannot install the interrupt handler: {0}")]
    Signal(#[source] io::Error),
}
