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
    /// MCAP metadata records by name (`mowam.run`: version, start time, recording format;
    /// `mowam.policy`: what `replay` needs).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

impl Recording {
    /// The recording format (`mowam.run` metadata `recording_format`): 2 for protobuf
    /// messages; 1 for the JSON recordings before it, which do not say.
    pub fn format(&self) -> u32 {
        self.metadata
            .get("mowam.run")
            .and_then(|m| m.get("recording_format"))
            .and_then(|v| v.parse().ok())
            .unwrap_or(1)
    }
}

/// One message as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// The channel's topic.
    pub topic: String,
    /// MCAP log time: the record's run-clock time, ns.
    pub log_time: u64,
    /// The message as JSON (protobuf messages decoded into it; see the module docs).
    pub data: Value,
}

/// A channel's encodings and schema.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// Message encoding (`protobuf`; `json` in recordings before format 2).
    pub message_encoding: String,
    /// Schema name, e.g. `foxglove.RawImage`.
    pub schema_name: String,
    /// Schema encoding (`protobuf`: a `FileDescriptorSet`; `jsonschema` before format 2).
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

/// Reads a recording, finished or cut short, giving every message as JSON: protobuf messages
/// (recording format 2) decoded into the JSON the format 1 (JSON) recordings hold, which are
/// read as they are.
///
/// Fails only when the file cannot be opened, does not start like an MCAP file, or holds a
/// message that cannot be decoded; a file that ends early (or is empty) yields what it holds.
pub fn read_recording(path: &Path) -> Result<Recording, RecordError> {
    let open_err = |source| RecordError::Open {
        path: path.to_owned(),
        source,
    };
    // Only a regular file of a sane size: /dev/zero or a FIFO would be read for ever.
    let meta = std::fs::metadata(path).map_err(open_err)?;
    if !meta.is_file() {
        return Err(open_err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file; a recording is an .mcap file",
        )));
    }
    if meta.len() > MAX_FILE_BYTES {
        return Err(open_err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!(
                "{} GiB, more than the {} GiB this reader loads; split the run into shorter recordings",
                meta.len() >> 30,
                MAX_FILE_BYTES >> 30
            ),
        )));
    }
    let buf = std::fs::read(path).map_err(open_err)?;
    let mut recording = Recording {
        messages: Vec::new(),
        channels: BTreeMap::new(),
        complete: false,
        stopped_early: None,
        metadata: BTreeMap::new(),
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

    // Hand the MCAP reader only records whose sizes are sane, and cap every record it
    // buffers: a damaged size field must stop the reading there, not ask for terabytes.
    let (end, damage) = sane_prefix(&buf, &mut recording.metadata);
    let mut reader = mcap::sans_io::MessageReader::new_with_options(
        mcap::sans_io::LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_record_length_limit(MAX_RECORD),
    );
    let mut rest = &buf[..end];
    loop {
        let message = match reader.next_event() {
            None => break,
            Some(Err(e)) => {
                recording.stopped_early = Some(e.to_string());
                break;
            }
            Some(Ok(mcap::sans_io::MessageReadEvent::ReadRequest(n))) => {
                let take = n.min(rest.len());
                if take == 0 {
                    // The reader wants more than the file (or its sane part) holds.
                    recording.stopped_early = Some(damage.clone().unwrap_or_else(|| {
                        "the file ends inside a record: it was cut short".into()
                    }));
                    break;
                }
                reader.insert(take).copy_from_slice(&rest[..take]);
                reader.notify_read(take);
                rest = &rest[take..];
                continue;
            }
            Some(Ok(mcap::sans_io::MessageReadEvent::Message(m))) => m,
        };
        let channel = &message.channel;
        if !recording.channels.contains_key(&channel.topic) {
            recording
                .channels
                .insert(channel.topic.clone(), channel_info(channel));
        }
        let data = match channel.message_encoding.as_str() {
            "protobuf" => {
                let schema = channel.schema.as_ref().map_or("", |s| s.name.as_str());
                super::view::protobuf_to_json(schema, &message.data).map_err(|reason| {
                    RecordError::BadProtobuf {
                        path: path.to_owned(),
                        topic: channel.topic.clone(),
                        reason,
                    }
                })?
            }
            // Recordings before format 2.
            "json" => {
                serde_json::from_slice(&message.data).map_err(|source| RecordError::BadMessage {
                    path: path.to_owned(),
                    topic: channel.topic.clone(),
                    source,
                })?
            }
            other => {
                return Err(RecordError::UnsupportedEncoding {
                    path: path.to_owned(),
                    topic: channel.topic.clone(),
                    encoding: other.to_owned(),
                })
            }
        };
        recording.messages.push(RecordedMessage {
            topic: channel.topic.clone(),
            log_time: message.log_time,
            data,
        });
    }

    // The summary also names channels that never got a message.
    if recording.stopped_early.is_none() && end == buf.len() && buf.ends_with(mcap::MAGIC) {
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

/// The most a chunk may hold uncompressed: the writer's chunks are about 1 MiB; anything
/// far beyond is a damaged size field.
const MAX_CHUNK: u64 = 256 << 20;

/// The largest recording file read (it is read into memory whole).
const MAX_FILE_BYTES: u64 = 16 << 30;

/// The largest record the reader buffers (an image message is a few MiB at most).
const MAX_RECORD: usize = 256 << 20;

/// How much of `buf` holds whole top-level records with sane sizes (after the start magic),
/// and why the scan stopped short, if it did. Each record is `opcode: u8, length: u64 LE,
/// body`; a chunk's body starts with its start and end times (u64 each) and its
/// uncompressed size (u64), which must be at most [`MAX_CHUNK`].
fn sane_prefix(
    buf: &[u8],
    metadata: &mut BTreeMap<String, BTreeMap<String, String>>,
) -> (usize, Option<String>) {
    let mut at = mcap::MAGIC.len();
    while at < buf.len() {
        let rest = &buf[at..];
        if rest == mcap::MAGIC {
            return (buf.len(), None); // the end magic
        }
        let Some(header) = rest.get(..9) else {
            return (at, None); // torn inside a record header: the reader reports the cut
        };
        let opcode = header[0];
        let len = u64::from_le_bytes(header[1..9].try_into().unwrap_or([0xff; 8]));
        let body_len = usize::try_from(len).unwrap_or(usize::MAX);
        // A record cut short by the end of the file is the torn tail of a crashed run: the
        // reader keeps what of it can be read (a chunk is decompressed as far as it goes).
        let body = rest.get(9..).unwrap_or_default();
        let cut = body.len() < body_len;
        let body = &body[..body_len.min(body.len())];
        if opcode == mcap::records::op::CHUNK {
            let uncompressed = body
                .get(16..24)
                .and_then(|b| b.try_into().ok())
                .map(u64::from_le_bytes);
            match uncompressed {
                Some(n) if n <= MAX_CHUNK => {}
                Some(n) => {
                    return (
                        at,
                        Some(format!(
                            "a chunk at byte {at} claims {n} bytes uncompressed (at most {MAX_CHUNK} are written): the file is damaged there"
                        )),
                    )
                }
                None if cut => return (at, None),
                None => return (at, Some(format!("a chunk at byte {at} is too short"))),
            }
        }
        if cut {
            return (buf.len(), None);
        }
        if opcode == mcap::records::op::METADATA {
            if let Ok(mcap::records::Record::Metadata(m)) = mcap::parse_record(opcode, body) {
                metadata.insert(m.name, m.metadata);
            }
        }
        at += 9 + body_len;
        if opcode == mcap::records::op::FOOTER {
            // Only the end magic may follow the footer.
            return (buf.len().min(at + mcap::MAGIC.len()), None);
        }
    }
    (buf.len(), None)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::{ActionSource, Record, RecordOptions, Recorder};

    fn recording(dir: &Path) -> Vec<u8> {
        let path = dir.join("r.mcap");
        let recorder = Recorder::create(&path, RecordOptions::default()).unwrap();
        let sender = recorder.sender();
        for step in 0..50u64 {
            let a = Record::action(step, step * 1000, &[0.5; 7], ActionSource::Hold).unwrap();
            let _ = sender.try_record(a);
        }
        recorder.finish().unwrap();
        std::fs::read(&path).unwrap()
    }

    /// Byte offset of the first chunk record.
    fn first_chunk(buf: &[u8]) -> usize {
        let mut at = mcap::MAGIC.len();
        while buf[at] != mcap::records::op::CHUNK {
            let len = u64::from_le_bytes(buf[at + 1..at + 9].try_into().unwrap());
            at += 9 + len as usize;
        }
        at
    }

    #[test]
    fn a_chunk_claiming_terabytes_stops_the_reading_there() {
        let dir = tempfile::tempdir().unwrap();
        let mut buf = recording(dir.path());
        let whole = {
            std::fs::write(dir.path().join("ok.mcap"), &buf).unwrap();
            read_recording(&dir.path().join("ok.mcap")).unwrap()
        };
        assert!(whole.complete && whole.messages.len() >= 50);
        let at = first_chunk(&buf);
        // The uncompressed size sits after the opcode, the length and two u64 times.
        buf[at + 9 + 16..at + 9 + 24].copy_from_slice(&(5u64 << 40).to_le_bytes());
        let path = dir.path().join("bad.mcap");
        std::fs::write(&path, &buf).unwrap();
        let read = read_recording(&path).unwrap();
        assert!(!read.complete);
        let why = read.stopped_early.unwrap();
        assert!(
            why.contains("damaged") && why.contains("uncompressed"),
            "{why}"
        );
    }

    #[test]
    fn a_record_length_claiming_exabytes_is_refused_not_allocated() {
        let dir = tempfile::tempdir().unwrap();
        let mut buf = recording(dir.path());
        let at = first_chunk(&buf);
        // The chunk record's own length: far beyond the file.
        buf[at + 1..at + 9].copy_from_slice(&(1u64 << 62).to_le_bytes());
        let path = dir.path().join("bad.mcap");
        std::fs::write(&path, &buf).unwrap();
        let read = read_recording(&path).unwrap();
        assert!(!read.complete && read.stopped_early.is_some(), "{read:?}");
    }
}
