//! Recording a run to an MCAP file that Foxglove opens (`--record FILE.mcap`).
//!
//! ```text
//!  control thread ──Action/Safety/Link (fixed-size)──┐
//!  observation thread ──Observation (+ images)───────┤ RecordSender::try_record
//!  policy thread ──Chunk─────────────────────────────┤ (bounded channel, never blocks;
//!  run loop ──Log/Summary────────────────────────────┘  a full channel counts a drop)
//!                                                    ▼
//!                          writer thread: JSON per topic ─► mcap::Writer (zstd chunks)
//!                          every flush_interval: end chunk, flush, fsync
//! ```
//!
//! A crash or `kill -9` loses at most the last `flush_interval` (1 s by default): everything
//! before the last flush is whole chunks on disk, and [`read_back`] reads such a file without
//! its footer. Ctrl-C sets the flag from [`install_interrupt_flag`]; the run loop polls it and
//! calls [`Recorder::finish`], which writes the summary and index.
//!
//! Times are the run clock (monotonic ns since the run started), used as MCAP log and publish
//! time; the wall-clock start is in the `mowam.run` metadata record (`started_unix_ns`).
//! Topics and schemas are listed in [`topics`].

#![warn(missing_docs)]

mod encode;
mod error;
mod interrupt;
mod live;
mod proto;
mod read_back;
mod records;
mod sender;
mod view;
mod writer;

pub use encode::topics;
pub use error::RecordError;
pub use interrupt::{install_interrupt_flag, interrupt_flag, interrupted};
pub use live::DEFAULT_LIVE_ADDR;
pub use read_back::{read_back, read_recording, ChannelInfo, RecordedMessage, Recording};
pub use records::{
    ActionSource, ChunkInput, Images, LinkEvent, LogLevel, Record, SafetyKind, MAX_ACTION_DIM,
};
pub use sender::RecordSender;
pub use writer::{RecordOptions, RecordStats, Recorder, RECORDING_FORMAT};
