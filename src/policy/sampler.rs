//! The sampler loop, once: encode, N Euler steps over all K candidates, verify.
//!
//! How graphs are run and where tensors live is a [`Backend`]'s business: plain `run` calls
//! ([`super::host`]) or IoBinding ([`super::bound`]). What happens to the candidates, in which
//! order, how it is timed, traced and checked is decided here, so every backend does the same
//! arithmetic in the same order (on the CPU their chunks are bit-identical).
//!
//! On the host each step is `x += dt·v` by `scaled_add`, after inpainting guidance edits the
//! actions. Without guidance a backend may keep the candidates on its device instead, where a
//! small Euler graph does the same update ([`Backend::advance`]).

use std::time::Instant;

use ndarray::{Array1, Array3, Array4, Axis};
use ort::session::SessionOutputs;

use super::{run_err, ChunkTiming, Guidance, PolicyError, Step};

/// One graph run's outputs and the graph's label, for error messages.
pub(super) struct Outputs<'s> {
    /// The graph's label.
    pub graph: &'s str,
    /// What `run` returned.
    pub values: SessionOutputs<'s>,
}

/// Where the candidates are between two steps.
pub(super) enum Candidates<D> {
    /// Host arrays `[K, H, A]` and `[K, H, Vm, 10]`, updated by `scaled_add`.
    Host(Array3<f32>, Array4<f32>),
    /// A backend's device-resident candidates, updated by its Euler graph.
    Device(D),
}

/// How one chunk's graphs are run; the sampler loop calls these in a fixed order:
/// `encode`, `start_steps`, `upload` (unless guided), N × (`velocity` or `advance`),
/// `download` (if uploaded), `verify` (if K > 1 and a verifier exists).
pub(super) trait Backend {
    /// Candidates kept on the device between steps ([`std::convert::Infallible`] if never).
    type Device;

    /// Runs the encoder; its outputs stay inside the backend for the rest of the chunk.
    fn encode(&mut self) -> Result<(), PolicyError>;

    /// Sets up the denoising steps once the encoder outputs exist (outside any step's time).
    fn start_steps(&mut self) -> Result<(), PolicyError>;

    /// Places the noise where the steps will read it: on the device when the backend can.
    fn upload(
        &mut self,
        x_action: Array3<f32>,
        x_motion: Array4<f32>,
    ) -> Result<Candidates<Self::Device>, PolicyError>;

    /// Runs the denoiser on host candidates; the outputs hold `v_action` and `v_motion`.
    fn velocity(
        &mut self,
        x_action: &Array3<f32>,
        x_motion: &Array4<f32>,
        t: &Array1<f32>,
    ) -> Result<Outputs<'_>, PolicyError>;

    /// One whole step for device candidates: denoiser, then `x + v·dt` on the device.
    /// After the `last` step the result is left where the host can read it.
    fn advance(
        &mut self,
        x: &mut Self::Device,
        step: &Step,
        t: &Array1<f32>,
        last: bool,
    ) -> Result<(), PolicyError>;

    /// Copies device candidates to host arrays.
    fn download(&mut self, x: Self::Device) -> Result<(Array3<f32>, Array4<f32>), PolicyError>;

    /// The denoiser's label, for errors about its results.
    fn denoiser(&self) -> &str;

    /// Whether the bundle has a verifier graph.
    fn has_verifier(&self) -> bool;

    /// Runs the verifier on the final candidates; the outputs hold `score`.
    fn verify(
        &mut self,
        x_action: &Array3<f32>,
        x_motion: &Array4<f32>,
        t: &Array1<f32>,
    ) -> Result<Outputs<'_>, PolicyError>;
}

/// Final candidates (actions, motion) and the verifier's scores, if it ran.
pub(super) type Sampled = (Array3<f32>, Array4<f32>, Option<Array1<f32>>);

/// Encoder once, one denoiser call per step for all K candidates (`steps`, with inpainting at
/// noise level `sigmas[i]`), then the verifier when there is a choice to make (K > 1).
pub(super) fn sample<B: Backend>(
    backend: &mut B,
    steps: &[Step],
    sigmas: &[f64],
    (x_action, x_motion): (Array3<f32>, Array4<f32>),
    guidance: Option<&Guidance>,
    timing: &mut ChunkTiming,
) -> Result<Sampled, PolicyError> {
    let k = x_action.len_of(Axis(0));
    // Inpainting needs each candidate's starting noise at every step.
    let guidance = guidance.map(|g| {
        let motion_noise = g.motion.as_ref().map(|_| x_motion.clone());
        (g, x_action.clone(), motion_noise)
    });

    // A reused encoding (`timing.encoder_reused`) is already in the backend.
    if !timing.encoder_reused {
        let encoder_span = crate::stage_span!("encoder").entered();
        let t0 = Instant::now();
        backend.encode()?;
        timing.encoder = t0.elapsed();
        drop(encoder_span);
    }

    backend.start_steps()?;
    let mut x = match guidance {
        // Guidance edits the actions on the host every step, so they stay there.
        Some(_) => Candidates::Host(x_action, x_motion),
        None => backend.upload(x_action, x_motion)?,
    };
    let mut t_buf = Array1::<f32>::zeros(k);
    for (i, step) in steps.iter().enumerate() {
        // One step of a large K can take seconds: a stop is not kept waiting for the rest.
        if crate::record::interrupted() {
            return Err(PolicyError::Interrupted);
        }
        let _step_span = crate::stage_span!("denoise_step", step = i).entered();
        t_buf.fill(step.t);
        let t0 = Instant::now();
        match &mut x {
            Candidates::Host(x_action, x_motion) => {
                if let Some((g, eps, eps_motion)) = &guidance {
                    g.apply(x_action, eps, sigmas[i] as f32);
                    if let Some(eps_motion) = eps_motion {
                        g.apply_motion(x_motion, eps_motion, sigmas[i] as f32);
                    }
                }
                let out = backend.velocity(x_action, x_motion, &t_buf)?;
                euler_on_host(&out, i, step, x_action, x_motion)?;
            }
            Candidates::Device(d) => backend.advance(d, step, &t_buf, i + 1 == steps.len())?,
        }
        timing.steps.push(t0.elapsed());
    }
    let (mut x_action, mut x_motion) = match x {
        Candidates::Host(x_action, x_motion) => (x_action, x_motion),
        Candidates::Device(d) => {
            let (x_action, x_motion) = backend.download(d)?;
            // Velocities never reached the host: a NaN anywhere shows in the result.
            finite(backend.denoiser(), "x_action", None, x_action.iter())?;
            finite(backend.denoiser(), "x_motion", None, x_motion.iter())?;
            (x_action, x_motion)
        }
    };
    if let Some((g, eps, eps_motion)) = &guidance {
        g.apply(&mut x_action, eps, 0.0);
        if let Some(eps_motion) = eps_motion {
            g.apply_motion(&mut x_motion, eps_motion, 0.0);
        }
    }

    // The verifier picks among candidates; with one candidate there is nothing to pick.
    let scores = if k > 1 && backend.has_verifier() {
        let _span = crate::stage_span!("verifier").entered();
        let t0 = Instant::now();
        let out = backend.verify(&x_action, &x_motion, &t_buf)?;
        let score = extract(out.graph, &out.values, "score", &[k])?;
        finite(out.graph, "score", None, score.iter())?;
        let score: Array1<f32> = score.iter().copied().collect();
        timing.verifier = Some(t0.elapsed());
        Some(score)
    } else {
        None
    };
    Ok((x_action, x_motion, scores))
}

/// Whether candidates carry motion: `[K, H, Vm, 10]` with Vm > 0. An action-only bundle's
/// are `[K, H, 0, 10]`, and its denoiser neither takes nor gives motion.
pub(super) fn has_motion(x_motion: &Array4<f32>) -> bool {
    x_motion.len_of(Axis(2)) > 0
}

/// Step `i` on the host: checks the denoiser's velocities, then `x += dt·v`.
fn euler_on_host(
    out: &Outputs<'_>,
    i: usize,
    step: &Step,
    x_action: &mut Array3<f32>,
    x_motion: &mut Array4<f32>,
) -> Result<(), PolicyError> {
    let label = out.graph;
    let v_action = extract(label, &out.values, "v_action", x_action.shape())?;
    finite(label, "v_action", Some(i), v_action.iter())?;
    x_action.scaled_add(
        step.dt,
        &v_action
            .into_dimensionality::<ndarray::Ix3>()
            .map_err(|e| run_err(label, e))?,
    );
    if !has_motion(x_motion) {
        return Ok(());
    }
    let v_motion = extract(label, &out.values, "v_motion", x_motion.shape())?;
    finite(label, "v_motion", Some(i), v_motion.iter())?;
    x_motion.scaled_add(
        step.dt,
        &v_motion
            .into_dimensionality::<ndarray::Ix4>()
            .map_err(|e| run_err(label, e))?,
    );
    Ok(())
}

/// Output `name` of `graph` as a float32 view, refused unless its shape is `shape`.
fn extract<'o>(
    graph: &str,
    out: &'o SessionOutputs<'_>,
    name: &str,
    shape: &[usize],
) -> Result<ndarray::ArrayViewD<'o, f32>, PolicyError> {
    let value = out.get(name).ok_or_else(|| PolicyError::Output {
        graph: graph.into(),
        output: name.into(),
        got: "nothing".into(),
        expected: format!("float32 {shape:?}"),
    })?;
    let view = value
        .try_extract_array::<f32>()
        .map_err(|e| PolicyError::Output {
            graph: graph.into(),
            output: name.into(),
            got: e.to_string(),
            expected: format!("float32 {shape:?}"),
        })?;
    if view.shape() != shape {
        return Err(PolicyError::Output {
            graph: graph.into(),
            output: name.into(),
            got: format!("shape {:?}", view.shape()),
            expected: format!("float32 {shape:?}"),
        });
    }
    Ok(view)
}

/// The first non-finite value of `output` (of denoising `step`, if any) as an error.
fn finite<'a>(
    graph: &str,
    output: &str,
    step: Option<usize>,
    mut values: impl Iterator<Item = &'a f32>,
) -> Result<(), PolicyError> {
    match values.position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(index) => Err(PolicyError::NonFinite {
            graph: graph.into(),
            output: output.into(),
            step,
            index,
        }),
    }
}
