//! Records to JSON messages: topics, their JSON schemas, and the message bodies.
//!
//! Every channel uses message encoding `json` with a `jsonschema` schema, which Foxglove reads
//! without plugins. Cameras use Foxglove's well-known `foxglove.RawImage` and the log uses
//! `foxglove.Log`, so the Image and Log panels show them; the rest are `mowam.*` schemas.
//! Non-finite floats are written as `null` (JSON has no NaN).

use base64::Engine as _;
use serde::Serialize;
use serde_json::{json, Value};

use super::{ActionSource, Images, LogLevel, Record};

/// Topic names.
pub mod topics {
    /// Proprioceptive state of each observation.
    pub const OBSERVATION_STATE: &str = "/mowam/observation/state";
    /// Prefix of the camera topics: `/mowam/camera/<view>`.
    pub const CAMERA_PREFIX: &str = "/mowam/camera/";
    /// Policy chunks.
    pub const CHUNK: &str = "/mowam/chunk";
    /// Executed actions.
    pub const ACTION: &str = "/mowam/action";
    /// Safety filter events.
    pub const SAFETY: &str = "/mowam/safety";
    /// Link events.
    pub const LINK: &str = "/mowam/link";
    /// Log lines (`foxglove.Log`).
    pub const LOG: &str = "/mowam/log";
    /// End-of-run summary.
    pub const SUMMARY: &str = "/mowam/summary";
}

/// A channel: topic, schema name and JSON schema.
pub(crate) struct ChannelSpec {
    pub topic: &'static str,
    pub schema_name: &'static str,
    pub schema: Value,
}

/// The channels every recording has (cameras are added when their first image arrives).
pub(crate) fn fixed_channels() -> Vec<ChannelSpec> {
    let floats = json!({"type": "array", "items": {"type": ["number", "null"]}});
    let count = json!({"type": "integer", "minimum": 0});
    let string = json!({"type": "string"});
    vec![
        object(
            topics::OBSERVATION_STATE,
            "mowam.ObservationState",
            "Proprioceptive state of one observation and, per view in the bundle's order, its frame's exposure time (run clock, ns) and source sequence number",
            json!({
                "step": count,
                "state": floats,
                "frames": {"type": "array", "items": {
                    "type": "object",
                    "properties": {"exposure_ns": count, "sequence": count},
                    "required": ["exposure_ns", "sequence"],
                }},
            }),
            &["frames"],
        ),
        object(
            topics::CHUNK,
            "mowam.Chunk",
            "The chosen action chunk and its predicted keypoint motion",
            json!({
                "chunk_id": count,
                "obs_step": count,
                "candidates": count,
                "chosen": count,
                "scores": floats,
                "horizon": count,
                "action_dim": count,
                "action": {"type": "array", "description": "[horizon][action_dim]",
                           "items": floats},
                "motion_views": {"type": "array", "items": string},
                "motion": {"type": "array", "description": "[horizon][view][value]",
                           "items": {"type": "array", "items": floats}},
                "latency_ms": {"type": ["number", "null"]},
            }),
            &[],
        ),
        object(
            topics::ACTION,
            "mowam.Action",
            "The action sent to the arm at one control step",
            json!({
                "step": count,
                "action": floats,
                "source": {"type": "string", "enum": ["chunk", "hold"]},
                "chunk_id": count,
                "index": count,
            }),
            // Only a chunk row has them; a held action does not.
            &["chunk_id", "index"],
        ),
        object(
            topics::SAFETY,
            "mowam.Safety",
            "A safety filter stepped in",
            json!({"step": count, "kind": string, "detail": floats}),
            &[],
        ),
        object(
            topics::LINK,
            "mowam.Link",
            "An event on the link to the arm",
            json!({"kind": string, "counter": count}),
            &[],
        ),
        ChannelSpec {
            topic: topics::LOG,
            schema_name: "foxglove.Log",
            schema: log_schema(),
        },
        ChannelSpec {
            topic: topics::SUMMARY,
            schema_name: "mowam.Summary",
            schema: json!({"title": "mowam.Summary", "description": "End-of-run summary",
                           "type": "object"}),
        },
    ]
}

/// Schema name of the camera channels.
pub(crate) const RAW_IMAGE_SCHEMA_NAME: &str = "foxglove.RawImage";

/// JSON schema of `foxglove.RawImage` (field names and types as Foxglove documents them).
pub(crate) fn raw_image_schema() -> Value {
    let count = json!({"type": "integer", "minimum": 0});
    json!({
        "title": RAW_IMAGE_SCHEMA_NAME,
        "description": "A raw image",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "frame_id": {"type": "string"},
            "width": count,
            "height": count,
            "encoding": {"type": "string"},
            "step": count,
            "data": {"type": "string", "contentEncoding": "base64"},
        },
        "required": ["timestamp", "frame_id", "width", "height", "encoding", "step", "data"],
    })
}

fn log_schema() -> Value {
    json!({
        "title": "foxglove.Log",
        "description": "A log message",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "level": {"type": "integer", "minimum": 0, "maximum": 5,
                      "description": "0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
        "required": ["timestamp", "level", "message", "name", "file", "line"],
    })
}

fn time_schema() -> Value {
    json!({
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
    })
}

/// A channel with an object schema whose properties are all required but the `optional` ones.
fn object(
    topic: &'static str,
    schema_name: &'static str,
    description: &str,
    properties: Value,
    optional: &[&str],
) -> ChannelSpec {
    let required: Vec<&str> = properties
        .as_object()
        .map(|p| {
            p.keys()
                .map(String::as_str)
                .filter(|k| !optional.contains(k))
                .collect()
        })
        .unwrap_or_default();
    ChannelSpec {
        topic,
        schema_name,
        schema: json!({
            "title": schema_name,
            "description": description,
            "type": "object",
            "properties": properties,
            "required": required,
        }),
    }
}

/// One message to write.
#[derive(Debug)]
pub(crate) struct Outgoing {
    /// Where it goes.
    pub topic: OutTopic,
    /// The JSON body.
    pub body: Vec<u8>,
}

/// A fixed topic, or a camera topic named by its view.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum OutTopic {
    Fixed(&'static str),
    Camera(String),
}

/// Encodes a record into its messages (an observation with images makes one per view).
///
/// Returns `Err(reason)` for a record whose sizes do not add up; the writer logs and skips it.
pub(crate) fn encode(record: &Record, out: &mut Vec<Outgoing>) -> Result<(), String> {
    let fixed = |topic, body| Outgoing {
        topic: OutTopic::Fixed(topic),
        body,
    };
    match record {
        Record::Observation {
            step,
            time_ns,
            state,
            frames,
            images,
        } => {
            // Check the images before writing anything, so a bad record is skipped whole.
            let image_msgs = match images {
                Some(images) => encode_images(images, *time_ns, frames)?,
                None => Vec::new(),
            };
            let frames: Vec<FrameMsg> = frames
                .iter()
                .map(|&(exposure_ns, sequence)| FrameMsg {
                    exposure_ns,
                    sequence,
                })
                .collect();
            let body = to_json(&StateMsg {
                step: *step,
                state,
                frames,
            })?;
            out.push(fixed(topics::OBSERVATION_STATE, body));
            out.extend(image_msgs);
        }
        Record::Chunk {
            chunk_id,
            obs_step,
            candidates,
            chosen,
            scores,
            action,
            motion,
            horizon,
            action_dim,
            motion_views,
            latency_ms,
            ..
        } => {
            let h = *horizon as usize;
            let a = *action_dim as usize;
            if a == 0 || h.checked_mul(a) != Some(action.len()) {
                return Err(format!(
                    "chunk {chunk_id}: action has {} values, horizon {h} × action_dim {a} expected",
                    action.len()
                ));
            }
            let per_step = h
                .checked_mul(motion_views.len())
                .filter(|&n| n > 0 && motion.len() % n == 0);
            let motion_rows: Vec<Vec<&[f32]>> = match per_step {
                _ if motion.is_empty() => Vec::new(),
                Some(n) => {
                    let d = motion.len() / n;
                    motion
                        .chunks_exact(d * motion_views.len())
                        .map(|row| row.chunks_exact(d).collect())
                        .collect()
                }
                None => {
                    return Err(format!(
                        "chunk {chunk_id}: motion has {} values, not a multiple of horizon {h} × \
                         {} views",
                        motion.len(),
                        motion_views.len()
                    ))
                }
            };
            let body = to_json(&ChunkMsg {
                chunk_id: *chunk_id,
                obs_step: *obs_step,
                candidates: *candidates,
                chosen: *chosen,
                scores,
                horizon: *horizon,
                action_dim: *action_dim,
                action: action.chunks_exact(a).collect(),
                motion_views,
                motion: motion_rows,
                latency_ms: *latency_ms,
            })?;
            out.push(fixed(topics::CHUNK, body));
        }
        Record::Action {
            step,
            action,
            len,
            source,
            ..
        } => {
            let n = usize::from(*len).min(action.len());
            let (source, chunk_id, index) = match *source {
                ActionSource::Chunk { chunk_id, index } => ("chunk", Some(chunk_id), Some(index)),
                ActionSource::Hold => ("hold", None, None),
            };
            let body = to_json(&ActionMsg {
                step: *step,
                action: &action[..n],
                source,
                chunk_id,
                index,
            })?;
            out.push(fixed(topics::ACTION, body));
        }
        Record::Safety {
            step, kind, detail, ..
        } => {
            let body = to_json(&SafetyMsg {
                step: *step,
                kind: kind.name(),
                detail,
            })?;
            out.push(fixed(topics::SAFETY, body));
        }
        Record::Link { kind, counter, .. } => {
            let body = to_json(&LinkMsg {
                kind: kind.name(),
                counter: *counter,
            })?;
            out.push(fixed(topics::LINK, body));
        }
        Record::Log {
            time_ns,
            level,
            text,
        } => out.push(fixed(topics::LOG, log_body(*time_ns, *level, text)?)),
        Record::Summary { summary, .. } => {
            let body = if summary.is_object() {
                to_json(summary)?
            } else {
                to_json(&json!({ "value": summary }))?
            };
            out.push(fixed(topics::SUMMARY, body));
        }
    }
    Ok(())
}

/// The body of a `foxglove.Log` message.
pub(crate) fn log_body(time_ns: u64, level: LogLevel, text: &str) -> Result<Vec<u8>, String> {
    to_json(&LogMsg {
        timestamp: Time::from_ns(time_ns),
        level: level.foxglove_level(),
        message: text,
        name: "mowam",
        file: "",
        line: 0,
    })
}

/// One camera message per view, stamped with the view's exposure time when `frames` has one
/// (else the observation's time).
fn encode_images(
    images: &Images,
    time_ns: u64,
    frames: &[(u64, u64)],
) -> Result<Vec<Outgoing>, String> {
    let Images {
        views,
        height,
        width,
        data,
    } = images;
    let row = (*width as usize).checked_mul(3);
    let per_view = row.and_then(|r| r.checked_mul(*height as usize));
    let total = per_view.and_then(|p| p.checked_mul(views.len()));
    let (Some(row), Some(per_view), Some(total)) = (row, per_view, total) else {
        return Err(format!("images of {width}×{height} overflow"));
    };
    if total != data.len() || per_view == 0 {
        return Err(format!(
            "images hold {} bytes; {} views × {height} × {width} × 3 = {total} expected",
            data.len(),
            views.len()
        ));
    }
    views
        .iter()
        .zip(data.chunks_exact(per_view))
        .enumerate()
        .map(|(v, (view, pixels))| {
            let exposure = frames.get(v).map_or(time_ns, |f| f.0);
            let body = to_json(&RawImageMsg {
                timestamp: Time::from_ns(exposure),
                frame_id: view,
                width: *width,
                height: *height,
                encoding: "rgb8",
                // Fits: width * 3 was checked above and row ≤ per_view ≤ data.len().
                step: row as u32,
                data: base64::engine::general_purpose::STANDARD.encode(pixels),
            })?;
            Ok(Outgoing {
                topic: OutTopic::Camera(view.clone()),
                body,
            })
        })
        .collect()
}

fn to_json<T: Serialize + ?Sized>(value: &T) -> Result<Vec<u8>, String> {
    serde_json::to_vec(value).map_err(|e| format!("cannot encode as JSON: {e}"))
}

#[derive(Serialize)]
struct StateMsg<'a> {
    step: u64,
    state: &'a [f32],
    frames: Vec<FrameMsg>,
}

#[derive(Serialize)]
struct FrameMsg {
    exposure_ns: u64,
    sequence: u64,
}

#[derive(Serialize)]
struct ChunkMsg<'a> {
    chunk_id: u64,
    obs_step: u64,
    candidates: u32,
    chosen: u32,
    scores: &'a [f32],
    horizon: u32,
    action_dim: u32,
    action: Vec<&'a [f32]>,
    motion_views: &'a [String],
    motion: Vec<Vec<&'a [f32]>>,
    latency_ms: f32,
}

#[derive(Serialize)]
struct ActionMsg<'a> {
    step: u64,
    action: &'a [f32],
    source: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    chunk_id: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    index: Option<u32>,
}

#[derive(Serialize)]
struct SafetyMsg<'a> {
    step: u64,
    kind: &'static str,
    detail: &'a [f32; 4],
}

#[derive(Serialize)]
struct LinkMsg {
    kind: &'static str,
    counter: u64,
}

#[derive(Serialize)]
struct LogMsg<'a> {
    timestamp: Time,
    level: u8,
    message: &'a str,
    name: &'static str,
    file: &'static str,
    line: u32,
}

#[derive(Serialize)]
struct RawImageMsg<'a> {
    timestamp: Time,
    frame_id: &'a str,
    width: u32,
    height: u32,
    encoding: &'static str,
    step: u32,
    data: String,
}

/// Foxglove's `time`: seconds and nanoseconds.
#[derive(Serialize)]
struct Time {
    sec: u64,
    nsec: u32,
}

impl Time {
    fn from_ns(ns: u64) -> Self {
        Self {
            sec: ns / 1_000_000_000,
            // Below 1e9: fits.
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(action: Vec<f32>, motion: Vec<f32>) -> Record {
        Record::Chunk {
            chunk_id: 1,
            obs_step: 2,
            time_ns: 3,
            candidates: 2,
            chosen: 1,
            scores: vec![0.1, f32::NAN],
            action,
            motion,
            horizon: 2,
            action_dim: 3,
            motion_views: vec!["front".into()],
            latency_ms: 12.5,
        }
    }

    #[test]
    fn chunk_is_nested_and_nan_is_null() {
        let mut out = Vec::new();
        encode(&chunk(vec![0.0; 6], vec![1.0; 4]), &mut out).unwrap();
        let v: Value = serde_json::from_slice(&out[0].body).unwrap();
        assert_eq!(v["action"].as_array().unwrap().len(), 2);
        assert_eq!(v["action"][1].as_array().unwrap().len(), 3);
        assert_eq!(v["motion"][1][0], json!([1.0, 1.0]));
        assert_eq!(v["scores"], json!([0.1, null]));
        // f32 written as f32, not widened to 0.10000000149011612.
        assert!(std::str::from_utf8(&out[0].body).unwrap().contains("0.1,"));
    }

    #[test]
    fn bad_sizes_are_reasons_not_panics() {
        let mut out = Vec::new();
        assert!(encode(&chunk(vec![0.0; 5], vec![]), &mut out).is_err());
        assert!(encode(&chunk(vec![0.0; 6], vec![0.0; 3]), &mut out).is_err());
        let obs = |data: Vec<u8>, width| Record::Observation {
            step: 0,
            time_ns: 0,
            state: vec![],
            frames: vec![],
            images: Some(Images {
                views: vec!["a".into()],
                height: u32::MAX,
                width,
                data,
            }),
        };
        assert!(encode(&obs(vec![0; 3], 1), &mut out).is_err());
        assert!(encode(&obs(vec![], u32::MAX), &mut out).is_err());
        assert!(out.is_empty(), "nothing is written for a bad record");
    }

    #[test]
    fn images_split_per_view() {
        let mut out = Vec::new();
        let rec = Record::Observation {
            step: 4,
            time_ns: 1_500_000_000,
            state: vec![1.0],
            frames: vec![(1_400_000_000, 7), (1_500_000_000, 9)],
            images: Some(Images {
                views: vec!["front".into(), "wrist".into()],
                height: 1,
                width: 2,
                data: (0..12).collect(),
            }),
        };
        encode(&rec, &mut out).unwrap();
        assert_eq!(out.len(), 3);
        assert_eq!(out[2].topic, OutTopic::Camera("wrist".into()));
        let v: Value = serde_json::from_slice(&out[2].body).unwrap();
        assert_eq!(v["timestamp"], json!({"sec": 1, "nsec": 500_000_000}));
        let front: Value = serde_json::from_slice(&out[1].body).unwrap();
        assert_eq!(front["timestamp"], json!({"sec": 1, "nsec": 400_000_000}));
        let state: Value = serde_json::from_slice(&out[0].body).unwrap();
        assert_eq!(
            state["frames"][1],
            json!({"exposure_ns": 1_500_000_000u64, "sequence": 9})
        );
        assert_eq!(v["step"], 6);
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(v["data"].as_str().unwrap())
            .unwrap();
        assert_eq!(bytes, (6..12).collect::<Vec<u8>>());
    }
}
