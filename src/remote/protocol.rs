//! The messages of the remote-policy protocol (docs/remote-policy.md): metadata, observation
//! and reply, encoded and decoded for both ends, checked against the bundle.

use ndarray::{Array1, Array2, Array3, Array4, Ix1, Ix2, Ix3, Ix4};
use rmpv::Value;

use super::wire::{self, get, key_text, map, NdArray};
use crate::{
    bundle::{Bundle, MOTION_COMPONENTS},
    policy::{Chunk, Guidance, Noise, Observation},
};

/// Version of mowam's extensions to openpi's protocol (the `mowam/…` keys); metadata says it.
/// 2 added `mowam/guidance_motion`.
pub const PROTOCOL: u64 = 2;

/// Prefix of an image key: `observation/<view>`.
pub const IMAGE_PREFIX: &str = "observation/";
/// The state key.
pub const STATE_KEY: &str = "observation/state";
/// The instruction key.
pub const PROMPT_KEY: &str = "prompt";

/// The optional keys a mowam server takes besides the observation.
pub const EXTENSION_KEYS: [&str; 9] = [
    "mowam/candidates",
    "mowam/seed",
    "mowam/noise_action",
    "mowam/noise_motion",
    "mowam/guidance_actions",
    "mowam/guidance_weights",
    "mowam/guidance_motion",
    "mowam/step",
    "mowam/time_ns",
];

/// What a server says about itself in its metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct ServerInfo {
    /// A mowam server: chunks with motion, scores and the mowam extensions.
    pub mowam: Option<MowamServer>,
    /// The metadata's keys, for the start-up line about a server that is not mowam.
    pub keys: Vec<String>,
}

/// The metadata of a mowam server that the client checks and reports.
#[derive(Debug, Clone, PartialEq)]
pub struct MowamServer {
    /// mowam's version on the server.
    pub version: String,
    /// The bundle's name.
    pub bundle: String,
    /// Whether the bundle has a verifier (K > 1 possible).
    pub verifier: bool,
    /// The largest K the server takes.
    pub candidates_max: usize,
    /// Where the server's graphs run.
    pub provider: String,
}

/// The metadata a server sends on connect.
pub fn metadata(
    bundle: &Bundle,
    provider: &str,
    candidates_default: usize,
    candidates_max: usize,
    max_message_bytes: usize,
) -> Value {
    let m = &bundle.manifest;
    let strings = |v: &[String]| Value::Array(v.iter().map(|s| Value::from(s.as_str())).collect());
    let instructions: Vec<String> = bundle.instructions.iter().map(|i| i.text.clone()).collect();
    map(vec![
        ("server", Value::from("mowam")),
        ("version", Value::from(env!("CARGO_PKG_VERSION"))),
        ("protocol", Value::from(PROTOCOL)),
        ("bundle", Value::from(m.name.as_str())),
        ("format", Value::from(m.format)),
        ("views", strings(&m.observation.views)),
        ("image_height", Value::from(m.observation.height)),
        ("image_width", Value::from(m.observation.width)),
        ("state_dim", Value::from(m.observation.state_dim)),
        ("action_horizon", Value::from(m.action.horizon)),
        ("action_dim", Value::from(m.action.dim)),
        ("motion_views", strings(m.motion_views())),
        ("execute", Value::from(m.control.execute)),
        ("control_rate_hz", Value::from(m.control.rate_hz)),
        ("instructions", strings(&instructions)),
        (
            "verifier",
            Value::from(bundle.graphs.contains_key(&crate::bundle::Role::Verifier)),
        ),
        ("candidates_max", Value::from(candidates_max)),
        ("candidates_default", Value::from(candidates_default)),
        ("provider", Value::from(provider)),
        ("max_message_bytes", Value::from(max_message_bytes)),
    ])
}

/// Reads a server's metadata and, for a mowam server, checks that it serves the interface of
/// the local bundle (views, sizes, rate, the instruction the run uses).
pub fn check_metadata(value: &Value, bundle: &Bundle, prompt: &str) -> Result<ServerInfo, String> {
    let m = value.as_map().ok_or_else(|| {
        format!(
            "metadata is a msgpack {}, expected a map",
            wire::kind(value)
        )
    })?;
    let keys = m
        .iter()
        .filter_map(|(k, _)| key_text(k).map(str::to_string))
        .collect();
    if get(m, "server").and_then(Value::as_str) != Some("mowam") {
        return Ok(ServerInfo { mowam: None, keys });
    }
    let man = &bundle.manifest;
    let text = |k: &str| get(m, k).and_then(Value::as_str).map(str::to_string);
    let int = |k: &str| get(m, k).and_then(wire::unsigned);
    let strings = |k: &str| -> Option<Vec<String>> {
        get(m, k)?
            .as_array()?
            .iter()
            .map(|v| v.as_str().map(str::to_string))
            .collect()
    };
    let protocol = int("protocol").unwrap_or(0);
    if protocol != PROTOCOL {
        return Err(format!(
            "the server speaks mowam protocol {protocol}, this client {PROTOCOL}; run the same mowam version on both sides"
        ));
    }
    let mut differ = Vec::new();
    let mut same = |what: &str, theirs: Option<String>, ours: String| {
        let theirs = theirs.unwrap_or_else(|| "nothing".into());
        if theirs != ours {
            differ.push(format!("{what}: server {theirs}, here {ours}"));
        }
    };
    let show = |v: Option<Vec<String>>| v.map(|v| format!("{v:?}"));
    same(
        "views",
        show(strings("views")),
        format!("{:?}", man.observation.views),
    );
    same(
        "image size",
        int("image_height")
            .zip(int("image_width"))
            .map(|(h, w)| format!("{h}x{w}")),
        format!("{}x{}", man.observation.height, man.observation.width),
    );
    same(
        "state_dim",
        int("state_dim").map(|v| v.to_string()),
        man.observation.state_dim.to_string(),
    );
    same(
        "action chunk",
        int("action_horizon")
            .zip(int("action_dim"))
            .map(|(h, a)| format!("[{h}, {a}]")),
        format!("[{}, {}]", man.action.horizon, man.action.dim),
    );
    same(
        "motion_views",
        show(strings("motion_views")),
        format!("{:?}", man.motion_views()),
    );
    same(
        "control_rate_hz",
        get(m, "control_rate_hz")
            .and_then(wire::number)
            .map(|v| v.to_string()),
        man.control.rate_hz.to_string(),
    );
    if !differ.is_empty() {
        return Err(format!(
            "the server's bundle {:?} does not serve this robot's interface (bundle {:?}): {}; give both sides the same bundle",
            text("bundle").unwrap_or_default(),
            man.name,
            differ.join("; ")
        ));
    }
    let instructions = strings("instructions").unwrap_or_default();
    if !instructions.iter().any(|i| i == prompt) {
        return Err(format!(
            "the server's bundle has no instruction {prompt:?}; it knows: {}",
            quoted(&instructions)
        ));
    }
    Ok(ServerInfo {
        mowam: Some(MowamServer {
            version: text("version").unwrap_or_default(),
            bundle: text("bundle").unwrap_or_default(),
            verifier: get(m, "verifier").and_then(Value::as_bool).unwrap_or(false),
            candidates_max: int("candidates_max").unwrap_or(1) as usize,
            provider: text("provider").unwrap_or_default(),
        }),
        keys,
    })
}

fn quoted(v: &[String]) -> String {
    if v.is_empty() {
        return "none".into();
    }
    v.iter()
        .map(|s| format!("{s:?}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// What the client adds for a mowam server.
#[derive(Debug, Clone, Copy)]
pub struct Extensions<'a> {
    /// K.
    pub candidates: usize,
    /// Noise: a seed or the tensors.
    pub noise: &'a Noise,
    /// Inpainting guidance, in model units.
    pub guidance: Option<&'a Guidance>,
    /// Control step of the observation.
    pub step: u64,
    /// Its timestamp (ns on the client's clock).
    pub time_ns: u64,
}

/// The observation message: `observation/<view>` per view, the state, the prompt, and the
/// mowam extensions when given.
pub fn encode_request(
    obs: &Observation,
    views: &[String],
    prompt: &str,
    ext: Option<Extensions<'_>>,
) -> Vec<u8> {
    let mut entries: Vec<(String, Value)> = views
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let img = obs.images.index_axis(ndarray::Axis(0), i);
            (
                format!("{IMAGE_PREFIX}{v}"),
                NdArray::from_u8(img).to_value(),
            )
        })
        .collect();
    entries.push((
        STATE_KEY.into(),
        NdArray::from_f32(obs.state.view()).to_value(),
    ));
    entries.push((PROMPT_KEY.into(), Value::from(prompt)));
    if let Some(e) = ext {
        match e.noise {
            Noise::Seeded(seed) => {
                entries.push(("mowam/candidates".into(), Value::from(e.candidates)));
                entries.push(("mowam/seed".into(), Value::from(*seed)));
            }
            Noise::Given { action, motion } => {
                entries.push((
                    "mowam/noise_action".into(),
                    NdArray::from_f32(action.view()).to_value(),
                ));
                entries.push((
                    "mowam/noise_motion".into(),
                    NdArray::from_f32(motion.view()).to_value(),
                ));
            }
        }
        if let Some(g) = e.guidance {
            entries.push((
                "mowam/guidance_actions".into(),
                NdArray::from_f32(g.actions.view()).to_value(),
            ));
            entries.push((
                "mowam/guidance_weights".into(),
                NdArray::from_f32(g.weights.view()).to_value(),
            ));
            if let Some(m) = &g.motion {
                entries.push((
                    "mowam/guidance_motion".into(),
                    NdArray::from_f32(m.view()).to_value(),
                ));
            }
        }
        entries.push(("mowam/step".into(), Value::from(e.step)));
        entries.push(("mowam/time_ns".into(), Value::from(e.time_ns)));
    }
    wire::pack(&Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    ))
}

/// An observation as a mowam server received it, checked against its bundle.
#[derive(Debug, Clone)]
pub struct Request {
    /// Images and state.
    pub obs: Observation,
    /// Index of the instruction in the bundle.
    pub instruction: usize,
    /// K, when the request fixes it.
    pub candidates: Option<usize>,
    /// The noise seed, when the request gives one.
    pub seed: Option<u64>,
    /// The noise tensors, when the request gives them (K from them).
    pub noise: Option<Noise>,
    /// Inpainting guidance, in model units.
    pub guidance: Option<Guidance>,
    /// Echoed: `mowam/step`.
    pub step: Option<u64>,
    /// Echoed: `mowam/time_ns`.
    pub time_ns: Option<u64>,
}

/// Decodes and checks an observation message against `bundle`; the error is the reason sent
/// back to the client.
pub fn decode_request(bytes: &[u8], bundle: &Bundle) -> Result<Request, String> {
    let value = wire::unpack(bytes).map_err(|e| format!("malformed msgpack: {e}"))?;
    let m = value.as_map().ok_or_else(|| {
        format!(
            "the observation is a msgpack {}, expected a map",
            wire::kind(&value)
        )
    })?;
    let man = &bundle.manifest;
    let d = bundle.dims;
    let views = &man.observation.views;
    let accepted = || {
        let mut keys: Vec<String> = views.iter().map(|v| format!("{IMAGE_PREFIX}{v}")).collect();
        keys.extend([STATE_KEY, PROMPT_KEY].map(String::from));
        keys.extend(EXTENSION_KEYS.map(String::from));
        keys.join(", ")
    };
    for (k, _) in m {
        let known = key_text(k).is_some_and(|k| {
            k == STATE_KEY
                || k == PROMPT_KEY
                || EXTENSION_KEYS.contains(&k)
                || k.strip_prefix(IMAGE_PREFIX)
                    .is_some_and(|v| views.iter().any(|w| w == v))
        });
        if !known {
            return Err(format!(
                "unknown key {}; this server takes: {}",
                key_text(k).map_or_else(
                    || format!("of type {}", wire::kind(k)),
                    |k| format!("{k:?}")
                ),
                accepted()
            ));
        }
    }
    let array = |key: &str| -> Result<Option<NdArray>, String> {
        get(m, key)
            .map(|v| NdArray::from_value(v, key).map_err(|e| e.0))
            .transpose()
    };
    let mut images = Array4::<u8>::zeros((d.views, d.height, d.width, 3));
    for (i, view) in views.iter().enumerate() {
        let key = format!("{IMAGE_PREFIX}{view}");
        let a = array(&key)?.ok_or_else(|| {
            format!(
                "missing {key:?}: one uint8 [height, width, 3] image per view ({})",
                views.join(", ")
            )
        })?;
        let img = a.to_u8(&key).map_err(|e| e.0)?;
        if img.shape() != [d.height, d.width, 3] {
            return Err(format!(
                "{key} is {:?}, the bundle needs [{}, {}, 3] uint8 RGB (resize on the client)",
                img.shape(),
                d.height,
                d.width
            ));
        }
        images.index_axis_mut(ndarray::Axis(0), i).assign(&img);
    }
    let state = array(STATE_KEY)?
        .ok_or_else(|| format!("missing {STATE_KEY:?}: float32 [{}]", d.state_dim))?
        .to_f32(STATE_KEY)
        .map_err(|e| e.0)?;
    let state = shaped::<Ix1>(state, STATE_KEY, &[d.state_dim])?;
    if let Some(i) = state.iter().position(|v| !v.is_finite()) {
        return Err(format!(
            "{STATE_KEY}[{i}] is {}; the state must be finite numbers",
            state[i]
        ));
    }
    let obs = Observation { images, state };
    obs.check(&d).map_err(|e| e.to_string())?;
    let prompt = match get(m, PROMPT_KEY) {
        Some(Value::String(s)) => s.as_str().unwrap_or_default().to_string(),
        Some(other) => {
            return Err(format!(
                "{PROMPT_KEY:?} is a msgpack {}, expected str",
                wire::kind(other)
            ))
        }
        None => return Err(format!("missing {PROMPT_KEY:?}: the instruction text")),
    };
    let instruction = bundle
        .instructions
        .iter()
        .position(|i| i.text == prompt)
        .ok_or_else(|| {
            format!(
                "unknown prompt {prompt:?}; this server's bundle knows: {}",
                bundle.instruction_list()
            )
        })?;
    let uint = |key: &str| -> Result<Option<u64>, String> {
        get(m, key)
            .map(|v| {
                wire::unsigned(v).ok_or_else(|| format!("{key} is not a non-negative integer"))
            })
            .transpose()
    };
    let candidates = uint("mowam/candidates")?
        .map(|k| usize::try_from(k).map_err(|_| format!("mowam/candidates {k} is too large")))
        .transpose()?;
    let noise = match (array("mowam/noise_action")?, array("mowam/noise_motion")?) {
        (None, None) => None,
        (Some(a), Some(mo)) => {
            let a = a.to_f32("mowam/noise_action").map_err(|e| e.0)?;
            let mo = mo.to_f32("mowam/noise_motion").map_err(|e| e.0)?;
            let k = a.shape().first().copied().unwrap_or(0);
            let action: Array3<f32> =
                shaped::<Ix3>(a, "mowam/noise_action", &[k, d.horizon, d.action_dim])?;
            let motion: Array4<f32> = shaped::<Ix4>(
                mo,
                "mowam/noise_motion",
                &[k, d.horizon, d.motion_views, MOTION_COMPONENTS],
            )?;
            if candidates.is_some_and(|c| c != k) {
                return Err(format!(
                    "mowam/candidates disagrees with mowam/noise_action, which holds {k} candidates; drop one"
                ));
            }
            Some(Noise::Given { action, motion })
        }
        _ => return Err("give both mowam/noise_action and mowam/noise_motion, or neither".into()),
    };
    let guidance = match (
        array("mowam/guidance_actions")?,
        array("mowam/guidance_weights")?,
    ) {
        (None, None) => None,
        (Some(a), Some(w)) => {
            let actions: Array2<f32> = shaped::<Ix2>(
                a.to_f32("mowam/guidance_actions").map_err(|e| e.0)?,
                "mowam/guidance_actions",
                &[d.horizon, d.action_dim],
            )?;
            let weights: Array1<f32> = shaped::<Ix1>(
                w.to_f32("mowam/guidance_weights").map_err(|e| e.0)?,
                "mowam/guidance_weights",
                &[d.horizon],
            )?;
            if let Some(i) = actions.iter().position(|v| !v.is_finite()) {
                return Err(format!(
                    "mowam/guidance_actions holds a non-finite value at flat index {i}"
                ));
            }
            if let Some(i) = weights.iter().position(|w| !(0.0..=1.0).contains(w)) {
                return Err(format!(
                    "mowam/guidance_weights[{i}] is {}; weights are in [0, 1]",
                    weights[i]
                ));
            }
            let motion = match array("mowam/guidance_motion")? {
                None => None,
                Some(_) if !d.has_motion() => {
                    return Err("mowam/guidance_motion was given, but the server's bundle is action-only (no [motion]); send no motion guidance".into())
                }
                Some(mo) => {
                    let motion: Array3<f32> = shaped::<Ix3>(
                        mo.to_f32("mowam/guidance_motion").map_err(|e| e.0)?,
                        "mowam/guidance_motion",
                        &[d.horizon, d.motion_views, MOTION_COMPONENTS],
                    )?;
                    if let Some(i) = motion.iter().position(|v| !v.is_finite()) {
                        return Err(format!(
                            "mowam/guidance_motion holds a non-finite value at flat index {i}"
                        ));
                    }
                    Some(motion)
                }
            };
            Some(Guidance {
                actions,
                weights,
                motion,
            })
        }
        (None, Some(_)) | (Some(_), None) => {
            return Err(
                "give both mowam/guidance_actions and mowam/guidance_weights, or neither".into(),
            )
        }
    };
    if guidance.is_none() && array("mowam/guidance_motion")?.is_some() {
        return Err("mowam/guidance_motion needs mowam/guidance_actions and mowam/guidance_weights (its rows take their weights)".into());
    }
    Ok(Request {
        obs,
        instruction,
        candidates,
        seed: uint("mowam/seed")?,
        noise,
        guidance,
        step: uint("mowam/step")?,
        time_ns: uint("mowam/time_ns")?,
    })
}

/// `a` as a `D`-dimensional array of exactly `want`.
fn shaped<D: ndarray::Dimension>(
    a: ndarray::ArrayD<f32>,
    what: &str,
    want: &[usize],
) -> Result<ndarray::Array<f32, D>, String> {
    if a.shape() != want {
        return Err(format!("{what} is {:?}, expected {want:?}", a.shape()));
    }
    a.into_dimensionality::<D>()
        .map_err(|e| format!("{what}: {e}"))
}

/// Time the request spent waiting and in inference, for `server_timing`.
#[derive(Debug, Clone, Copy, Default)]
pub struct ServerTiming {
    /// In the inference thread's policy call (ms).
    pub infer_ms: f64,
    /// Waiting for the inference thread (ms).
    pub queue_ms: f64,
}

/// The reply to a request.
pub fn encode_reply(chunk: &Chunk, timing: ServerTiming, req: &Request) -> Vec<u8> {
    let mut entries = vec![
        ("actions", NdArray::from_f32(chunk.action.view()).to_value()),
        ("motion", NdArray::from_f32(chunk.motion.view()).to_value()),
        (
            "candidates_actions",
            NdArray::from_f32(chunk.candidates_action.view()).to_value(),
        ),
        (
            "candidates_motion",
            NdArray::from_f32(chunk.candidates_motion.view()).to_value(),
        ),
        (
            "scores",
            chunk
                .scores
                .as_ref()
                .map_or(Value::Nil, |s| NdArray::from_f32(s.view()).to_value()),
        ),
        ("chosen", Value::from(chunk.chosen)),
        (
            "server_timing",
            map(vec![
                ("infer_ms", Value::from(timing.infer_ms)),
                ("queue_ms", Value::from(timing.queue_ms)),
            ]),
        ),
    ];
    if let Some(s) = req.step {
        entries.push(("mowam/step", Value::from(s)));
    }
    if let Some(t) = req.time_ns {
        entries.push(("mowam/time_ns", Value::from(t)));
    }
    wire::pack(&map(entries))
}

/// A reply as the client reads it.
#[derive(Debug, Clone)]
pub struct Reply {
    /// `[H, A]`, raw units.
    pub action: Array2<f32>,
    /// `[H, Vm, 10]`; `None` from a server that is not mowam.
    pub motion: Option<Array3<f32>>,
    /// `[K, H, A]`; `None` from a server that is not mowam.
    pub candidates_action: Option<Array3<f32>>,
    /// `[K, H, Vm, 10]`; `None` from a server that is not mowam.
    pub candidates_motion: Option<Array4<f32>>,
    /// `[K]`, when a verifier ran.
    pub scores: Option<Array1<f32>>,
    /// The executed candidate.
    pub chosen: usize,
    /// The server's `server_timing`, as far as it gave one.
    pub timing: ServerTiming,
    /// `mowam/step` echoed.
    pub step: Option<u64>,
}

/// Decodes and checks a reply against `bundle`: actions `[H, A]` of finite numbers; with a
/// mowam server also motion, candidates, scores and `chosen`, consistent with each other.
pub fn decode_reply(bytes: &[u8], bundle: &Bundle, mowam: bool) -> Result<Reply, String> {
    let value = wire::unpack(bytes).map_err(|e| format!("malformed msgpack reply: {e}"))?;
    let m = value.as_map().ok_or_else(|| {
        format!(
            "the reply is a msgpack {}, expected a map",
            wire::kind(&value)
        )
    })?;
    let d = bundle.dims;
    let f32s = |key: &str| -> Result<Option<ndarray::ArrayD<f32>>, String> {
        match get(m, key) {
            None | Some(Value::Nil) => Ok(None),
            Some(v) => {
                let a = NdArray::from_value(v, key)
                    .and_then(|a| a.to_f32(key))
                    .map_err(|e| e.0)?;
                if let Some(i) = a.iter().position(|x| !x.is_finite()) {
                    return Err(format!("{key} holds a non-finite value at flat index {i}; nothing of this chunk is used"));
                }
                Ok(Some(a))
            }
        }
    };
    let action = f32s("actions")?.ok_or("the reply has no \"actions\"")?;
    let action: Array2<f32> = shaped::<Ix2>(action, "actions", &[d.horizon, d.action_dim])
        .map_err(|e| format!("{e} (the local bundle's [horizon, action dim])"))?;
    let timing = get(m, "server_timing")
        .and_then(Value::as_map)
        .map(|t| ServerTiming {
            infer_ms: get(t, "infer_ms")
                .and_then(wire::number)
                .unwrap_or(f64::NAN),
            queue_ms: get(t, "queue_ms").and_then(wire::number).unwrap_or(0.0),
        })
        .unwrap_or(ServerTiming {
            infer_ms: f64::NAN,
            queue_ms: 0.0,
        });
    let step = get(m, "mowam/step").and_then(wire::unsigned);
    if !mowam {
        return Ok(Reply {
            action,
            motion: None,
            candidates_action: None,
            candidates_motion: None,
            scores: None,
            chosen: 0,
            timing,
            step,
        });
    }
    let motion = f32s("motion")?.ok_or("the mowam reply has no \"motion\"")?;
    let motion: Array3<f32> = shaped::<Ix3>(
        motion,
        "motion",
        &[d.horizon, d.motion_views, MOTION_COMPONENTS],
    )?;
    let cands =
        f32s("candidates_actions")?.ok_or("the mowam reply has no \"candidates_actions\"")?;
    let k = cands.shape().first().copied().unwrap_or(0);
    let cands: Array3<f32> =
        shaped::<Ix3>(cands, "candidates_actions", &[k, d.horizon, d.action_dim])?;
    let scores = f32s("scores")?
        .map(|s| shaped::<Ix1>(s, "scores", &[k]))
        .transpose()?;
    let chosen = get(m, "chosen")
        .and_then(wire::unsigned)
        .and_then(|c| usize::try_from(c).ok())
        .filter(|&c| c < k)
        .ok_or_else(|| {
            format!("the reply's \"chosen\" is missing or not below its {k} candidates")
        })?;
    if cands.index_axis(ndarray::Axis(0), chosen) != action {
        return Err(format!(
            "the reply's actions are not candidate {chosen} of candidates_actions"
        ));
    }
    let cand_motion =
        f32s("candidates_motion")?.ok_or("the mowam reply has no \"candidates_motion\"")?;
    let cand_motion: Array4<f32> = shaped::<Ix4>(
        cand_motion,
        "candidates_motion",
        &[k, d.horizon, d.motion_views, MOTION_COMPONENTS],
    )?;
    if cand_motion.index_axis(ndarray::Axis(0), chosen) != motion {
        return Err(format!(
            "the reply's motion is not candidate {chosen} of candidates_motion"
        ));
    }
    Ok(Reply {
        action,
        motion: Some(motion),
        candidates_action: Some(cands),
        candidates_motion: Some(cand_motion),
        scores,
        chosen,
        timing,
        step,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array1;

    fn tiny() -> Bundle {
        Bundle::open(concat!(env!("CARGO_MANIFEST_DIR"), "/models/mowam-tiny")).unwrap()
    }

    fn observation(b: &Bundle) -> Observation {
        let d = b.dims;
        Observation {
            images: Array4::from_elem((d.views, d.height, d.width, 3), 7u8),
            state: Array1::from_elem(d.state_dim, 0.25f32),
        }
    }

    /// Our own request with `edit` applied to its map, decoded by the server side.
    fn decoded(b: &Bundle, edit: impl FnOnce(&mut Vec<(Value, Value)>)) -> Result<Request, String> {
        let prompt = b.instructions[0].text.clone();
        let bytes = encode_request(
            &observation(b),
            &b.manifest.observation.views,
            &prompt,
            Some(Extensions {
                candidates: 2,
                noise: &Noise::Seeded(9),
                guidance: None,
                step: 41,
                time_ns: 5,
            }),
        );
        let mut v = wire::unpack(&bytes).unwrap();
        if let Value::Map(m) = &mut v {
            edit(m);
        }
        decode_request(&wire::pack(&v), b)
    }

    fn set(m: &mut Vec<(Value, Value)>, key: &str, value: Value) {
        m.retain(|(k, _)| key_text(k) != Some(key));
        m.push((Value::from(key), value));
    }

    #[test]
    fn a_request_round_trips_with_its_extensions() {
        let b = tiny();
        let r = decoded(&b, |_| {}).unwrap();
        assert_eq!(r.obs.images, observation(&b).images);
        assert_eq!(r.obs.state, observation(&b).state);
        assert_eq!((r.instruction, r.candidates, r.seed), (0, Some(2), Some(9)));
        assert_eq!((r.step, r.time_ns), (Some(41), Some(5)));
    }

    #[test]
    fn motion_guidance_rides_with_the_action_guidance() {
        let b = tiny();
        let d = b.dims;
        let g = Guidance::ramp(
            Array2::from_shape_fn((d.horizon, d.action_dim), |(i, j)| (i + j) as f32 * 0.1),
            2,
            5,
        )
        .with_motion(Array3::from_shape_fn(
            (d.horizon, d.motion_views, MOTION_COMPONENTS),
            |(i, _, c)| (i * 10 + c) as f32 * 0.01,
        ));
        let bytes = encode_request(
            &observation(&b),
            &b.manifest.observation.views,
            &b.instructions[0].text,
            Some(Extensions {
                candidates: 2,
                noise: &Noise::Seeded(1),
                guidance: Some(&g),
                step: 3,
                time_ns: 0,
            }),
        );
        let r = decode_request(&bytes, &b).unwrap();
        assert_eq!(r.guidance.as_ref(), Some(&g));

        // Motion guidance alone, of the wrong shape, or non-finite: refused by name.
        let motion = |m: Array3<f32>| NdArray::from_f32(m.view()).to_value();
        let e = decoded(&b, |m| {
            set(
                m,
                "mowam/guidance_motion",
                motion(Array3::zeros((d.horizon, d.motion_views, 10))),
            )
        })
        .unwrap_err();
        assert!(e.contains("needs mowam/guidance_actions"), "{e}");
        let with = |bad: Array3<f32>| {
            let mut map = match wire::unpack(&bytes).unwrap() {
                Value::Map(m) => m,
                _ => unreachable!(),
            };
            set(&mut map, "mowam/guidance_motion", motion(bad));
            decode_request(&wire::pack(&Value::Map(map)), &b).unwrap_err()
        };
        let e = with(Array3::zeros((d.horizon, d.motion_views + 1, 10)));
        assert!(e.contains("mowam/guidance_motion"), "{e}");
        let mut nan = Array3::zeros((d.horizon, d.motion_views, 10));
        nan[[1, 0, 2]] = f32::NAN;
        let e = with(nan);
        assert!(e.contains("non-finite"), "{e}");
    }

    #[test]
    fn bad_requests_name_what_is_wrong() {
        let b = tiny();
        let view = format!("{IMAGE_PREFIX}{}", b.manifest.observation.views[0]);
        let d = b.dims;
        type Edit = Box<dyn FnOnce(&mut Vec<(Value, Value)>)>;
        let cases: Vec<(Edit, &str)> = vec![
            (
                Box::new(|m| set(m, "extra", Value::Nil)),
                "unknown key \"extra\"",
            ),
            (
                Box::new({
                    let v = view.clone();
                    move |m| m.retain(|(k, _)| key_text(k) != Some(&v))
                }),
                "missing",
            ),
            (
                Box::new({
                    let v = view.clone();
                    move |m| {
                        let img = ndarray::Array3::<f32>::zeros((d.height, d.width, 3));
                        set(m, &v, NdArray::from_f32(img.view()).to_value())
                    }
                }),
                "expected uint8",
            ),
            (
                Box::new({
                    let v = view.clone();
                    move |m| {
                        let img = ndarray::Array3::<u8>::zeros((d.height + 1, d.width, 3));
                        set(m, &v, NdArray::from_u8(img.view()).to_value())
                    }
                }),
                "resize on the client",
            ),
            (
                Box::new(|m| set(m, PROMPT_KEY, Value::from("dance"))),
                "this server's bundle knows",
            ),
            (
                Box::new(|m| {
                    set(
                        m,
                        STATE_KEY,
                        NdArray::from_f32(ndarray::arr1(&[f32::NAN; 1]).view()).to_value(),
                    )
                }),
                "observation/state",
            ),
            (
                Box::new(|m| set(m, "mowam/seed", Value::from(-3))),
                "mowam/seed is not a non-negative integer",
            ),
            (
                Box::new(move |m| {
                    let w = Array1::from_elem(d.horizon, 2.0f32);
                    let a = Array2::<f32>::zeros((d.horizon, d.action_dim));
                    set(
                        m,
                        "mowam/guidance_actions",
                        NdArray::from_f32(a.view()).to_value(),
                    );
                    set(
                        m,
                        "mowam/guidance_weights",
                        NdArray::from_f32(w.view()).to_value(),
                    );
                }),
                "weights are in [0, 1]",
            ),
            (
                Box::new(move |m| {
                    let a = Array3::<f32>::zeros((3, d.horizon, d.action_dim));
                    set(
                        m,
                        "mowam/noise_action",
                        NdArray::from_f32(a.view()).to_value(),
                    );
                }),
                "or neither",
            ),
        ];
        for (edit, want) in cases {
            let e = decoded(&b, edit).unwrap_err();
            assert!(e.contains(want), "{want:?} not in {e:?}");
        }
        assert!(decode_request(b"\xc1", &b)
            .unwrap_err()
            .contains("malformed msgpack"));
        assert!(decode_request(&wire::pack(&Value::from(3)), &b)
            .unwrap_err()
            .contains("expected a map"));
    }

    #[test]
    fn replies_are_checked_before_anything_is_used() {
        let b = tiny();
        let d = b.dims;
        let k = 2;
        let mut cands = Array3::<f32>::from_elem((k, d.horizon, d.action_dim), 0.5);
        cands.index_axis_mut(ndarray::Axis(0), 0).fill(0.25);
        let chunk = Chunk {
            action: cands.index_axis(ndarray::Axis(0), 1).to_owned(),
            motion: Array3::zeros((d.horizon, d.motion_views, MOTION_COMPONENTS)),
            scores: Some(Array1::from(vec![0.1, 0.9])),
            chosen: 1,
            candidates_action: cands,
            candidates_motion: Array4::zeros((k, d.horizon, d.motion_views, MOTION_COMPONENTS)),
            timing: Default::default(),
        };
        let req = decoded(&b, |_| {}).unwrap();
        let good = encode_reply(
            &chunk,
            ServerTiming {
                infer_ms: 3.0,
                queue_ms: 1.0,
            },
            &req,
        );
        let r = decode_reply(&good, &b, true).unwrap();
        assert_eq!((r.chosen, r.step, r.timing.infer_ms), (1, Some(41), 3.0));
        // Actions only (an openpi server): what a mowam reply adds is not read.
        assert!(decode_reply(&good, &b, false).unwrap().motion.is_none());
        let edited = |key: &str, value: Value| {
            let mut v = wire::unpack(&good).unwrap();
            if let Value::Map(m) = &mut v {
                set(m, key, value);
            }
            decode_reply(&wire::pack(&v), &b, true)
        };
        let nan = Array2::from_elem((d.horizon, d.action_dim), f32::NAN);
        assert!(edited("actions", NdArray::from_f32(nan.view()).to_value())
            .unwrap_err()
            .contains("non-finite"));
        let short = Array2::<f32>::zeros((d.horizon - 1, d.action_dim));
        assert!(
            edited("actions", NdArray::from_f32(short.view()).to_value())
                .unwrap_err()
                .contains("expected")
        );
        assert!(edited("chosen", Value::from(5))
            .unwrap_err()
            .contains("chosen"));
        assert!(edited("chosen", Value::from(0))
            .unwrap_err()
            .contains("not candidate 0"));
    }

    /// Hostile bytes never panic either decoder: every single-byte change, truncation and
    /// random splice of a valid request and reply gives a value or an error.
    #[test]
    fn mutated_messages_are_errors_never_panics() {
        use rand::{Rng, SeedableRng};
        let b = tiny();
        let valid_req = wire::pack(&{
            let bytes = encode_request(
                &observation(&b),
                &b.manifest.observation.views,
                &b.instructions[0].text,
                Some(Extensions {
                    candidates: 1,
                    noise: &Noise::Seeded(1),
                    guidance: None,
                    step: 3,
                    time_ns: 4,
                }),
            );
            wire::unpack(&bytes).unwrap()
        });
        let d = b.dims;
        let chunk = Chunk {
            action: Array2::zeros((d.horizon, d.action_dim)),
            motion: Array3::zeros((d.horizon, d.motion_views, MOTION_COMPONENTS)),
            scores: None,
            chosen: 0,
            candidates_action: Array3::zeros((1, d.horizon, d.action_dim)),
            candidates_motion: Array4::zeros((1, d.horizon, d.motion_views, MOTION_COMPONENTS)),
            timing: Default::default(),
        };
        let req = decode_request(&valid_req, &b).unwrap();
        let valid_reply = encode_reply(&chunk, ServerTiming::default(), &req);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        for valid in [&valid_req, &valid_reply] {
            // The headers and keys are in the first few hundred bytes; images follow.
            let head = valid.len().min(400);
            for _ in 0..4000 {
                let mut m = valid.clone();
                match rng.random_range(0..3) {
                    0 => {
                        let at = rng.random_range(0..head);
                        m[at] = rng.random();
                    }
                    1 => m.truncate(rng.random_range(0..valid.len())),
                    _ => {
                        let at = rng.random_range(0..head);
                        let junk: Vec<u8> =
                            (0..rng.random_range(1..16)).map(|_| rng.random()).collect();
                        m.splice(at..at, junk);
                    }
                }
                let _ = decode_request(&m, &b);
                let _ = decode_reply(&m, &b, true);
                let _ = decode_reply(&m, &b, false);
            }
        }
    }
}
