//! The `mowam.*` protobuf messages of a recording (`docs/mowam.proto`) and their descriptor.
//!
//! The structs are prost messages; [`file_descriptor_set`] is the same schema as a
//! `FileDescriptorSet`, which MCAP stores with each `mowam.*` channel so that Foxglove, Rerun
//! and the `mcap` readers decode the messages without our code. The two are written side by
//! side from one field table ([`MESSAGES`]); a test checks every struct against it and
//! `models/tests/test_recording_readers.py` checks `docs/mowam.proto` against the stored
//! descriptor.

use prost::Message as _;
use prost_types::{
    field_descriptor_proto::{Label, Type},
    DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet,
};

/// Protobuf package of the `mowam.*` messages.
pub(crate) const PACKAGE: &str = "mowam";

/// Time and sequence number of one view's frame.
#[derive(Clone, PartialEq, prost::Message)]
pub(crate) struct Frame {
    #[prost(uint64, tag = "1")]
    pub exposure_ns: u64,
    #[prost(uint64, tag = "2")]
    pub sequence: u64,
}

/// Projected fingertips and palm in one view, pixels.
#[derive(Clone, PartialEq, prost::Message)]
pub(crate) struct Keypoints {
    #[prost(string, tag = "1")]
    pub view: String,
    /// `[left_x, left_y, right_x, right_y, palm_x, palm_y]`.
    #[prost(float, repeated, tag = "2")]
    pub xy: Vec<f32>,
}

/// `mowam.ObservationState`.
#[derive(Clone, PartialEq, prost::Message)]
pub(crate) struct ObservationState {
    #[prost(uint64, tag = "1")]
    pub step: u64,
    #[prost(float, repeated, tag = "2")]
    pub state: Vec<f32>,
    #[prost(message, repeated, tag = "3")]
    pub frames: Vec<Frame>,
    #[prost(message, repeated, tag = "4")]
    pub keypoints: Vec<Keypoints>,
}

/// `mowam.Chunk`.
#[derive(Clone, PartialEq, prost::Message)]
pub(crate) struct Chunk {
    #[prost(uint64, tag = "1")]
    pub chunk_id: u64,
    #[prost(uint64, tag = "2")]
    pub obs_step: u64,
    #[prost(uint32, tag = "3")]
    pub candidates: u32,
    #[prost(uint32, tag = "4")]
    pub chosen: u32,
    #[prost(float, repeated, tag = "5")]
    pub scores: Vec<f32>,
    #[prost(uint32, tag = "6")]
    pub horizon: u32,
    #[prost(uint32, tag = "7")]
    pub action_dim: u32,
    #[prost(float, repeated, tag = "8")]
    pub action: Vec<f32>,
    #[prost(string, repeated, tag = "9")]
    pub motion_views: Vec<String>,
    #[prost(float, repeated, tag = "10")]
    pub motion: Vec<f32>,
    #[prost(float, repeated, tag = "11")]
    pub candidates_action: Vec<f32>,
    #[prost(float, repeated, tag = "12")]
    pub candidates_motion: Vec<f32>,
    #[prost(float, tag = "13")]
    pub latency_ms: f32,
    #[prost(uint64, tag = "14")]
    pub noise_seed: u64,
    #[prost(uint32, tag = "15")]
    pub delay_steps: u32,
    #[prost(float, repeated, tag = "16")]
    pub input_state: Vec<f32>,
    #[prost(message, repeated, tag = "17")]
    pub input_frames: Vec<Frame>,
}

/// `mowam.Action`.
#[derive(Clone, PartialEq, prost::Message)]
pub(crate) struct Action {
    #[prost(uint64, tag = "1")]
    pub step: u64,
    #[prost(float, repeated, tag = "2")]
    pub action: Vec<f32>,
    #[prost(string, tag = "3")]
    pub source: String,
    #[prost(uint64, tag = "4")]
    pub chunk_id: u64,
    #[prost(uint32, tag = "5")]
    pub index: u32,
}

/// `mowam.Safety`.
#[derive(Clone, PartialEq, prost::Message)]
pub(crate) struct Safety {
    #[prost(uint64, tag = "1")]
    pub step: u64,
    #[prost(string, tag = "2")]
    pub kind: String,
    #[prost(float, repeated, tag = "3")]
    pub detail: Vec<f32>,
}

/// `mowam.Link`.
#[derive(Clone, PartialEq, prost::Message)]
pub(crate) struct Link {
    #[prost(string, tag = "1")]
    pub kind: String,
    #[prost(uint64, tag = "2")]
    pub counter: u64,
}

/// `mowam.Episode`.
#[derive(Clone, PartialEq, prost::Message)]
pub(crate) struct Episode {
    #[prost(uint32, tag = "1")]
    pub index: u32,
    #[prost(uint64, tag = "2")]
    pub seed: u64,
}

/// `mowam.Summary`.
#[derive(Clone, PartialEq, prost::Message)]
pub(crate) struct Summary {
    /// The summary as a JSON object.
    #[prost(string, tag = "1")]
    pub json: String,
}

/// One field of the table: name, number, scalar type or message name, repeated.
type FieldRow = (&'static str, i32, Kind, bool);

/// A field's type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Kind {
    U64,
    U32,
    F32,
    Str,
    Msg(&'static str),
}

/// Every `mowam.*` message: the schema [`file_descriptor_set`] describes.
pub(crate) const MESSAGES: &[(&str, &[FieldRow])] = &[
    (
        "Frame",
        &[
            ("exposure_ns", 1, Kind::U64, false),
            ("sequence", 2, Kind::U64, false),
        ],
    ),
    (
        "Keypoints",
        &[("view", 1, Kind::Str, false), ("xy", 2, Kind::F32, true)],
    ),
    (
        "ObservationState",
        &[
            ("step", 1, Kind::U64, false),
            ("state", 2, Kind::F32, true),
            ("frames", 3, Kind::Msg("Frame"), true),
            ("keypoints", 4, Kind::Msg("Keypoints"), true),
        ],
    ),
    (
        "Chunk",
        &[
            ("chunk_id", 1, Kind::U64, false),
            ("obs_step", 2, Kind::U64, false),
            ("candidates", 3, Kind::U32, false),
            ("chosen", 4, Kind::U32, false),
            ("scores", 5, Kind::F32, true),
            ("horizon", 6, Kind::U32, false),
            ("action_dim", 7, Kind::U32, false),
            ("action", 8, Kind::F32, true),
            ("motion_views", 9, Kind::Str, true),
            ("motion", 10, Kind::F32, true),
            ("candidates_action", 11, Kind::F32, true),
            ("candidates_motion", 12, Kind::F32, true),
            ("latency_ms", 13, Kind::F32, false),
            ("noise_seed", 14, Kind::U64, false),
            ("delay_steps", 15, Kind::U32, false),
            ("input_state", 16, Kind::F32, true),
            ("input_frames", 17, Kind::Msg("Frame"), true),
        ],
    ),
    (
        "Action",
        &[
            ("step", 1, Kind::U64, false),
            ("action", 2, Kind::F32, true),
            ("source", 3, Kind::Str, false),
            ("chunk_id", 4, Kind::U64, false),
            ("index", 5, Kind::U32, false),
        ],
    ),
    (
        "Safety",
        &[
            ("step", 1, Kind::U64, false),
            ("kind", 2, Kind::Str, false),
            ("detail", 3, Kind::F32, true),
        ],
    ),
    (
        "Link",
        &[
            ("kind", 1, Kind::Str, false),
            ("counter", 2, Kind::U64, false),
        ],
    ),
    (
        "Episode",
        &[
            ("index", 1, Kind::U32, false),
            ("seed", 2, Kind::U64, false),
        ],
    ),
    ("Summary", &[("json", 1, Kind::Str, false)]),
];

/// The `mowam.proto` file as a serialized `FileDescriptorSet` (what MCAP stores as the schema
/// of every `mowam.*` channel).
pub(crate) fn file_descriptor_set() -> Vec<u8> {
    let message_type = MESSAGES
        .iter()
        .map(|(name, fields)| DescriptorProto {
            name: Some((*name).into()),
            field: fields
                .iter()
                .map(|&(field, number, kind, repeated)| {
                    let (ty, type_name) = match kind {
                        Kind::U64 => (Type::Uint64, None),
                        Kind::U32 => (Type::Uint32, None),
                        Kind::F32 => (Type::Float, None),
                        Kind::Str => (Type::String, None),
                        Kind::Msg(m) => (Type::Message, Some(format!(".{PACKAGE}.{m}"))),
                    };
                    FieldDescriptorProto {
                        name: Some(field.into()),
                        number: Some(number),
                        label: Some(if repeated {
                            Label::Repeated
                        } else {
                            Label::Optional
                        } as i32),
                        r#type: Some(ty as i32),
                        type_name,
                        json_name: Some(field.into()),
                        ..FieldDescriptorProto::default()
                    }
                })
                .collect(),
            ..DescriptorProto::default()
        })
        .collect();
    FileDescriptorSet {
        file: vec![FileDescriptorProto {
            name: Some("mowam.proto".into()),
            package: Some(PACKAGE.into()),
            message_type,
            syntax: Some("proto3".into()),
            ..FileDescriptorProto::default()
        }],
    }
    .encode_to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Encodes a message with every field set to a distinct non-default value and checks the
    /// wire tags and wire types against the table, so the structs cannot drift from the
    /// descriptor readers are given.
    fn wire_fields(bytes: &[u8]) -> Vec<(u32, u8)> {
        let mut out = Vec::new();
        let mut buf = bytes;
        while !buf.is_empty() {
            let key = prost::encoding::decode_varint(&mut buf).unwrap();
            let (tag, wire) = ((key >> 3) as u32, (key & 7) as u8);
            out.push((tag, wire));
            match wire {
                0 => {
                    prost::encoding::decode_varint(&mut buf).unwrap();
                }
                5 => buf = &buf[4..],
                1 => buf = &buf[8..],
                2 => {
                    let len = prost::encoding::decode_varint(&mut buf).unwrap() as usize;
                    buf = &buf[len..];
                }
                w => panic!("unexpected wire type {w}"),
            }
        }
        out
    }

    fn expected(name: &str) -> Vec<(u32, u8)> {
        let (_, fields) = MESSAGES.iter().find(|(n, _)| *n == name).unwrap();
        fields
            .iter()
            .map(|&(_, number, kind, repeated)| {
                let wire = match (kind, repeated) {
                    (Kind::Str | Kind::Msg(_), _) | (_, true) => 2,
                    (Kind::F32, false) => 5,
                    _ => 0,
                };
                (number as u32, wire)
            })
            .collect()
    }

    #[test]
    fn structs_match_the_descriptor_table() {
        let frame = Frame {
            exposure_ns: 1,
            sequence: 2,
        };
        assert_eq!(wire_fields(&frame.encode_to_vec()), expected("Frame"));
        let kp = Keypoints {
            view: "v".into(),
            xy: vec![1.0],
        };
        assert_eq!(wire_fields(&kp.encode_to_vec()), expected("Keypoints"));
        let obs = ObservationState {
            step: 1,
            state: vec![1.0],
            frames: vec![frame.clone()],
            keypoints: vec![kp],
        };
        assert_eq!(
            wire_fields(&obs.encode_to_vec()),
            expected("ObservationState")
        );
        let chunk = Chunk {
            chunk_id: 1,
            obs_step: 2,
            candidates: 3,
            chosen: 4,
            scores: vec![1.0],
            horizon: 5,
            action_dim: 6,
            action: vec![1.0],
            motion_views: vec!["v".into()],
            motion: vec![1.0],
            candidates_action: vec![1.0],
            candidates_motion: vec![1.0],
            latency_ms: 1.0,
            noise_seed: 7,
            delay_steps: 8,
            input_state: vec![1.0],
            input_frames: vec![frame],
        };
        assert_eq!(wire_fields(&chunk.encode_to_vec()), expected("Chunk"));
        let action = Action {
            step: 1,
            action: vec![1.0],
            source: "s".into(),
            chunk_id: 2,
            index: 3,
        };
        assert_eq!(wire_fields(&action.encode_to_vec()), expected("Action"));
        let safety = Safety {
            step: 1,
            kind: "k".into(),
            detail: vec![1.0],
        };
        assert_eq!(wire_fields(&safety.encode_to_vec()), expected("Safety"));
        let link = Link {
            kind: "k".into(),
            counter: 1,
        };
        assert_eq!(wire_fields(&link.encode_to_vec()), expected("Link"));
        let episode = Episode { index: 1, seed: 2 };
        assert_eq!(wire_fields(&episode.encode_to_vec()), expected("Episode"));
        let summary = Summary { json: "{}".into() };
        assert_eq!(wire_fields(&summary.encode_to_vec()), expected("Summary"));
    }

    #[test]
    fn descriptor_names_every_message() {
        let set = FileDescriptorSet::decode(file_descriptor_set().as_slice()).unwrap();
        let names: Vec<_> = set.file[0]
            .message_type
            .iter()
            .map(|m| m.name().to_string())
            .collect();
        assert_eq!(names.len(), MESSAGES.len());
        assert!(names.contains(&"Chunk".to_string()));
    }
}
