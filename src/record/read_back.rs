//! Reading a recording back, including one cut short by a crash.
//!
//! A finished file ends with a summary, a footer and the closing magic bytes; a killed run's file
//! ends wherever its last flush left it, possibly inside a half-written chunk. The reader scans
//! the file from the start (`mcap::MessageStream` with `Options::IgnoreEndMagic`, so the missing
//! end is not an error) and stops at the first record that cannot be read, keeping everything
//! before it.

use std::{collections::BTreeMap, path::Path};

use serde_json::Value;

use super::RecordError;

/// A recording as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// Every readable message, in file order.
    pub messages: Vec<RecordedMessage>,
    /// The channels seen, by topic.
    pub channels: BTreeMap<String, ChannelInfo>,
    /// Whether the file was finished (summary, footer and end magic present and readable).
    pub complete: bool,
    /// Why reading stopped early, for a file cut short; `None` when it read to the end.
    pub stopped_early: Option<String>,
}

/// One message as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// The channel's topic.
    pub topic: String,
    /// MCAP log time: the record's run-clock time, ns.
    pub log_time: u64,
    /// The decoded JSON body.
    pub data: Value,
}

/// A channel's encodings and schema.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// Message encoding (`json`).
    pub message_encoding: String,
    /// Schema name, e.g. `foxglove.RawImage`.
    pub schema_name: String,
    /// Schema encoding (`jsonschema`).
    pub schema_encoding: String,
    /// The schema itself.
    pub schema: Vec<u8>,
}

/// Reads every message of a recording as `(topic, log_time, JSON body)`, tolerating a file
/// whose end was lost to a crash. See [`read_recording`] for the details.
pub fn read_back(path: &Path) -> Result<Vec<(String, u64, Value)>, RecordError> {
    Ok(read_recording(path)?
        .messages
        .into_iter()
        .map(|m| (m.topic, m.log_time, m.data))
        .collect())
}

/// Reads a recording, finished or cut short.
///
/// Fails only when the file cannot be opened, does not start like an MCAP file, or holds a
/// message that is not JSON; a file that ends early (or is empty) yields what it holds.
pub fn read_recording(path: &Path) -> Result<Recording, RecordError> {
    let buf = std::fs::read(path).map_err(|source| RecordError::Open {
        path: path.to_owned(),
        source,
    })?;
    let mut recording = Recording {
        messages: Vec::new(),
        channels: BTreeMap::new(),
        complete: false,
        stopped_early: None,
    };
    if buf.len() < mcap::MAGIC.len() {
        // Killed before the first flush reached the disk: nothing, but not a foreign file.
        if mcap::MAGIC.starts_with(&buf) {
            recording.stopped_early = Some(format!("file is only {} bytes", buf.len()));
            return Ok(recording);
        }
        return Err(RecordError::NotMcap {
            path: path.to_owned(),
        });
    }
    if !buf.starts_with(mcap::MAGIC) {
        return Err(RecordError::NotMcap {
            path: path.to_owned(),
        });
    }

    let stream =
        mcap::MessageStream::new_with_options(&buf, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|source| RecordError::Mcap {
                path: path.to_owned(),
                source,
            })?;
    for item in stream {
        let message = match item {
            Ok(m) => m,
            Err(e) => {
                recording.stopped_early = Some(e.to_string());
                break;
            }
        };
        let channel = &message.channel;
        if !recording.channels.contains_key(&channel.topic) {
            recording
                .channels
                .insert(channel.topic.clone(), channel_info(channel));
        }
        if channel.message_encoding != "json" {
            return Err(RecordError::UnsupportedEncoding {
                path: path.to_owned(),
                topic: channel.topic.clone(),
                encoding: channel.message_encoding.clone(),
            });
        }
        let data =
            serde_json::from_slice(&message.data).map_err(|source| RecordError::BadMessage {
                path: path.to_owned(),
                topic: channel.topic.clone(),
                source,
            })?;
        recording.messages.push(RecordedMessage {
            topic: channel.topic.clone(),
            log_time: message.log_time,
            data,
        });
    }

    // The summary also names channels that never got a message.
    if recording.stopped_early.is_none() && buf.ends_with(mcap::MAGIC) {
        if let Ok(Some(summary)) = mcap::Summary::read(&buf) {
            recording.complete = true;
            for channel in summary.channels.values() {
                recording
                    .channels
                    .entry(channel.topic.clone())
                    .or_insert_with(|| channel_info(channel));
            }
        }
    }
    Ok(recording)
}

fn channel_info(channel: &mcap::Channel<'_>) -> ChannelInfo {
    let (schema_name, schema_encoding, schema) = match &channel.schema {
        Some(s) => (s.name.clone(), s.encoding.clone(), s.data.to_vec()),
        None => Default::default(),
    };
    ChannelInfo {
        message_encoding: channel.message_encoding.clone(),
        schema_name,
        schema_encoding,
        schema,
    }
}
