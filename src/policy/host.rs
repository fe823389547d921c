//! The plain backend: every graph call is a `session.run` with all inputs given by reference.
//!
//! The encoder's outputs stay ONNX Runtime values and are handed to later graphs by reference,
//! never copied; the candidates are host arrays, borrowed zero-copy for each call.

use std::{borrow::Cow, collections::HashMap, convert::Infallible};

use ndarray::{Array1, Array3, Array4};
use ort::{
    session::{SessionInputValue, SessionOutputs},
    value::{DynValue, TensorRef},
};

use super::{
    keep_outputs, no_verifier, run_err,
    sampler::{Backend, Candidates, Outputs},
    Graphs, ObsValues, Plan, PolicyError, Source, Stage, Step,
};
use crate::engine::GraphSession;

/// One chunk's graphs run by plain `session.run`.
pub(super) struct Host<'p>(pub Graphs<'p>);

impl Backend for Host<'_> {
    /// Candidates never leave the host here.
    type Device = Infallible;

    fn encode(&mut self) -> Result<(), PolicyError> {
        let g = &mut self.0;
        let Stage { plan, session } = &mut *g.encoder;
        let no_cache = HashMap::new();
        let inputs = feed(plan, g.obs, &no_cache, None)?;
        let mut out = run(session, &plan.label, inputs)?;
        g.cache = keep_outputs(&plan.label, g.kept_outputs, &mut out)?;
        Ok(())
    }

    fn start_steps(&mut self) -> Result<(), PolicyError> {
        Ok(())
    }

    fn upload(
        &mut self,
        x_action: Array3<f32>,
        x_motion: Array4<f32>,
    ) -> Result<Candidates<Infallible>, PolicyError> {
        Ok(Candidates::Host(x_action, x_motion))
    }

    fn velocity(
        &mut self,
        x_action: &Array3<f32>,
        x_motion: &Array4<f32>,
        t: &Array1<f32>,
    ) -> Result<Outputs<'_>, PolicyError> {
        let g = &mut self.0;
        let Stage { plan, session } = &mut *g.denoiser;
        run_with(plan, session, g.obs, &g.cache, x_action, x_motion, t)
    }

    fn advance(
        &mut self,
        x: &mut Infallible,
        _: &Step,
        _: &Array1<f32>,
        _: bool,
    ) -> Result<(), PolicyError> {
        match *x {}
    }

    fn download(&mut self, x: Infallible) -> Result<(Array3<f32>, Array4<f32>), PolicyError> {
        match x {}
    }

    fn denoiser(&self) -> &str {
        &self.0.denoiser.plan.label
    }

    fn has_verifier(&self) -> bool {
        self.0.verifier.is_some()
    }

    fn verify(
        &mut self,
        x_action: &Array3<f32>,
        x_motion: &Array4<f32>,
        t: &Array1<f32>,
    ) -> Result<Outputs<'_>, PolicyError> {
        let g = &mut self.0;
        let Some(Stage { plan, session }) = g.verifier.as_deref_mut() else {
            return Err(no_verifier());
        };
        run_with(plan, session, g.obs, &g.cache, x_action, x_motion, t)
    }
}

/// Runs a graph that reads the candidates (denoiser or verifier), borrowing them zero-copy.
fn run_with<'s>(
    plan: &'s Plan,
    session: &'s mut GraphSession,
    obs: &ObsValues,
    cache: &HashMap<String, DynValue>,
    x_action: &Array3<f32>,
    x_motion: &Array4<f32>,
    t: &Array1<f32>,
) -> Result<Outputs<'s>, PolicyError> {
    let label = plan.label.as_str();
    let dynamic = Dynamic::new(x_action, x_motion, t, label)?;
    let inputs = feed(plan, obs, cache, Some(&dynamic))?;
    let values = run(session, label, inputs)?;
    Ok(Outputs {
        graph: label,
        values,
    })
}

/// The per-step tensors, borrowed zero-copy from the sampler's buffers.
struct Dynamic<'a> {
    /// Actions `[K, H, A]`.
    x_action: TensorRef<'a, f32>,
    /// Motion `[K, H, Vm, 10]`, also the verifier's `motion`; `None` for an action-only
    /// bundle, whose graphs take no motion (an empty tensor is never built).
    x_motion: Option<TensorRef<'a, f32>>,
    /// Flow time `[K]`.
    t: TensorRef<'a, f32>,
}

impl<'a> Dynamic<'a> {
    /// Views of the three buffers as ONNX Runtime tensors.
    fn new(
        x_action: &'a Array3<f32>,
        x_motion: &'a Array4<f32>,
        t: &'a Array1<f32>,
        label: &str,
    ) -> Result<Self, PolicyError> {
        Ok(Self {
            x_action: TensorRef::from_array_view(x_action.view()).map_err(|e| run_err(label, e))?,
            x_motion: match super::sampler::has_motion(x_motion) {
                true => Some(
                    TensorRef::from_array_view(x_motion.view()).map_err(|e| run_err(label, e))?,
                ),
                false => None,
            },
            t: TensorRef::from_array_view(t.view()).map_err(|e| run_err(label, e))?,
        })
    }
}

/// Named inputs of one `run`.
type Inputs<'i, 'v> = Vec<(Cow<'i, str>, SessionInputValue<'v>)>;

/// Every input `plan` names, by reference to where its [`Source`] keeps it.
fn feed<'i, 'v>(
    plan: &'i Plan,
    obs: &'v ObsValues,
    cache: &'v HashMap<String, DynValue>,
    dynamic: Option<&'v Dynamic<'_>>,
) -> Result<Inputs<'i, 'v>, PolicyError> {
    let missing = |name: &str| {
        PolicyError::Request(format!(
            "{}: input {name} has no value at this stage",
            plan.label
        ))
    };
    plan.inputs
        .iter()
        .map(|(name, source)| {
            let value: SessionInputValue<'v> = match source {
                Source::Images => (&obs.images).into(),
                Source::Lang => (&obs.lang).into(),
                Source::LangMask => (&obs.lang_mask).into(),
                Source::State => (&obs.state).into(),
                Source::XAction => dynamic.ok_or_else(|| missing(name))?.x_action.view().into(),
                Source::XMotion | Source::Motion => dynamic
                    .and_then(|d| d.x_motion.as_ref())
                    .ok_or_else(|| missing(name))?
                    .view()
                    .into(),
                Source::T => dynamic.ok_or_else(|| missing(name))?.t.view().into(),
                Source::Encoder(n) => cache.get(n).ok_or_else(|| missing(name))?.into(),
            };
            Ok((Cow::Borrowed(name.as_str()), value))
        })
        .collect()
}

/// `session.run`, with errors naming the graph.
fn run<'s>(
    session: &'s mut GraphSession,
    label: &str,
    inputs: Inputs<'_, '_>,
) -> Result<SessionOutputs<'s>, PolicyError> {
    session.session.run(inputs).map_err(|e| run_err(label, e))
}
