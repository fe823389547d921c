//! A recorded message as JSON: the one view [`super::read_recording`] gives of every message,
//! whatever its file encoding (protobuf since recording format 2, JSON before).
//!
//! Protobuf messages of the schemas mowam writes are decoded into the JSON the older JSON
//! recordings held, field for field (images' pixels as base64 in `data`), so readers of
//! recordings (camera replay, `replay`, `export-lerobot`, tests) need one code path. Floats
//! come out as the exact value of the recorded f32 (0.1 reads 0.10000000149011612); NaN and
//! infinities as `null`.

use base64::Engine as _;
use foxglove::schemas::{
    CompressedImage, FrameTransform, ImageAnnotations, Log, RawImage, Timestamp,
};
use prost::Message as _;
use serde_json::{json, Value};

use super::proto;

/// Decodes one protobuf message of schema `schema_name` into its JSON view. `Err` names what
/// is wrong (an unknown schema, bytes that are not that message).
pub(crate) fn protobuf_to_json(schema_name: &str, data: &[u8]) -> Result<Value, String> {
    let bad = |e: prost::DecodeError| format!("not a {schema_name} message: {e}");
    Ok(match schema_name {
        "mowam.ObservationState" => {
            let m = proto::ObservationState::decode(data).map_err(bad)?;
            let mut v = json!({
                "step": m.step,
                "state": floats(&m.state),
                "frames": frames(&m.frames),
            });
            if !m.keypoints.is_empty() {
                v["keypoints"] = m
                    .keypoints
                    .iter()
                    .map(|k| json!({"view": k.view, "xy": floats(&k.xy)}))
                    .collect();
            }
            v
        }
        "mowam.Chunk" => {
            let m = proto::Chunk::decode(data).map_err(bad)?;
            let h = m.horizon as usize;
            let a = m.action_dim as usize;
            let vm = m.motion_views.len();
            let d = m.motion.len().checked_div(h * vm).unwrap_or(0);
            json!({
                "chunk_id": m.chunk_id,
                "obs_step": m.obs_step,
                "candidates": m.candidates,
                "chosen": m.chosen,
                "scores": floats(&m.scores),
                "horizon": m.horizon,
                "action_dim": m.action_dim,
                "action": nest(&m.action, &[a]),
                "motion_views": m.motion_views,
                "motion": if d == 0 { json!([]) } else { nest(&m.motion, &[vm, d]) },
                "candidates_action": if h * a == 0 { json!([]) } else { nest(&m.candidates_action, &[h, a]) },
                "candidates_motion": if d == 0 { json!([]) } else { nest(&m.candidates_motion, &[h, vm, d]) },
                "latency_ms": float(m.latency_ms),
                "noise_seed": m.noise_seed,
                "delay_steps": m.delay_steps,
                "input_state": floats(&m.input_state),
                "input_frames": frames(&m.input_frames),
            })
        }
        "mowam.Action" => {
            let m = proto::Action::decode(data).map_err(bad)?;
            let mut v = json!({"step": m.step, "action": floats(&m.action), "source": m.source});
            if m.source == "chunk" {
                v["chunk_id"] = json!(m.chunk_id);
                v["index"] = json!(m.index);
            }
            v
        }
        "mowam.Safety" => {
            let m = proto::Safety::decode(data).map_err(bad)?;
            json!({"step": m.step, "kind": m.kind, "detail": floats(&m.detail)})
        }
        "mowam.Link" => {
            let m = proto::Link::decode(data).map_err(bad)?;
            json!({"kind": m.kind, "counter": m.counter})
        }
        "mowam.Episode" => {
            let m = proto::Episode::decode(data).map_err(bad)?;
            json!({"index": m.index, "seed": m.seed})
        }
        "mowam.Summary" => {
            let m = proto::Summary::decode(data).map_err(bad)?;
            serde_json::from_str(&m.json)
                .map_err(|e| format!("mowam.Summary holds no JSON object: {e}"))?
        }
        "foxglove.Log" => {
            let m = Log::decode(data).map_err(bad)?;
            json!({
                "timestamp": time(m.timestamp),
                "level": m.level,
                "message": m.message,
                "name": m.name,
                "file": m.file,
                "line": m.line,
            })
        }
        "foxglove.RawImage" => {
            let m = RawImage::decode(data).map_err(bad)?;
            json!({
                "timestamp": time(m.timestamp),
                "frame_id": m.frame_id,
                "width": m.width,
                "height": m.height,
                "encoding": m.encoding,
                "step": m.step,
                "data": base64::engine::general_purpose::STANDARD.encode(&m.data),
            })
        }
        // A JPEG camera's image, decoded: the same view as a raw image, plus its `format`.
        "foxglove.CompressedImage" => {
            let m = CompressedImage::decode(data).map_err(bad)?;
            if m.format != "jpeg" {
                return Err(format!(
                    "a compressed image in format {:?}; mowam writes jpeg only",
                    m.format
                ));
            }
            let (width, height, rgb) = decode_jpeg(&m.data)?;
            json!({
                "timestamp": time(m.timestamp),
                "frame_id": m.frame_id,
                "width": width,
                "height": height,
                "encoding": "rgb8",
                "step": width * 3,
                "data": base64::engine::general_purpose::STANDARD.encode(&rgb),
                "format": m.format,
            })
        }
        "foxglove.ImageAnnotations" => {
            let m = ImageAnnotations::decode(data).map_err(bad)?;
            json!({
                "timestamp": time(m.timestamp),
                "points": m.points.iter().map(|p| json!({
                    "type": p.r#type,
                    "points": p.points.iter().map(|q| json!([q.x, q.y])).collect::<Vec<_>>(),
                    "thickness": p.thickness,
                    "outline_color": p.outline_color.as_ref().map(|c| json!([c.r, c.g, c.b, c.a])),
                })).collect::<Vec<_>>(),
                "texts": m.texts.iter().map(|t| json!({"text": t.text})).collect::<Vec<_>>(),
            })
        }
        "foxglove.FrameTransform" => {
            let m = FrameTransform::decode(data).map_err(bad)?;
            let t = m.translation.unwrap_or_default();
            let r = m.rotation.unwrap_or_default();
            json!({
                "timestamp": time(m.timestamp),
                "parent_frame_id": m.parent_frame_id,
                "child_frame_id": m.child_frame_id,
                "translation": {"x": t.x, "y": t.y, "z": t.z},
                "rotation": {"x": r.x, "y": r.y, "z": r.z, "w": r.w},
            })
        }
        other => {
            return Err(format!(
                "schema {other} is not one mowam writes (a recording from another program?)"
            ))
        }
    })
}

/// A JPEG as `(width, height, RGB bytes)`.
fn decode_jpeg(data: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    use zune_jpeg::zune_core::{
        bytestream::ZCursor, colorspace::ColorSpace, options::DecoderOptions,
    };
    // Sides beyond any camera's: a damaged header must not ask for gigabytes.
    let options = DecoderOptions::new_fast()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_max_width(16_384)
        .set_max_height(16_384);
    // The decoder is not trusted with damaged bytes not to panic.
    std::panic::catch_unwind(|| {
        let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(data), options);
        d.decode_headers().map_err(|e| e.to_string())?;
        let (w, h) = d.dimensions().ok_or("no image size")?;
        let rgb = d.decode().map_err(|e| e.to_string())?;
        if rgb.len() != w * h * 3 {
            return Err(format!("decoded {} bytes for {w}×{h} RGB", rgb.len()));
        }
        Ok((w, h, rgb))
    })
    .unwrap_or_else(|_| Err("the JPEG decoder failed on it".into()))
    .map_err(|e| format!("a JPEG image that does not decode: {e}"))
}

fn time(t: Option<Timestamp>) -> Value {
    let t = t.unwrap_or_default();
    json!({"sec": t.sec(), "nsec": t.nsec()})
}

fn frames(f: &[proto::Frame]) -> Value {
    f.iter()
        .map(|f| json!({"exposure_ns": f.exposure_ns, "sequence": f.sequence}))
        .collect()
}

/// An f32 as the JSON number of exactly its value (so `as f32` gives the same bits back:
/// `replay` compares chunks bit for bit); `null` when not finite.
pub(crate) fn float(x: f32) -> Value {
    serde_json::Number::from_f64(f64::from(x)).map_or(Value::Null, Value::Number)
}

fn floats(xs: &[f32]) -> Value {
    Value::Array(xs.iter().map(|&x| float(x)).collect())
}

/// `xs` as nested arrays: rows of `inner` dims (outermost first), e.g. `[H, A]` values with
/// `inner = [A]` as H rows of A. A length that does not divide gives a flat array.
fn nest(xs: &[f32], inner: &[usize]) -> Value {
    let block: usize = inner.iter().product();
    if inner.is_empty() || block == 0 || !xs.len().is_multiple_of(block) {
        return floats(xs);
    }
    Value::Array(xs.chunks_exact(block).map(|c| block_of(c, inner)).collect())
}

/// One block of `dims` (its values number their product) as nested arrays.
fn block_of(xs: &[f32], dims: &[usize]) -> Value {
    match dims {
        [] | [_] => floats(xs),
        [_, rest @ ..] => {
            let sub: usize = rest.iter().product();
            Value::Array(xs.chunks_exact(sub).map(|c| block_of(c, rest)).collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nesting_follows_the_inner_dims() {
        let xs: Vec<f32> = (0..12).map(|i| i as f32).collect();
        assert_eq!(
            nest(&xs, &[3]),
            json!([
                [0.0, 1.0, 2.0],
                [3.0, 4.0, 5.0],
                [6.0, 7.0, 8.0],
                [9.0, 10.0, 11.0]
            ])
        );
        let v = nest(&xs, &[2, 3]);
        assert_eq!(v.as_array().unwrap().len(), 2);
        assert_eq!(v[1][1], json!([9.0, 10.0, 11.0]));
        assert_eq!(nest(&xs[..5], &[3]), floats(&xs[..5]));
        assert_eq!(float(0.1).as_f64().map(|x| x as f32), Some(0.1f32));
        assert_eq!(float(f32::NAN), Value::Null);
    }

    #[test]
    fn foreign_schemas_and_bytes_are_reasons() {
        assert!(protobuf_to_json("other.Thing", &[])
            .unwrap_err()
            .contains("other.Thing"));
        assert!(protobuf_to_json("mowam.Chunk", &[0xff, 0xff]).is_err());
    }
}
