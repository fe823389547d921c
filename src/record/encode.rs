//! Records to protobuf messages: topics, their schemas, and the message bodies.
//!
//! Every channel uses message encoding `protobuf` with its schema stored as a
//! `FileDescriptorSet`, which Foxglove, Rerun and the `mcap` readers decode without plugins.
//! Cameras, annotations, the TCP pose and log lines use Foxglove's well-known schemas
//! (`foxglove.RawImage`, `foxglove.ImageAnnotations`, `foxglove.FrameTransform`,
//! `foxglove.Log`); the MoWAM-specific records are `mowam.*` ([`super::proto`],
//! `docs/mowam.proto`). The same encoded bytes go to the file and to the live view.

use std::collections::VecDeque;

use foxglove::{
    schemas::{
        points_annotation, Color, CompressedImage, FrameTransform, ImageAnnotations, Log, Point2,
        PointsAnnotation, Quaternion, RawImage, TextAnnotation, Timestamp, Vector3,
    },
    Encode,
};
use prost::Message as _;

use super::{proto, ActionSource, ChunkInput, Images, LinkEvent, LogLevel, Record, SafetyKind};

/// Topic names.
pub mod topics {
    /// Proprioceptive state of each observation (`mowam.ObservationState`).
    pub const OBSERVATION_STATE: &str = "/mowam/observation/state";
    /// Prefix of the camera topics: `/mowam/camera/<view>` (`foxglove.RawImage`).
    pub const CAMERA_PREFIX: &str = "/mowam/camera/";
    /// Suffix of a camera's annotation topic: `/mowam/camera/<view>/annotations`
    /// (`foxglove.ImageAnnotations`: the candidates' predicted keypoint tracks).
    pub const ANNOTATIONS_SUFFIX: &str = "/annotations";
    /// Prefix of the topics holding each chunk's input images: `/mowam/chunk/input/<view>`
    /// (`foxglove.RawImage`, log time = the chunk's).
    pub const CHUNK_INPUT_PREFIX: &str = "/mowam/chunk/input/";
    /// Policy chunks (`mowam.Chunk`).
    pub const CHUNK: &str = "/mowam/chunk";
    /// Executed actions (`mowam.Action`).
    pub const ACTION: &str = "/mowam/action";
    /// Safety filter events (`mowam.Safety`).
    pub const SAFETY: &str = "/mowam/safety";
    /// Link events (`mowam.Link`).
    pub const LINK: &str = "/mowam/link";
    /// Safety and link events as log lines (`foxglove.Log`), for the Log panel.
    pub const EVENTS: &str = "/mowam/events";
    /// Log lines (`foxglove.Log`).
    pub const LOG: &str = "/mowam/log";
    /// The TCP pose from the state, frame `base` → `tcp` (`foxglove.FrameTransform`).
    pub const TCP: &str = "/mowam/tcp";
    /// Episode starts (`mowam.Episode`); each episode's times follow the last one's.
    pub const EPISODE: &str = "/mowam/episode";
    /// End-of-run summary (`mowam.Summary`).
    pub const SUMMARY: &str = "/mowam/summary";
}

/// A schema: name and its serialized `FileDescriptorSet`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct SchemaSpec {
    pub name: String,
    pub data: Vec<u8>,
}

/// Schema kinds of the channels a recording can hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub(crate) enum SchemaKind {
    ObservationState,
    Chunk,
    Action,
    Safety,
    Link,
    Summary,
    Episode,
    Log,
    RawImage,
    CompressedImage,
    ImageAnnotations,
    FrameTransform,
}

impl SchemaKind {
    /// Every kind, for registering the schemas up front.
    pub(crate) const ALL: [SchemaKind; 12] = [
        Self::ObservationState,
        Self::Chunk,
        Self::Action,
        Self::Safety,
        Self::Link,
        Self::Summary,
        Self::Episode,
        Self::Log,
        Self::RawImage,
        Self::CompressedImage,
        Self::ImageAnnotations,
        Self::FrameTransform,
    ];

    /// The schema's name and descriptor.
    pub(crate) fn spec(self) -> SchemaSpec {
        let mowam = |name: &str| SchemaSpec {
            name: format!("{}.{name}", proto::PACKAGE),
            data: proto::file_descriptor_set(),
        };
        let foxglove = |schema: Option<foxglove::Schema>| {
            // The well-known types always carry their schema.
            let s = schema.unwrap_or_else(|| foxglove::Schema::new("", "protobuf", Vec::new()));
            SchemaSpec {
                name: s.name,
                data: s.data.into_owned(),
            }
        };
        match self {
            Self::ObservationState => mowam("ObservationState"),
            Self::Chunk => mowam("Chunk"),
            Self::Action => mowam("Action"),
            Self::Safety => mowam("Safety"),
            Self::Link => mowam("Link"),
            Self::Summary => mowam("Summary"),
            Self::Episode => mowam("Episode"),
            Self::Log => foxglove(Log::get_schema()),
            Self::RawImage => foxglove(RawImage::get_schema()),
            Self::CompressedImage => foxglove(CompressedImage::get_schema()),
            Self::ImageAnnotations => foxglove(ImageAnnotations::get_schema()),
            Self::FrameTransform => foxglove(FrameTransform::get_schema()),
        }
    }
}

/// The channels every recording has, with their schema (cameras are added when their first
/// image arrives).
pub(crate) fn fixed_channels() -> [(&'static str, SchemaKind); 10] {
    [
        (topics::OBSERVATION_STATE, SchemaKind::ObservationState),
        (topics::CHUNK, SchemaKind::Chunk),
        (topics::ACTION, SchemaKind::Action),
        (topics::SAFETY, SchemaKind::Safety),
        (topics::LINK, SchemaKind::Link),
        (topics::EVENTS, SchemaKind::Log),
        (topics::LOG, SchemaKind::Log),
        (topics::TCP, SchemaKind::FrameTransform),
        (topics::EPISODE, SchemaKind::Episode),
        (topics::SUMMARY, SchemaKind::Summary),
    ]
}

/// One message to write.
#[derive(Debug)]
pub(crate) struct Outgoing {
    /// Where it goes.
    pub topic: OutTopic,
    /// The protobuf body.
    pub body: Vec<u8>,
}

/// A fixed topic, or a per-view topic.
#[derive(Debug, PartialEq, Eq, Clone, Hash)]
pub(crate) enum OutTopic {
    Fixed(&'static str),
    /// `/mowam/camera/<view>`.
    Camera(String),
    /// `/mowam/camera/<view>` of a JPEG source (`foxglove.CompressedImage`).
    CompressedCamera(String),
    /// `/mowam/camera/<view>/annotations`.
    Annotations(String),
    /// `/mowam/chunk/input/<view>`.
    ChunkInput(String),
}

impl OutTopic {
    /// The topic name.
    pub(crate) fn name(&self) -> String {
        match self {
            Self::Fixed(t) => (*t).to_owned(),
            Self::Camera(v) | Self::CompressedCamera(v) => {
                format!("{}{v}", topics::CAMERA_PREFIX)
            }
            Self::Annotations(v) => {
                format!("{}{v}{}", topics::CAMERA_PREFIX, topics::ANNOTATIONS_SUFFIX)
            }
            Self::ChunkInput(v) => format!("{}{v}", topics::CHUNK_INPUT_PREFIX),
        }
    }

    /// The schema of the topic's messages.
    pub(crate) fn schema(&self) -> SchemaKind {
        match self {
            Self::Fixed(t) => fixed_channels()
                .iter()
                .find(|(topic, _)| topic == t)
                .map_or(SchemaKind::Log, |(_, k)| *k),
            Self::Camera(_) | Self::ChunkInput(_) => SchemaKind::RawImage,
            Self::CompressedCamera(_) => SchemaKind::CompressedImage,
            Self::Annotations(_) => SchemaKind::ImageAnnotations,
        }
    }
}

/// Observations kept for anchoring tracks and drawing the executed trail (about the longest
/// chunk's worth of observations).
const KEYPOINT_HISTORY: usize = 256;

/// The tracks of the latest chunk, for annotating camera images.
#[derive(Debug, Clone)]
struct Tracks {
    chunk_id: u64,
    obs_step: u64,
    candidates: usize,
    chosen: usize,
    scores: Vec<f32>,
    horizon: usize,
    views: Vec<String>,
    /// `[K, H, Vm, D]` (the chosen candidate alone, K = 1, when the others were not given).
    motion: Vec<f32>,
    motion_dim: usize,
    motion_k: usize,
}

/// Keypoints per view of one observation, `(view, [left_x, left_y, right_x, right_y, palm_x,
/// palm_y])`.
type ViewKeypointsList = Vec<(String, [f32; 6])>;

/// Encodes records into messages, keeping what the annotations need (the latest chunk and
/// recent keypoints).
#[derive(Debug, Default)]
pub(crate) struct Encoder {
    /// Views whose camera images are written as JPEG (their source is JPEG).
    jpeg_views: Vec<String>,
    tracks: Option<Tracks>,
    /// `(step, keypoints per view)` of recent observations, oldest first.
    keypoints: VecDeque<(u64, ViewKeypointsList)>,
}

impl Encoder {
    /// An encoder that writes the camera images of `jpeg_views` as JPEG.
    pub(crate) fn new(jpeg_views: Vec<String>) -> Self {
        Self {
            jpeg_views,
            ..Self::default()
        }
    }

    /// Encodes a record into its messages (an observation with images makes one image and one
    /// annotation message per view; a chunk with its input, one image per view).
    ///
    /// Returns `Err(reason)` for a record whose sizes do not add up; the writer logs and skips
    /// it (nothing of it is written).
    pub(crate) fn encode(
        &mut self,
        record: &Record,
        out: &mut Vec<Outgoing>,
    ) -> Result<(), String> {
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
                keypoints,
            } => {
                // Check the images before writing anything, so a bad record is skipped whole.
                let mut image_msgs = match images {
                    Some(images) => encode_images(images, *time_ns, frames, OutTopic::Camera)?,
                    None => Vec::new(),
                };
                if let Some(images) = images {
                    self.compress_jpeg_views(images, &mut image_msgs);
                }
                if !keypoints.is_empty() {
                    if self.keypoints.len() == KEYPOINT_HISTORY {
                        self.keypoints.pop_front();
                    }
                    self.keypoints.push_back((*step, keypoints.clone()));
                }
                let body = proto::ObservationState {
                    step: *step,
                    state: state.clone(),
                    frames: frames_msg(frames),
                    keypoints: keypoints
                        .iter()
                        .map(|(view, xy)| proto::Keypoints {
                            view: view.clone(),
                            xy: xy.to_vec(),
                        })
                        .collect(),
                }
                .encode_to_vec();
                out.push(fixed(topics::OBSERVATION_STATE, body));
                if let Some(tcp) = tcp_transform(state, *time_ns) {
                    out.push(fixed(topics::TCP, tcp));
                }
                if let Some(images) = images {
                    for (msg, view) in image_msgs.into_iter().zip(&images.views) {
                        let exposure = msg.1;
                        out.push(msg.0);
                        let ann = self.annotations(view, *step, exposure, images);
                        out.push(Outgoing {
                            topic: OutTopic::Annotations(view.clone()),
                            body: ann.encode_to_vec(),
                        });
                    }
                }
            }
            Record::Chunk {
                chunk_id,
                obs_step,
                time_ns,
                candidates,
                chosen,
                scores,
                action,
                motion,
                horizon,
                action_dim,
                motion_views,
                latency_ms,
                candidates_action,
                candidates_motion,
                noise_seed,
                delay_steps,
                input,
            } => {
                let h = *horizon as usize;
                let a = *action_dim as usize;
                let k = *candidates as usize;
                let vm = motion_views.len();
                if a == 0 || h.checked_mul(a) != Some(action.len()) {
                    return Err(format!(
                        "chunk {chunk_id}: action has {} values, horizon {h} × action_dim {a} \
                         expected",
                        action.len()
                    ));
                }
                let motion_dim = match h.checked_mul(vm) {
                    _ if motion.is_empty() => 0,
                    Some(n) if n > 0 && motion.len() % n == 0 => motion.len() / n,
                    _ => {
                        return Err(format!(
                            "chunk {chunk_id}: motion has {} values, not a multiple of horizon \
                             {h} × {vm} views",
                            motion.len()
                        ))
                    }
                };
                if !candidates_action.is_empty()
                    && Some(candidates_action.len()) != k.checked_mul(h * a)
                {
                    return Err(format!(
                        "chunk {chunk_id}: candidates_action has {} values, {k} candidates × \
                         horizon {h} × action_dim {a} expected",
                        candidates_action.len()
                    ));
                }
                if !candidates_motion.is_empty()
                    && Some(candidates_motion.len()) != k.checked_mul(motion.len())
                {
                    return Err(format!(
                        "chunk {chunk_id}: candidates_motion has {} values, {k} candidates × {} \
                         expected",
                        candidates_motion.len(),
                        motion.len()
                    ));
                }
                if !scores.is_empty() && scores.len() != k {
                    return Err(format!(
                        "chunk {chunk_id}: {} scores for {k} candidates",
                        scores.len()
                    ));
                }
                let input_msgs = match input {
                    Some(ChunkInput { images, frames, .. }) => {
                        encode_images(images, *time_ns, frames, OutTopic::ChunkInput)?
                    }
                    None => Vec::new(),
                };
                let body = proto::Chunk {
                    chunk_id: *chunk_id,
                    obs_step: *obs_step,
                    candidates: *candidates,
                    chosen: *chosen,
                    scores: scores.clone(),
                    horizon: *horizon,
                    action_dim: *action_dim,
                    action: action.clone(),
                    motion_views: motion_views.clone(),
                    motion: motion.clone(),
                    candidates_action: candidates_action.clone(),
                    candidates_motion: candidates_motion.clone(),
                    latency_ms: *latency_ms,
                    noise_seed: *noise_seed,
                    delay_steps: *delay_steps,
                    input_state: input.as_ref().map(|i| i.state.clone()).unwrap_or_default(),
                    input_frames: input
                        .as_ref()
                        .map(|i| frames_msg(&i.frames))
                        .unwrap_or_default(),
                }
                .encode_to_vec();
                out.push(fixed(topics::CHUNK, body));
                out.extend(input_msgs.into_iter().map(|m| m.0));
                if motion_dim >= 2 {
                    let (motion, motion_k) = if candidates_motion.is_empty() {
                        (motion.clone(), 1)
                    } else {
                        (candidates_motion.clone(), k)
                    };
                    self.tracks = Some(Tracks {
                        chunk_id: *chunk_id,
                        obs_step: *obs_step,
                        candidates: k,
                        chosen: *chosen as usize,
                        scores: scores.clone(),
                        horizon: h,
                        views: motion_views.clone(),
                        motion,
                        motion_dim,
                        motion_k,
                    });
                }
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
                    ActionSource::Chunk { chunk_id, index } => ("chunk", chunk_id, index),
                    ActionSource::Hold => ("hold", 0, 0),
                };
                let body = proto::Action {
                    step: *step,
                    action: action[..n].to_vec(),
                    source: source.into(),
                    chunk_id,
                    index,
                }
                .encode_to_vec();
                out.push(fixed(topics::ACTION, body));
            }
            Record::Safety {
                step,
                time_ns,
                kind,
                detail,
            } => {
                let body = proto::Safety {
                    step: *step,
                    kind: kind.name().into(),
                    detail: detail.to_vec(),
                }
                .encode_to_vec();
                out.push(fixed(topics::SAFETY, body));
                let level = match kind {
                    SafetyKind::EmergencyStop => LogLevel::Error,
                    _ => LogLevel::Warn,
                };
                let text = format!("safety: {} at step {step}", kind.name());
                out.push(fixed(topics::EVENTS, log_body(*time_ns, level, &text)));
            }
            Record::Link {
                time_ns,
                kind,
                counter,
            } => {
                let body = proto::Link {
                    kind: kind.name().into(),
                    counter: *counter,
                }
                .encode_to_vec();
                out.push(fixed(topics::LINK, body));
                let level = match kind {
                    LinkEvent::Connected | LinkEvent::Reconnected => LogLevel::Info,
                    LinkEvent::Lost | LinkEvent::Fault => LogLevel::Error,
                    _ => LogLevel::Warn,
                };
                let text = format!("link: {} ({counter})", kind.name());
                out.push(fixed(topics::EVENTS, log_body(*time_ns, level, &text)));
            }
            Record::Episode { index, seed } => {
                let body = proto::Episode {
                    index: *index,
                    seed: *seed,
                }
                .encode_to_vec();
                out.push(fixed(topics::EPISODE, body));
                // The last episode's chunk and keypoints do not belong on this one's images.
                self.tracks = None;
                self.keypoints.clear();
            }
            Record::Log {
                time_ns,
                level,
                text,
            } => out.push(fixed(topics::LOG, log_body(*time_ns, *level, text))),
            Record::Summary { summary, .. } => {
                let object = if summary.is_object() {
                    summary.clone()
                } else {
                    serde_json::json!({ "value": summary })
                };
                let body = proto::Summary {
                    json: object.to_string(),
                }
                .encode_to_vec();
                out.push(fixed(topics::SUMMARY, body));
            }
        }
        Ok(())
    }

    /// Re-encodes the images of JPEG sources as JPEG (quality 90): smaller, and no worse than
    /// what the camera sent. A frame the encoder refuses stays raw.
    fn compress_jpeg_views(&self, images: &Images, msgs: &mut [(Outgoing, u64)]) {
        if self.jpeg_views.is_empty() {
            return;
        }
        let per_view = images.width as usize * images.height as usize * 3;
        for (v, (msg, exposure)) in msgs.iter_mut().enumerate() {
            let view = &images.views[v];
            if !self.jpeg_views.contains(view) {
                continue;
            }
            let (Ok(w), Ok(h)) = (u16::try_from(images.width), u16::try_from(images.height)) else {
                continue;
            };
            let pixels = &images.data[v * per_view..(v + 1) * per_view];
            let mut jpeg = Vec::new();
            let encoded = jpeg_encoder::Encoder::new(&mut jpeg, 90).encode(
                pixels,
                w,
                h,
                jpeg_encoder::ColorType::Rgb,
            );
            if encoded.is_ok() {
                msg.topic = OutTopic::CompressedCamera(view.clone());
                msg.body = CompressedImage {
                    timestamp: Some(timestamp(*exposure)),
                    frame_id: view.clone(),
                    data: foxglove::bytes::Bytes::from(jpeg),
                    format: "jpeg".into(),
                }
                .encode_to_vec();
            }
        }
    }

    /// The annotations of one view's image at observation `step`: every candidate's predicted
    /// centre track (coloured by score, the chosen one thick with both fingertip tracks), the
    /// keypoints now and the trail executed since the chunk's observation.
    fn annotations(
        &self,
        view: &str,
        step: u64,
        exposure_ns: u64,
        images: &Images,
    ) -> ImageAnnotations {
        let stamp = Some(timestamp(exposure_ns));
        let mut ann = ImageAnnotations {
            timestamp: stamp,
            ..ImageAnnotations::default()
        };
        let keypoints_at = |s: u64| {
            self.keypoints
                .iter()
                .rev()
                .find(|(st, _)| *st == s)
                .and_then(|(_, kp)| kp.iter().find(|(v, _)| v == view).map(|(_, xy)| *xy))
        };
        let line = |points: Vec<Point2>, color: Color, thickness: f64, kind| PointsAnnotation {
            timestamp: stamp,
            r#type: kind as i32,
            points,
            outline_color: Some(color),
            thickness,
            ..PointsAnnotation::default()
        };
        if let Some(t) = &self.tracks {
            if let Some(v) = t.views.iter().position(|x| x == view) {
                let anchor = keypoints_at(t.obs_step);
                let centre0 = anchor.map_or(
                    [0.5 * images.width as f32, 0.5 * images.height as f32],
                    |kp| [0.5 * (kp[0] + kp[2]), 0.5 * (kp[1] + kp[3])],
                );
                let (lo, hi) = t
                    .scores
                    .iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |a, s| {
                        if s.is_finite() {
                            (a.0.min(*s), a.1.max(*s))
                        } else {
                            a
                        }
                    });
                // The chosen candidate last, so it is drawn on top.
                let order = (0..t.motion_k)
                    .filter(|&c| !is_chosen(t, c))
                    .chain((0..t.motion_k).filter(|&c| is_chosen(t, c)));
                for c in order {
                    let track = centre_track(t, c, v, centre0);
                    let k_index = if t.motion_k == 1 { t.chosen } else { c };
                    let score = t.scores.get(k_index).copied();
                    let colour = score_colour(score, lo, hi);
                    if is_chosen(t, c) {
                        // Fingertips: centre ∓ half the span, the span of step h with the
                        // centre after step h (track[h + 1]); they start at the fingertips
                        // now when the camera gives them.
                        let pts = |side: f32| {
                            let now = anchor.map(|kp| {
                                let i = if side < 0.0 { 0 } else { 2 };
                                point(kp[i], kp[i + 1])
                            });
                            now.into_iter()
                                .chain((0..t.horizon).map(|h| {
                                    let base =
                                        ((c * t.horizon + h) * t.views.len() + v) * t.motion_dim;
                                    let s = [t.motion[base + 6], t.motion[base + 7]];
                                    let p = track[h + 1];
                                    point(p[0] + side * 0.5 * s[0], p[1] + side * 0.5 * s[1])
                                }))
                                .collect::<Vec<_>>()
                        };
                        let white = rgba(1.0, 1.0, 1.0, 1.0);
                        ann.points.push(line(
                            track.iter().map(|p| point(p[0], p[1])).collect(),
                            white,
                            5.0,
                            points_annotation::Type::LineStrip,
                        ));
                        ann.points.push(line(
                            track.iter().map(|p| point(p[0], p[1])).collect(),
                            colour,
                            3.0,
                            points_annotation::Type::LineStrip,
                        ));
                        if t.motion_dim >= 8 {
                            for side in [-1.0, 1.0] {
                                ann.points.push(line(
                                    pts(side),
                                    colour,
                                    1.5,
                                    points_annotation::Type::LineStrip,
                                ));
                            }
                        }
                    } else {
                        ann.points.push(line(
                            track.iter().map(|p| point(p[0], p[1])).collect(),
                            colour,
                            1.0,
                            points_annotation::Type::LineStrip,
                        ));
                    }
                }
                let score_text = t
                    .scores
                    .get(t.chosen)
                    .map_or(String::new(), |s| format!(", score {s:.3}"));
                let anchor_text = if anchor.is_some() {
                    ""
                } else {
                    " (tracks start at the image centre: this camera gives no keypoints)"
                };
                ann.texts.push(TextAnnotation {
                    timestamp: stamp,
                    position: Some(point(2.0, 10.0)),
                    text: format!(
                        "chunk {}: {} candidates, chosen {}{score_text}{anchor_text}",
                        t.chunk_id, t.candidates, t.chosen
                    ),
                    font_size: 10.0,
                    text_color: Some(rgba(1.0, 1.0, 1.0, 1.0)),
                    background_color: Some(rgba(0.0, 0.0, 0.0, 0.6)),
                    ..TextAnnotation::default()
                });
                // What the hand actually did since the chunk's observation.
                let trail: Vec<Point2> = self
                    .keypoints
                    .iter()
                    .filter(|(s, _)| *s >= t.obs_step && *s <= step)
                    .filter_map(|(_, kp)| kp.iter().find(|(x, _)| x == view).map(|(_, xy)| *xy))
                    .map(|kp| point(0.5 * (kp[0] + kp[2]), 0.5 * (kp[1] + kp[3])))
                    .collect();
                if trail.len() > 1 {
                    ann.points.push(line(
                        trail,
                        rgba(0.0, 0.9, 1.0, 1.0),
                        2.0,
                        points_annotation::Type::LineStrip,
                    ));
                }
            }
        }
        if let Some(kp) = keypoints_at(step) {
            ann.points.push(PointsAnnotation {
                timestamp: stamp,
                r#type: points_annotation::Type::Points as i32,
                points: vec![
                    point(kp[0], kp[1]),
                    point(kp[2], kp[3]),
                    point(kp[4], kp[5]),
                ],
                outline_color: Some(rgba(0.0, 0.9, 1.0, 1.0)),
                fill_color: Some(rgba(0.0, 0.9, 1.0, 1.0)),
                thickness: 4.0,
                ..PointsAnnotation::default()
            });
        }
        ann
    }
}

fn is_chosen(t: &Tracks, c: usize) -> bool {
    t.motion_k == 1 || c == t.chosen
}

/// Candidate `c`'s centre per future step in view `v`, integrated from its per-step change
/// (motion components 0 and 1) starting at `centre0`.
fn centre_track(t: &Tracks, c: usize, v: usize, centre0: [f32; 2]) -> Vec<[f32; 2]> {
    let mut p = centre0;
    let mut out = Vec::with_capacity(t.horizon + 1);
    out.push(p);
    for h in 0..t.horizon {
        let base = ((c * t.horizon + h) * t.views.len() + v) * t.motion_dim;
        let (dx, dy) = (t.motion[base], t.motion[base + 1]);
        if dx.is_finite() && dy.is_finite() {
            p = [p[0] + dx, p[1] + dy];
        }
        out.push(p);
    }
    out
}

/// Red (lowest score of the chunk) through yellow to green (highest); grey without scores.
fn score_colour(score: Option<f32>, lo: f32, hi: f32) -> Color {
    match score {
        Some(s) if s.is_finite() && hi > lo => {
            let x = f64::from((s - lo) / (hi - lo));
            rgba((2.0 * (1.0 - x)).min(1.0), (2.0 * x).min(1.0), 0.1, 0.9)
        }
        Some(s) if s.is_finite() => rgba(0.2, 1.0, 0.1, 0.9),
        _ => rgba(0.7, 0.7, 0.7, 0.9),
    }
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn point(x: f32, y: f32) -> Point2 {
    Point2 {
        x: f64::from(x),
        y: f64::from(y),
    }
}

/// `base` → `tcp` from a state whose first six values are the TCP position (m) and rotation
/// vector (axis × angle, rad) in the arm's base frame (mowam's arm state); `None` for a
/// shorter state or a non-finite one.
fn tcp_transform(state: &[f32], time_ns: u64) -> Option<Vec<u8>> {
    let s: [f32; 6] = state.get(..6)?.try_into().ok()?;
    if s.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let rv = nalgebra::Vector3::new(f64::from(s[3]), f64::from(s[4]), f64::from(s[5]));
    let q = nalgebra::UnitQuaternion::from_scaled_axis(rv);
    Some(
        FrameTransform {
            timestamp: Some(timestamp(time_ns)),
            parent_frame_id: "base".into(),
            child_frame_id: "tcp".into(),
            translation: Some(Vector3 {
                x: f64::from(s[0]),
                y: f64::from(s[1]),
                z: f64::from(s[2]),
            }),
            rotation: Some(Quaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            }),
        }
        .encode_to_vec(),
    )
}

fn frames_msg(frames: &[(u64, u64)]) -> Vec<proto::Frame> {
    frames
        .iter()
        .map(|&(exposure_ns, sequence)| proto::Frame {
            exposure_ns,
            sequence,
        })
        .collect()
}

/// The body of a `foxglove.Log` message.
pub(crate) fn log_body(time_ns: u64, level: LogLevel, text: &str) -> Vec<u8> {
    Log {
        timestamp: Some(timestamp(time_ns)),
        level: i32::from(level.foxglove_level()),
        message: text.into(),
        name: "mowam".into(),
        file: String::new(),
        line: 0,
    }
    .encode_to_vec()
}

/// Foxglove's timestamp of a run-clock time (seconds saturate past year 2106 of run time).
pub(crate) fn timestamp(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    // Below 1e9: fits.
    Timestamp::new(sec, (ns % 1_000_000_000) as u32)
}

/// One image message per view, stamped with the view's exposure time when `frames` has one
/// (else `time_ns`), with that exposure time.
fn encode_images(
    images: &Images,
    time_ns: u64,
    frames: &[(u64, u64)],
    topic: fn(String) -> OutTopic,
) -> Result<Vec<(Outgoing, u64)>, String> {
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
    if total != data.len() || per_view == 0 || u32::try_from(row).is_err() {
        return Err(format!(
            "images hold {} bytes; {} views × {height} × {width} × 3 = {total} expected",
            data.len(),
            views.len()
        ));
    }
    Ok(views
        .iter()
        .zip(data.chunks_exact(per_view))
        .enumerate()
        .map(|(v, (view, pixels))| {
            let exposure = frames.get(v).map_or(time_ns, |f| f.0);
            let body = RawImage {
                timestamp: Some(timestamp(exposure)),
                frame_id: view.clone(),
                width: *width,
                height: *height,
                encoding: "rgb8".into(),
                // Fits: checked above.
                step: row as u32,
                data: foxglove::bytes::Bytes::copy_from_slice(pixels),
            }
            .encode_to_vec();
            (
                Outgoing {
                    topic: topic(view.clone()),
                    body,
                },
                exposure,
            )
        })
        .collect())
}

/// Schema name of a camera channel.
#[cfg(test)]
const RAW_IMAGE_SCHEMA_NAME: &str = "foxglove.RawImage";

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
            candidates_action: vec![],
            candidates_motion: vec![],
            noise_seed: 9,
            delay_steps: 1,
            input: None,
        }
    }

    #[test]
    fn bad_sizes_are_reasons_not_panics() {
        let mut enc = Encoder::default();
        let mut out = Vec::new();
        assert!(enc.encode(&chunk(vec![0.0; 5], vec![]), &mut out).is_err());
        assert!(enc
            .encode(&chunk(vec![0.0; 6], vec![0.0; 3]), &mut out)
            .is_err());
        let mut wrong_k = chunk(vec![0.0; 6], vec![0.0; 20]);
        if let Record::Chunk {
            candidates_action, ..
        } = &mut wrong_k
        {
            *candidates_action = vec![0.0; 7];
        }
        assert!(enc.encode(&wrong_k, &mut out).is_err());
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
            keypoints: vec![],
        };
        assert!(enc.encode(&obs(vec![0; 3], 1), &mut out).is_err());
        assert!(enc.encode(&obs(vec![], u32::MAX), &mut out).is_err());
        assert!(out.is_empty(), "nothing is written for a bad record");
    }

    #[test]
    fn tracks_start_at_the_keypoints_and_integrate_the_centre() {
        let mut enc = Encoder::default();
        let mut out = Vec::new();
        let kp = [10.0, 20.0, 30.0, 20.0, 20.0, 30.0];
        let obs = |step, images| Record::Observation {
            step,
            time_ns: step * 10,
            state: vec![0.0; 8],
            frames: vec![],
            images,
            keypoints: vec![("front".into(), kp)],
        };
        enc.encode(&obs(2, None), &mut out).unwrap();
        // K = 2, H = 2, one view, D = 10: candidate 1 moves +1 px in x per step.
        let mut cm = vec![0.0; 2 * 2 * 10];
        cm[20] = 1.0;
        cm[30] = 1.0;
        let mut c = chunk(vec![0.0; 6], cm[20..].to_vec());
        if let Record::Chunk {
            candidates_motion,
            scores,
            ..
        } = &mut c
        {
            *candidates_motion = cm;
            *scores = vec![0.1, 0.9];
        }
        enc.encode(&c, &mut out).unwrap();
        out.clear();
        let images = Images {
            views: vec!["front".into()],
            height: 4,
            width: 4,
            data: vec![0; 48],
        };
        enc.encode(&obs(3, Some(images)), &mut out).unwrap();
        let ann = out
            .iter()
            .find(|o| o.topic == OutTopic::Annotations("front".into()))
            .unwrap();
        let ann = ImageAnnotations::decode(ann.body.as_slice()).unwrap();
        // Candidate 0 (thin), chosen candidate 1 (outline, line, two fingertips), trail, points.
        let chosen = &ann.points[2];
        let xs: Vec<f64> = chosen.points.iter().map(|p| p.x).collect();
        assert_eq!(xs, vec![20.0, 21.0, 22.0]);
        assert_eq!(chosen.points[0].y, 20.0);
        assert_eq!(
            ann.points[0].points.iter().map(|p| p.x).collect::<Vec<_>>(),
            vec![20.0; 3]
        );
        assert!(ann.texts[0].text.contains("chosen 1"));
        let last = ann.points.last().unwrap();
        assert_eq!(last.r#type, points_annotation::Type::Points as i32);
    }

    #[test]
    fn every_schema_has_a_descriptor() {
        for k in SchemaKind::ALL {
            let s = k.spec();
            assert!(!s.name.is_empty() && !s.data.is_empty(), "{k:?}");
        }
        assert_eq!(SchemaKind::RawImage.spec().name, RAW_IMAGE_SCHEMA_NAME);
    }
}
