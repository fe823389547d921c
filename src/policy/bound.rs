//! The IoBinding path of the sampler: encoder outputs stay where the provider put them.
//!
//! On CUDA and TensorRT the plain path hands encoder outputs to the denoiser as values that
//! already live on the GPU too, but every `run` re-validates and re-binds all inputs. Here each
//! graph gets one binding per chunk: the observation tensors and the encoder's K/V cache are
//! bound once and reused by all denoising steps and the verifier; only `x_action`, `x_motion`
//! and `t` are re-bound per step. Outputs are re-bound before every run, because a binding
//! reuses an output buffer on the next run and the previous result must survive.
//!
//! Without inpainting the candidates stay on the device too: the noise goes in once, each
//! step's velocities feed a small Euler-update graph (`x + v·dt`, run on the same device),
//! whose outputs are the next step's inputs, and only the last step's result comes back to the
//! host. With inpainting guidance, which edits the actions on the host every step, the
//! candidates move per step instead (the update then runs on the host, as in the plain path).
//! Either way the arithmetic and its order are the plain path's, so on the CPU both paths give
//! bit-identical chunks.
//!
//! Only owned tensors are ever bound: binding a borrowed `TensorRef` takes ONNX Runtime's
//! global lock twice and deadlocks.

use std::{collections::HashMap, time::Instant};

use ndarray::{Array1, Array3, Array4};
use ort::{
    memory::{AllocationDevice, AllocatorType, MemoryInfo, MemoryType},
    session::IoBinding,
    value::{DynValue, Tensor},
};

use super::{
    extract, finite, keep_outputs, run_err, ChunkTiming, Guidance, ObsValues, Plan, Policy,
    PolicyError, Source, Stage,
};
use crate::engine::{Engine, GraphSession, Provider};

/// Where bound outputs are placed, and the device-side Euler update.
pub(super) struct Bound {
    /// The provider's own memory: encoder outputs stay here for the whole chunk.
    device: MemoryInfo<'static>,
    /// Host memory: outputs the sampler reads (velocities, scores).
    host: MemoryInfo<'static>,
    /// `x + v·dt` on the graphs' device (CUDA for TensorRT: the graph is too small to engine).
    euler: GraphSession,
}

impl Bound {
    /// Memory and the Euler session for graphs on `provider`.
    pub(super) fn new(engine: &Engine, provider: Provider) -> Result<Self, PolicyError> {
        let euler_on = match provider {
            Provider::Cpu => Provider::Cpu,
            Provider::Cuda | Provider::Tensorrt => Provider::Cuda,
        };
        let euler = engine.session_from_memory(
            "euler (IoBinding)",
            euler_on,
            &crate::bundle::euler_model_bytes(),
        )?;
        let device_id = engine.config().device_id;
        let info = |device, id| {
            MemoryInfo::new(device, id, AllocatorType::Device, MemoryType::Default).map_err(|e| {
                PolicyError::Request(format!("cannot describe memory for IoBinding: {e}"))
            })
        };
        let device = match provider {
            Provider::Cpu => info(AllocationDevice::CPU, 0)?,
            Provider::Cuda | Provider::Tensorrt => info(AllocationDevice::CUDA, device_id)?,
        };
        Ok(Self {
            device,
            host: info(AllocationDevice::CPU, 0)?,
            euler,
        })
    }
}

fn bind_err(graph: &str, what: &str, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Run {
        graph: graph.to_string(),
        message: format!("IoBinding of {what}: {e}"),
    }
}

/// Binds the inputs that do not change within a chunk: observation tensors and encoder outputs.
fn bind_chunk_inputs(
    plan: &Plan,
    binding: &mut IoBinding,
    obs: &ObsValues,
    cache: &HashMap<String, DynValue>,
) -> Result<(), PolicyError> {
    let label = plan.label.as_str();
    for (name, source) in &plan.inputs {
        let r = match source {
            Source::Images => binding.bind_input(name, &obs.images),
            Source::Lang => binding.bind_input(name, &obs.lang),
            Source::LangMask => binding.bind_input(name, &obs.lang_mask),
            Source::State => binding.bind_input(name, &obs.state),
            Source::Encoder(n) => {
                let v = cache.get(n).ok_or_else(|| {
                    PolicyError::Request(format!(
                        "{label}: input {name} has no value at this stage"
                    ))
                })?;
                binding.bind_input(name, v)
            }
            Source::XAction | Source::XMotion | Source::Motion | Source::T => continue,
        };
        r.map_err(|e| bind_err(label, name, e))?;
    }
    Ok(())
}

/// Binds the per-step inputs as freshly owned tensors (copies of the sampler's buffers).
fn bind_step_inputs(
    plan: &Plan,
    binding: &mut IoBinding,
    x_action: &Array3<f32>,
    x_motion: &Array4<f32>,
    t: &Array1<f32>,
) -> Result<(), PolicyError> {
    let label = plan.label.as_str();
    let owned = |a: ndarray::ArrayD<f32>, what: &str| {
        Tensor::from_array(a).map_err(|e| bind_err(label, what, e))
    };
    for (name, source) in &plan.inputs {
        let value = match source {
            Source::XAction => owned(x_action.clone().into_dyn(), name)?,
            Source::XMotion | Source::Motion => owned(x_motion.clone().into_dyn(), name)?,
            Source::T => owned(t.clone().into_dyn(), name)?,
            _ => continue,
        };
        binding
            .bind_input(name, &value)
            .map_err(|e| bind_err(label, name, e))?;
    }
    Ok(())
}

/// Final candidates (actions, motion) and the verifier's scores, if it ran.
type Sampled = (Array3<f32>, Array4<f32>, Option<Array1<f32>>);

/// Encoder, N denoising steps and the verifier over IoBinding. Same arithmetic, same order as
/// the plain path in `Policy::infer_guided`; returns the final candidates and the scores.
#[allow(clippy::too_many_arguments)]
pub(super) fn sample(
    policy: &mut Policy,
    obs: &ObsValues,
    (mut x_action, mut x_motion): (Array3<f32>, Array4<f32>),
    guidance: Option<&Guidance>,
    initial_action: Option<&Array3<f32>>,
    k: usize,
    timing: &mut ChunkTiming,
) -> Result<Sampled, PolicyError> {
    let memory = policy
        .binding
        .as_mut()
        .ok_or_else(|| PolicyError::Request("IoBinding is not set up for this policy".into()))?;

    // Encoder, once: its kept outputs are bound to the provider's memory and stay there.
    let encoder_span = crate::stage_span!("encoder").entered();
    let t0 = Instant::now();
    let Stage { plan, session } = &mut policy.encoder;
    let label = plan.label.as_str();
    let cache: HashMap<String, DynValue> = {
        let mut binding = session
            .session
            .create_binding()
            .map_err(|e| run_err(label, e))?;
        bind_chunk_inputs(plan, &mut binding, obs, &HashMap::new())?;
        for name in &policy.kept_outputs {
            binding
                .bind_output_to_device(name, &memory.device)
                .map_err(|e| bind_err(label, name, e))?;
        }
        let mut out = session
            .session
            .run_binding(&binding)
            .map_err(|e| run_err(label, e))?;
        keep_outputs(label, &policy.kept_outputs, &mut out)?
    };
    timing.encoder = t0.elapsed();
    drop(encoder_span);

    // Denoiser: one binding for all steps; the cache is bound once.
    let Stage { plan, session } = &mut policy.denoiser;
    let label = plan.label.clone();
    let mut binding = session
        .session
        .create_binding()
        .map_err(|e| run_err(&label, e))?;
    bind_chunk_inputs(plan, &mut binding, obs, &cache)?;
    let mut t_buf = Array1::<f32>::zeros(k);
    if guidance.is_none() {
        (x_action, x_motion) = device_steps(
            &policy.steps,
            plan,
            session,
            &mut binding,
            memory,
            (x_action, x_motion),
            &mut t_buf,
            timing,
        )?;
    } else {
        let mut t_buf = Array1::<f32>::zeros(k);
        for (i, step) in policy.steps.iter().enumerate() {
            let _step_span = crate::stage_span!("denoise_step", step = i).entered();
            t_buf.fill(step.t);
            let t0 = Instant::now();
            if let (Some(g), Some(eps)) = (guidance, initial_action) {
                g.apply(&mut x_action, eps, policy.sigmas[i] as f32);
            }
            bind_step_inputs(plan, &mut binding, &x_action, &x_motion, &t_buf)?;
            // Re-bound every step: the binding would otherwise hand back the same buffers.
            for name in ["v_action", "v_motion"] {
                binding
                    .bind_output_to_device(name, &memory.host)
                    .map_err(|e| bind_err(&label, name, e))?;
            }
            let out = session
                .session
                .run_binding(&binding)
                .map_err(|e| run_err(&label, e))?;
            let v_action = extract(&label, &out, "v_action", x_action.shape())?;
            let v_motion = extract(&label, &out, "v_motion", x_motion.shape())?;
            finite(&label, "v_action", Some(i), v_action.iter())?;
            finite(&label, "v_motion", Some(i), v_motion.iter())?;
            x_action.scaled_add(
                step.dt,
                &v_action
                    .into_dimensionality::<ndarray::Ix3>()
                    .map_err(|e| run_err(&label, e))?,
            );
            x_motion.scaled_add(
                step.dt,
                &v_motion
                    .into_dimensionality::<ndarray::Ix4>()
                    .map_err(|e| run_err(&label, e))?,
            );
            timing.steps.push(t0.elapsed());
        }
    }
    drop(binding);
    if let (Some(g), Some(eps)) = (guidance, initial_action) {
        g.apply(&mut x_action, eps, 0.0);
    }

    // Verifier: reads the same device-resident cache.
    let scores = match (&mut policy.verifier, k > 1) {
        (Some(Stage { plan, session }), true) => {
            let _span = crate::stage_span!("verifier").entered();
            let t0 = Instant::now();
            let label = plan.label.as_str();
            let mut binding = session
                .session
                .create_binding()
                .map_err(|e| run_err(label, e))?;
            bind_chunk_inputs(plan, &mut binding, obs, &cache)?;
            bind_step_inputs(plan, &mut binding, &x_action, &x_motion, &t_buf)?;
            binding
                .bind_output_to_device("score", &memory.host)
                .map_err(|e| bind_err(label, "score", e))?;
            let out = session
                .session
                .run_binding(&binding)
                .map_err(|e| run_err(label, e))?;
            let score = extract(label, &out, "score", &[k])?;
            finite(label, "score", None, score.iter())?;
            let score: Array1<f32> = score.iter().copied().collect();
            timing.verifier = Some(t0.elapsed());
            Some(score)
        }
        _ => None,
    };
    Ok((x_action, x_motion, scores))
}

/// The denoising steps with the candidates on the device: noise in once, result out once.
#[allow(clippy::too_many_arguments)]
fn device_steps(
    steps: &[super::Step],
    plan: &Plan,
    session: &mut GraphSession,
    binding: &mut IoBinding,
    bound: &mut Bound,
    (x_action, x_motion): (Array3<f32>, Array4<f32>),
    t_buf: &mut Array1<f32>,
    timing: &mut ChunkTiming,
) -> Result<(Array3<f32>, Array4<f32>), PolicyError> {
    let label = plan.label.as_str();
    let (action_shape, motion_shape) = (x_action.shape().to_vec(), x_motion.shape().to_vec());
    let owned = |a: ndarray::ArrayD<f32>, what: &str| -> Result<DynValue, PolicyError> {
        Tensor::from_array(a)
            .map(|t| t.into_dyn())
            .map_err(|e| bind_err(label, what, e))
    };
    let mut xa = owned(x_action.into_dyn(), "x_action")?;
    let mut xm = owned(x_motion.into_dyn(), "x_motion")?;
    let mut euler_binding = bound
        .euler
        .session
        .create_binding()
        .map_err(|e| run_err("euler", e))?;
    for (i, step) in steps.iter().enumerate() {
        let _step_span = crate::stage_span!("denoise_step", step = i).entered();
        let t0 = Instant::now();
        t_buf.fill(step.t);
        for (name, source) in &plan.inputs {
            let r = match source {
                Source::XAction => binding.bind_input(name, &xa),
                Source::XMotion | Source::Motion => binding.bind_input(name, &xm),
                Source::T => {
                    let t = owned(t_buf.clone().into_dyn(), name)?;
                    binding.bind_input(name, &t)
                }
                _ => continue,
            };
            r.map_err(|e| bind_err(label, name, e))?;
        }
        for name in ["v_action", "v_motion"] {
            binding
                .bind_output_to_device(name, &bound.device)
                .map_err(|e| bind_err(label, name, e))?;
        }
        let (va, vm) = {
            let mut out = session
                .session
                .run_binding(binding)
                .map_err(|e| run_err(label, e))?;
            let mut take = |name: &str, want: &[usize]| -> Result<DynValue, PolicyError> {
                let v = out.remove(name).ok_or_else(|| PolicyError::Output {
                    graph: label.into(),
                    output: name.into(),
                    got: "nothing".into(),
                    expected: format!("float32 {want:?}"),
                })?;
                let shape: Option<Vec<i64>> = v.dtype().tensor_shape().map(|s| s.to_vec());
                let want_i: Vec<i64> = want.iter().map(|&d| d as i64).collect();
                if shape.as_deref() != Some(want_i.as_slice()) {
                    return Err(PolicyError::Output {
                        graph: label.into(),
                        output: name.into(),
                        got: format!("shape {shape:?}"),
                        expected: format!("float32 {want:?}"),
                    });
                }
                Ok(v)
            };
            (
                take("v_action", &action_shape)?,
                take("v_motion", &motion_shape)?,
            )
        };
        let last = i + 1 == steps.len();
        let dt = owned(ndarray::arr1(&[step.dt]).into_dyn(), "dt")?;
        for (name, value) in [
            ("x_action", &xa),
            ("v_action", &va),
            ("x_motion", &xm),
            ("v_motion", &vm),
            ("dt", &dt),
        ] {
            euler_binding
                .bind_input(name, value)
                .map_err(|e| bind_err("euler", name, e))?;
        }
        // The last step's candidates come back to the host; earlier ones stay on the device.
        let target = if last { &bound.host } else { &bound.device };
        for name in ["x_action_next", "x_motion_next"] {
            euler_binding
                .bind_output_to_device(name, target)
                .map_err(|e| bind_err("euler", name, e))?;
        }
        let mut out = bound
            .euler
            .session
            .run_binding(&euler_binding)
            .map_err(|e| run_err("euler", e))?;
        let missing = |name: &str| PolicyError::Output {
            graph: "euler".into(),
            output: name.into(),
            got: "nothing".into(),
            expected: "the updated candidates".into(),
        };
        xa = out
            .remove("x_action_next")
            .ok_or_else(|| missing("x_action_next"))?;
        xm = out
            .remove("x_motion_next")
            .ok_or_else(|| missing("x_motion_next"))?;
        timing.steps.push(t0.elapsed());
    }
    let host =
        |v: &DynValue, name: &str, shape: &[usize]| -> Result<ndarray::ArrayD<f32>, PolicyError> {
            let a = v
                .try_extract_array::<f32>()
                .map_err(|e| PolicyError::Output {
                    graph: label.into(),
                    output: name.into(),
                    got: e.to_string(),
                    expected: format!("float32 {shape:?} on the host"),
                })?
                .to_owned();
            // Velocities were never read on the host: a NaN anywhere shows in the result.
            finite(label, name, None, a.iter())?;
            Ok(a)
        };
    let x_action = host(&xa, "x_action", &action_shape)?
        .into_dimensionality::<ndarray::Ix3>()
        .map_err(|e| run_err(label, e))?;
    let x_motion = host(&xm, "x_motion", &motion_shape)?
        .into_dimensionality::<ndarray::Ix4>()
        .map_err(|e| run_err(label, e))?;
    Ok((x_action, x_motion))
}
