//! Turns observations into executor chunks: the policy plus the bookkeeping around it
//! (chunk ids, per-chunk seeds, inpainting guidance from the chunk being executed).

use std::time::Duration;

use ndarray::{Array2, Array3};

use super::executor::{ChunkBuf, Transition};
use crate::{
    bundle::Language,
    policy::{Chunk, ChunkPolicy, ChunkRequest, Guidance, Noise, Observation, PolicyError},
};

/// One produced chunk with what the summary and the recording need.
#[derive(Debug)]
pub struct Produced {
    /// For the executor.
    pub buf: ChunkBuf,
    /// The full policy output (motion, scores, timing).
    pub chunk: Chunk,
    /// Wall time of the inference.
    pub latency: Duration,
    /// Seed of the chunk's initial noise (`Noise::Seeded`).
    pub noise_seed: u64,
    /// The inference delay (control steps) the chunk was computed for.
    pub delay: u32,
}

/// Which candidate of a chunk runs.
pub enum Selection {
    /// The verifier's choice (the policy's `chosen`).
    Verifier,
    /// Another rule (evaluation controls: first, random, oracle): given the chunk with every
    /// candidate's actions and motion and the verifier's scores, the index to run; the chunk
    /// then carries that candidate's actions and motion.
    Pick(Box<dyn FnMut(&Chunk) -> usize + Send>),
}

/// Owns the policy (local or remote) on the inference side.
pub struct Producer {
    policy: Box<dyn ChunkPolicy>,
    language: Language,
    candidates: usize,
    transition: Transition,
    seed: u64,
    next_id: u64,
    /// The last chunk handed out (obs step, raw actions, its motion in pixels), for
    /// inpainting the next one.
    last: Option<(u64, Array2<f32>, Array3<f32>)>,
    selection: Selection,
}

impl Producer {
    /// A producer for `candidates` candidates per chunk.
    pub fn new(
        policy: impl ChunkPolicy + 'static,
        language: Language,
        candidates: usize,
        transition: Transition,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        policy.check_candidates(candidates)?;
        Ok(Self {
            policy: Box::new(policy),
            language,
            candidates,
            transition,
            seed,
            next_id: 1,
            last: None,
            selection: Selection::Verifier,
        })
    }

    /// The same producer choosing candidates by `selection`.
    pub fn with_selection(mut self, selection: Selection) -> Self {
        self.selection = selection;
        self
    }

    /// Warms ONNX Runtime up on `obs` and returns the inference delay in control steps of
    /// `period`: the slower of two chunks after a first one (which pays for lazy
    /// initialisation and is not representative), rounded up, plus one step of hand-over.
    pub fn warm_up(&mut self, obs: &Observation, period: Duration) -> Result<u32, PolicyError> {
        let mut worst = Duration::ZERO;
        let mut i = 0;
        while i < 3 {
            let started = std::time::Instant::now();
            match self.policy.chunk(&ChunkRequest {
                obs,
                lang: &self.language,
                candidates: self.candidates,
                noise: &Noise::Seeded(self.seed),
                guidance: None,
                step: 0,
            }) {
                // A remote policy reconnecting: its reconnect window bounds the retries.
                Err(e) if e.is_transient() => continue,
                r => r?,
            };
            i += 1;
            if i > 1 {
                worst = worst.max(started.elapsed());
            }
        }
        Ok((worst.as_secs_f64() / period.as_secs_f64()).ceil() as u32 + 1)
    }

    /// Numbers the next chunk `id` (its noise seed is the producer's seed + `id`): `replay`
    /// computes a recorded chunk again under its recorded id.
    pub fn resume_at(&mut self, id: u64) {
        self.next_id = id;
    }

    /// Computes the chunk for an observation taken at control step `obs_step`; `delay` is the
    /// expected number of steps until it arrives (the frozen prefix when inpainting).
    /// `reuse` is a retired buffer to fill instead of allocating a new one.
    pub fn produce(
        &mut self,
        obs: &Observation,
        obs_step: u64,
        delay: u32,
        reuse: Option<ChunkBuf>,
    ) -> Result<Produced, PolicyError> {
        let guidance = match (self.transition, &self.last) {
            (Transition::Inpaint, Some((last_step, last, motion))) => {
                self.guidance(obs_step, *last_step, last, motion, delay)
            }
            _ => None,
        };
        let id = self.next_id;
        let noise_seed = self.seed.wrapping_add(id);
        let started = std::time::Instant::now();
        let mut chunk = self.policy.chunk(&ChunkRequest {
            obs,
            lang: &self.language,
            candidates: self.candidates,
            noise: &Noise::Seeded(noise_seed),
            guidance: guidance.as_ref(),
            step: obs_step,
        })?;
        if let Selection::Pick(pick) = &mut self.selection {
            let k = chunk.candidates_action.shape()[0];
            let j = pick(&chunk).min(k.saturating_sub(1));
            if j != chunk.chosen {
                chunk.action = chunk
                    .candidates_action
                    .index_axis(ndarray::Axis(0), j)
                    .to_owned();
                // The pick's own motion when the policy gave every candidate's (a server
                // that returns actions only gives none).
                chunk.motion = match chunk.candidates_motion.shape() {
                    [kk, _, vm, _] if *kk == k && *vm > 0 => chunk
                        .candidates_motion
                        .index_axis(ndarray::Axis(0), j)
                        .to_owned(),
                    _ => ndarray::Array3::zeros((chunk.action.nrows(), 0, 10)),
                };
                chunk.chosen = j;
            }
        }
        let latency = started.elapsed();
        self.next_id += 1;
        let (h, a) = chunk.action.dim();
        let mut buf = reuse.unwrap_or_else(|| ChunkBuf {
            id,
            obs_step,
            horizon: h,
            dim: a,
            actions: Vec::with_capacity(h * a),
            ready_at: None,
        });
        buf.id = id;
        buf.obs_step = obs_step;
        buf.horizon = h;
        buf.dim = a;
        buf.actions.clear();
        buf.actions.extend(chunk.action.iter());
        self.last = Some((obs_step, chunk.action.clone(), chunk.motion.clone()));
        Ok(Produced {
            buf,
            chunk,
            latency,
            noise_seed,
            delay,
        })
    }

    fn guidance(
        &self,
        obs_step: u64,
        last_step: u64,
        last: &Array2<f32>,
        last_motion: &Array3<f32>,
        delay: u32,
    ) -> Option<Guidance> {
        let offset = obs_step.checked_sub(last_step)? as usize;
        let h = last.nrows();
        if offset >= h {
            return None;
        }
        // Row j of the new chunk happens at obs_step + j = last_step + offset + j.
        let mut committed = Array2::<f32>::zeros(last.dim());
        committed
            .slice_mut(ndarray::s![..h - offset, ..])
            .assign(&last.slice(ndarray::s![offset.., ..]));
        let model = self.policy.actions_to_model(committed.view());
        let guidance = Guidance::ramp(model, delay as usize, h - offset);
        // The committed rows' motion too, when the last chunk has it (not an action-only
        // bundle, nor a chunk picked by a rule other than the verifier).
        if last_motion.len_of(ndarray::Axis(0)) != h || last_motion.len_of(ndarray::Axis(1)) == 0 {
            return Some(guidance);
        }
        let mut motion = Array3::<f32>::zeros(last_motion.dim());
        motion
            .slice_mut(ndarray::s![..h - offset, .., ..])
            .assign(&last_motion.slice(ndarray::s![offset.., .., ..]));
        Some(match self.policy.motion_to_model(motion.view()) {
            Some(m) => guidance.with_motion(m),
            None => guidance,
        })
    }
}
