//! The IoBinding backend of the sampler: encoder outputs stay where the provider put them.
//!
//! On CUDA and TensorRT the plain path copies every output to the host and every input back
//! to the device on each `run`: the encoder's K/V cache crosses the bus at every denoising
//! step. Here each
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
//! Either way the loop is [`super::sampler::sample`], the plain path's, and the Euler graph does
//! the same arithmetic as `scaled_add`, so on the CPU both paths give bit-identical chunks.
//!
//! Only owned tensors are ever bound: binding a borrowed `TensorRef` takes ONNX Runtime's
//! global lock twice and deadlocks. Inputs bound from host memory are copied to the device
//! asynchronously, so every run first waits for those copies (`synchronize_inputs`); without
//! that a kernel may read a half-copied `t` or candidate tensor and silently give wrong
//! numbers. Binding is only used when every graph runs on the same provider.

use std::collections::HashMap;

use ndarray::{Array1, Array3, Array4};
use ort::{
    memory::{AllocationDevice, AllocatorType, MemoryInfo, MemoryType},
    session::{IoBinding, SessionOutputs},
    value::{DynValue, Tensor},
};

use super::{
    keep_outputs, no_verifier, run_err,
    sampler::{has_motion, Backend, Candidates, Outputs},
    Graphs, ObsValues, Plan, PolicyError, Source, Stage, Step,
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

/// An IoBinding failure of `what` (an input or output name) of `graph`.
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
    for (name, source) in &plan.inputs {
        let value = match source {
            Source::XAction => owned(x_action.clone().into_dyn(), label, name)?,
            Source::XMotion | Source::Motion => owned(x_motion.clone().into_dyn(), label, name)?,
            Source::T => owned(t.clone().into_dyn(), label, name)?,
            _ => continue,
        };
        binding
            .bind_input(name, &value)
            .map_err(|e| bind_err(label, name, e))?;
    }
    Ok(())
}

/// One chunk's graphs run through IoBinding, one binding per graph and chunk.
pub(super) struct Binding<'p> {
    /// The graphs and the encoder's outputs.
    graphs: Graphs<'p>,
    /// Memory and the Euler session.
    bound: &'p mut Bound,
    /// The denoiser's binding, its observation and cache inputs bound once per chunk.
    steps: Option<IoBinding>,
    /// The Euler graph's binding, while candidates are on the device.
    euler: Option<IoBinding>,
    /// The verifier's binding, kept here because its outputs borrow it.
    verifying: Option<IoBinding>,
}

impl<'p> Binding<'p> {
    /// A backend for `graphs` on `bound`'s memory; bindings are made as the loop needs them.
    pub(super) fn new(graphs: Graphs<'p>, bound: &'p mut Bound) -> Self {
        Self {
            graphs,
            bound,
            steps: None,
            euler: None,
            verifying: None,
        }
    }

    /// The encoder outputs this chunk used, for the next chunk to reuse.
    pub(super) fn into_cache(self) -> HashMap<String, DynValue> {
        let Self {
            graphs,
            steps,
            euler,
            verifying,
            ..
        } = self;
        // Bindings referring to the outputs go first.
        drop((steps, euler, verifying));
        graphs.cache
    }
}

/// Candidates on the graphs' device between steps, as ONNX Runtime values.
pub(super) struct OnDevice {
    /// Actions `[K, H, A]`.
    action: DynValue,
    /// Motion `[K, H, Vm, 10]`.
    motion: DynValue,
    /// The shape of `action`, which every step's velocity must have.
    action_shape: Vec<usize>,
    /// The shape of `motion`, likewise.
    motion_shape: Vec<usize>,
}

/// The loop called a step method before [`Backend::start_steps`] or [`Backend::upload`].
fn not_started(graph: &str) -> PolicyError {
    run_err(graph, "IoBinding used before the steps were set up")
}

impl Backend for Binding<'_> {
    /// Noise goes in once; only the last step's result comes back.
    type Device = OnDevice;

    fn encode(&mut self) -> Result<(), PolicyError> {
        // Its kept outputs are bound to the provider's memory and stay there.
        let g = &mut self.graphs;
        let Stage { plan, session } = &mut *g.encoder;
        let label = plan.label.as_str();
        let mut binding = session
            .session
            .create_binding()
            .map_err(|e| run_err(label, e))?;
        bind_chunk_inputs(plan, &mut binding, g.obs, &HashMap::new())?;
        for name in g.kept_outputs {
            binding
                .bind_output_to_device(name, &self.bound.device)
                .map_err(|e| bind_err(label, name, e))?;
        }
        sync(&binding, label)?;
        let mut out = session
            .session
            .run_binding(&binding)
            .map_err(|e| run_err(label, e))?;
        g.cache = keep_outputs(label, g.kept_outputs, &mut out)?;
        Ok(())
    }

    fn start_steps(&mut self) -> Result<(), PolicyError> {
        // One binding for all steps: the observation and the cache are bound once.
        let g = &mut self.graphs;
        let Stage { plan, session } = &mut *g.denoiser;
        let mut binding = session
            .session
            .create_binding()
            .map_err(|e| run_err(&plan.label, e))?;
        bind_chunk_inputs(plan, &mut binding, g.obs, &g.cache)?;
        self.steps = Some(binding);
        Ok(())
    }

    fn upload(
        &mut self,
        x_action: Array3<f32>,
        x_motion: Array4<f32>,
    ) -> Result<Candidates<OnDevice>, PolicyError> {
        if !has_motion(&x_motion) {
            // The Euler graph updates actions and motion together; an action-only chunk's
            // few actions cross per step instead (K·H·A floats), never an empty tensor.
            return Ok(Candidates::Host(x_action, x_motion));
        }
        let label = self.graphs.denoiser.plan.label.as_str();
        let (action_shape, motion_shape) = (x_action.shape().to_vec(), x_motion.shape().to_vec());
        let action = owned(x_action.into_dyn(), label, "x_action")?;
        let motion = owned(x_motion.into_dyn(), label, "x_motion")?;
        let euler = self
            .bound
            .euler
            .session
            .create_binding()
            .map_err(|e| run_err("euler", e))?;
        self.euler = Some(euler);
        Ok(Candidates::Device(OnDevice {
            action,
            motion,
            action_shape,
            motion_shape,
        }))
    }

    fn velocity(
        &mut self,
        x_action: &Array3<f32>,
        x_motion: &Array4<f32>,
        t: &Array1<f32>,
    ) -> Result<Outputs<'_>, PolicyError> {
        let Stage { plan, session } = &mut *self.graphs.denoiser;
        let label = plan.label.as_str();
        let binding = self.steps.as_mut().ok_or_else(|| not_started(label))?;
        bind_step_inputs(plan, binding, x_action, x_motion, t)?;
        // Re-bound every step: the binding would otherwise hand back the same buffers.
        let outputs: &[&str] = match has_motion(x_motion) {
            true => &["v_action", "v_motion"],
            false => &["v_action"],
        };
        for &name in outputs {
            binding
                .bind_output_to_device(name, &self.bound.host)
                .map_err(|e| bind_err(label, name, e))?;
        }
        run_bound(session, label, binding)
    }

    fn advance(
        &mut self,
        x: &mut OnDevice,
        step: &Step,
        t: &Array1<f32>,
        last: bool,
    ) -> Result<(), PolicyError> {
        let Stage { plan, session } = &mut *self.graphs.denoiser;
        let label = plan.label.as_str();
        let binding = self.steps.as_mut().ok_or_else(|| not_started(label))?;
        let euler_binding = self.euler.as_mut().ok_or_else(|| not_started("euler"))?;
        for (name, source) in &plan.inputs {
            let r = match source {
                Source::XAction => binding.bind_input(name, &x.action),
                Source::XMotion | Source::Motion => binding.bind_input(name, &x.motion),
                Source::T => {
                    let t = owned(t.clone().into_dyn(), label, name)?;
                    binding.bind_input(name, &t)
                }
                _ => continue,
            };
            r.map_err(|e| bind_err(label, name, e))?;
        }
        // Velocities stay on the device: only the Euler graph reads them.
        for name in ["v_action", "v_motion"] {
            binding
                .bind_output_to_device(name, &self.bound.device)
                .map_err(|e| bind_err(label, name, e))?;
        }
        sync(binding, label)?;
        let (va, vm) = {
            let mut out = session
                .session
                .run_binding(binding)
                .map_err(|e| run_err(label, e))?;
            (
                take(&mut out, label, "v_action", &x.action_shape)?,
                take(&mut out, label, "v_motion", &x.motion_shape)?,
            )
        };
        let dt = owned(ndarray::arr1(&[step.dt]).into_dyn(), label, "dt")?;
        for (name, value) in [
            ("x_action", &x.action),
            ("v_action", &va),
            ("x_motion", &x.motion),
            ("v_motion", &vm),
            ("dt", &dt),
        ] {
            euler_binding
                .bind_input(name, value)
                .map_err(|e| bind_err("euler", name, e))?;
        }
        // The last step's candidates come back to the host; earlier ones stay on the device.
        let target = if last {
            &self.bound.host
        } else {
            &self.bound.device
        };
        for name in ["x_action_next", "x_motion_next"] {
            euler_binding
                .bind_output_to_device(name, target)
                .map_err(|e| bind_err("euler", name, e))?;
        }
        sync(euler_binding, "euler")?;
        let mut out = self
            .bound
            .euler
            .session
            .run_binding(euler_binding)
            .map_err(|e| run_err("euler", e))?;
        let missing = |name: &str| PolicyError::Output {
            graph: "euler".into(),
            output: name.into(),
            got: "nothing".into(),
            expected: "the updated candidates".into(),
        };
        x.action = out
            .remove("x_action_next")
            .ok_or_else(|| missing("x_action_next"))?;
        x.motion = out
            .remove("x_motion_next")
            .ok_or_else(|| missing("x_motion_next"))?;
        Ok(())
    }

    fn download(&mut self, x: OnDevice) -> Result<(Array3<f32>, Array4<f32>), PolicyError> {
        let label = self.graphs.denoiser.plan.label.as_str();
        let x_action = to_host(label, &x.action, "x_action", &x.action_shape)?
            .into_dimensionality::<ndarray::Ix3>()
            .map_err(|e| run_err(label, e))?;
        let x_motion = to_host(label, &x.motion, "x_motion", &x.motion_shape)?
            .into_dimensionality::<ndarray::Ix4>()
            .map_err(|e| run_err(label, e))?;
        Ok((x_action, x_motion))
    }

    fn denoiser(&self) -> &str {
        &self.graphs.denoiser.plan.label
    }

    fn has_verifier(&self) -> bool {
        self.graphs.verifier.is_some()
    }

    fn verify(
        &mut self,
        x_action: &Array3<f32>,
        x_motion: &Array4<f32>,
        t: &Array1<f32>,
    ) -> Result<Outputs<'_>, PolicyError> {
        // The steps are over; their bindings go before the verifier's is made.
        self.steps = None;
        self.euler = None;
        // Reads the same device-resident cache.
        let g = &mut self.graphs;
        let Some(Stage { plan, session }) = g.verifier.as_deref_mut() else {
            return Err(no_verifier());
        };
        let label = plan.label.as_str();
        let mut binding = session
            .session
            .create_binding()
            .map_err(|e| run_err(label, e))?;
        bind_chunk_inputs(plan, &mut binding, g.obs, &g.cache)?;
        bind_step_inputs(plan, &mut binding, x_action, x_motion, t)?;
        binding
            .bind_output_to_device("score", &self.bound.host)
            .map_err(|e| bind_err(label, "score", e))?;
        let binding = self.verifying.insert(binding);
        run_bound(session, label, binding)
    }
}

/// Waits for the asynchronous copies of `binding`'s host inputs to the device to finish.
fn sync(binding: &IoBinding, graph: &str) -> Result<(), PolicyError> {
    binding
        .synchronize_inputs()
        .map_err(|e| bind_err(graph, "its inputs (synchronising the copies)", e))
}

/// A freshly owned tensor: the only kind ever bound (a borrowed one deadlocks).
fn owned(a: ndarray::ArrayD<f32>, graph: &str, what: &str) -> Result<DynValue, PolicyError> {
    Tensor::from_array(a)
        .map(|t| t.into_dyn())
        .map_err(|e| bind_err(graph, what, e))
}

/// Takes output `name` of `graph` out of `out`, refused unless its shape is `want`.
fn take(
    out: &mut SessionOutputs<'_>,
    graph: &str,
    name: &str,
    want: &[usize],
) -> Result<DynValue, PolicyError> {
    let v = out.remove(name).ok_or_else(|| PolicyError::Output {
        graph: graph.into(),
        output: name.into(),
        got: "nothing".into(),
        expected: format!("float32 {want:?}"),
    })?;
    let shape: Option<Vec<i64>> = v.dtype().tensor_shape().map(|s| s.to_vec());
    let want_i: Vec<i64> = want.iter().map(|&d| d as i64).collect();
    if shape.as_deref() != Some(want_i.as_slice()) {
        return Err(PolicyError::Output {
            graph: graph.into(),
            output: name.into(),
            got: format!("shape {shape:?}"),
            expected: format!("float32 {want:?}"),
        });
    }
    Ok(v)
}

/// Copies candidates `name` (on host memory after the last step) into a host array.
fn to_host(
    graph: &str,
    v: &DynValue,
    name: &str,
    shape: &[usize],
) -> Result<ndarray::ArrayD<f32>, PolicyError> {
    Ok(v.try_extract_array::<f32>()
        .map_err(|e| PolicyError::Output {
            graph: graph.into(),
            output: name.into(),
            got: e.to_string(),
            expected: format!("float32 {shape:?} on the host"),
        })?
        .to_owned())
}

/// Runs `session` on `binding`; its outputs under the graph's label.
fn run_bound<'s>(
    session: &'s mut GraphSession,
    label: &'s str,
    binding: &'s IoBinding,
) -> Result<Outputs<'s>, PolicyError> {
    sync(binding, label)?;
    let values = session
        .session
        .run_binding(binding)
        .map_err(|e| run_err(label, e))?;
    Ok(Outputs {
        graph: label,
        values,
    })
}
