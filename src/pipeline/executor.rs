//! The control executor's logic: which action to play at each control step.
//!
//! Pure and allocation-free; the threads around it (or a test) feed it chunks and ticks.
//! Every chunk carries the control step of the observation it was computed from, so at step
//! `n` the executor plays action `n − obs_step`: the actions that inference delay made stale
//! are skipped, and a chunk never plays past its horizon — then the arm holds (starvation).

use serde::Deserialize;

/// A decoded action chunk in raw units, as the executor holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkBuf {
    /// Sequence number, from 1.
    pub id: u64,
    /// Control step at which the observation behind this chunk was taken.
    pub obs_step: u64,
    /// H.
    pub horizon: usize,
    /// A.
    pub dim: usize,
    /// `[H, A]` row-major, raw units.
    pub actions: Vec<f32>,
    /// When the worker handed the chunk over (for the hand-off wait in profiles).
    pub ready_at: Option<std::time::Instant>,
}

impl ChunkBuf {
    /// Action `index` of the chunk.
    pub fn action(&self, index: usize) -> &[f32] {
        &self.actions[index * self.dim..(index + 1) * self.dim]
    }
}

/// How one chunk hands over to the next.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Transition {
    /// The new chunk takes over at once.
    Switch,
    /// Cross-fade from the old chunk to the new one over a few steps.
    Blend,
    /// The new chunk was denoised with the committed actions inpainted, so it takes over at
    /// once and agrees with what the arm was doing.
    Inpaint,
}

impl std::fmt::Display for Transition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Switch => "switch",
            Self::Blend => "blend",
            Self::Inpaint => "inpaint",
        })
    }
}

/// Why the executor holds instead of playing an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldReason {
    /// No chunk has arrived yet.
    Startup,
    /// The active chunk ran out before the next arrived.
    Starved,
}

/// What to do at one control step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Play {
    /// Play action `index` of chunk `chunk` (written to the output buffer).
    Action {
        /// Chunk id.
        chunk: u64,
        /// Index in the chunk.
        index: usize,
        /// Whether it was cross-faded with the previous chunk.
        blended: bool,
    },
    /// Hold position.
    Hold(HoldReason),
}

/// Counters the run summary reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExecutorCounters {
    /// Ticks executed.
    pub ticks: u64,
    /// Ticks that held for lack of a chunk at startup.
    pub startup_holds: u64,
    /// Ticks that held because the active chunk ran out.
    pub starvations: u64,
    /// Chunks that took over.
    pub chunks_started: u64,
    /// Chunks that arrived past their horizon and were dropped unplayed.
    pub chunks_late: u64,
    /// Leading actions of arriving chunks that were already in the past.
    pub actions_skipped: u64,
}

/// The executor.
#[derive(Debug)]
pub struct Executor {
    transition: Transition,
    blend_steps: u64,
    active: Option<ChunkBuf>,
    /// The chunk being faded out, and the step the fade started.
    fading: Option<(ChunkBuf, u64)>,
    counters: ExecutorCounters,
}

impl Executor {
    /// An executor with no chunk yet.
    pub fn new(transition: Transition, blend_steps: usize) -> Self {
        Self {
            transition,
            blend_steps: blend_steps.max(1) as u64,
            active: None,
            fading: None,
            counters: ExecutorCounters::default(),
        }
    }

    /// The chunk playing now.
    pub fn active(&self) -> Option<&ChunkBuf> {
        self.active.as_ref()
    }

    /// Counters so far.
    pub fn counters(&self) -> ExecutorCounters {
        self.counters
    }

    /// Takes a chunk that arrived at control step `now`. Returns chunks no longer needed, so
    /// the caller can hand their buffers back instead of freeing them here.
    pub fn accept(&mut self, chunk: ChunkBuf, now: u64) -> [Option<ChunkBuf>; 2] {
        let index = now.saturating_sub(chunk.obs_step) as usize;
        if index >= chunk.horizon {
            self.counters.chunks_late += 1;
            return [Some(chunk), None];
        }
        self.counters.chunks_started += 1;
        self.counters.actions_skipped += index as u64;
        let old = self.active.replace(chunk);
        match (self.transition, old) {
            (Transition::Blend, Some(old)) => {
                let retired = self.fading.replace((old, now)).map(|(c, _)| c);
                [retired, None]
            }
            (_, old) => [old, self.fading.take().map(|(c, _)| c)],
        }
    }

    /// Decides control step `step`, writing the action (raw units) into `out` when playing.
    pub fn tick(&mut self, step: u64, out: &mut [f32]) -> Play {
        self.counters.ticks += 1;
        let Some(active) = &self.active else {
            self.counters.startup_holds += 1;
            return Play::Hold(HoldReason::Startup);
        };
        let index = step.saturating_sub(active.obs_step) as usize;
        if step < active.obs_step || index >= active.horizon {
            self.counters.starvations += 1;
            return Play::Hold(HoldReason::Starved);
        }
        out[..active.dim].copy_from_slice(active.action(index));
        let mut blended = false;
        if let Some((old, start)) = &self.fading {
            let since = step.saturating_sub(*start) + 1;
            let old_index = step.saturating_sub(old.obs_step) as usize;
            if since <= self.blend_steps && old_index < old.horizon {
                // Weight of the new chunk rises linearly; reaches 1 after `blend_steps`.
                let w = since as f32 / (self.blend_steps + 1) as f32;
                for (o, p) in out[..active.dim].iter_mut().zip(old.action(old_index)) {
                    *o = w * *o + (1.0 - w) * p;
                }
                blended = true;
            }
        }
        Play::Action {
            chunk: active.id,
            index,
            blended,
        }
    }

    /// Drops a finished fade, returning its buffer for reuse.
    pub fn retire_faded(&mut self, step: u64) -> Option<ChunkBuf> {
        match &self.fading {
            Some((_, start)) if step.saturating_sub(*start) + 1 > self.blend_steps => {
                self.fading.take().map(|(c, _)| c)
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(id: u64, obs_step: u64, h: usize, base: f32) -> ChunkBuf {
        ChunkBuf {
            ready_at: None,
            id,
            obs_step,
            horizon: h,
            dim: 1,
            actions: (0..h).map(|i| base + i as f32).collect(),
        }
    }

    #[test]
    fn plays_the_action_for_now_compensating_inference_delay() {
        let mut e = Executor::new(Transition::Switch, 1);
        let mut out = [0.0];
        assert_eq!(e.tick(0, &mut out), Play::Hold(HoldReason::Startup));
        // Observation at step 10, chunk arrives at step 13: actions 0..3 are past.
        e.accept(chunk(1, 10, 8, 100.0), 13);
        assert_eq!(
            e.tick(13, &mut out),
            Play::Action {
                chunk: 1,
                index: 3,
                blended: false
            }
        );
        assert_eq!(out[0], 103.0);
        assert_eq!(e.counters().actions_skipped, 3);
    }

    #[test]
    fn holds_past_the_horizon_and_drops_late_chunks() {
        let mut e = Executor::new(Transition::Switch, 1);
        let mut out = [0.0];
        e.accept(chunk(1, 0, 4, 0.0), 0);
        for s in 0..4 {
            assert!(
                matches!(e.tick(s, &mut out), Play::Action { index, .. } if index == s as usize)
            );
        }
        assert_eq!(e.tick(4, &mut out), Play::Hold(HoldReason::Starved));
        assert_eq!(e.tick(5, &mut out), Play::Hold(HoldReason::Starved));
        assert_eq!(e.counters().starvations, 2);
        // A chunk whose whole horizon is in the past never plays.
        let back = e.accept(chunk(2, 0, 4, 0.0), 9);
        assert_eq!(back[0].as_ref().map(|c| c.id), Some(2));
        assert_eq!(e.counters().chunks_late, 1);
        assert_eq!(e.tick(9, &mut out), Play::Hold(HoldReason::Starved));
    }

    #[test]
    fn switch_returns_the_old_buffer_and_blend_fades() {
        let mut e = Executor::new(Transition::Switch, 1);
        let mut out = [0.0];
        e.accept(chunk(1, 0, 10, 0.0), 0);
        let back = e.accept(chunk(2, 4, 10, 100.0), 5);
        assert_eq!(back[0].as_ref().map(|c| c.id), Some(1));
        e.tick(5, &mut out);
        assert_eq!(out[0], 101.0);

        let mut e = Executor::new(Transition::Blend, 3);
        e.accept(chunk(1, 0, 10, 0.0), 0);
        assert!(e
            .accept(chunk(2, 4, 10, 100.0), 5)
            .iter()
            .all(Option::is_none));
        let mut seen = vec![];
        for s in 5..10 {
            let p = e.tick(s, &mut out);
            seen.push((out[0], matches!(p, Play::Action { blended: true, .. })));
            if let Some(c) = e.retire_faded(s) {
                assert_eq!(c.id, 1);
            }
        }
        // Weights 1/4, 2/4, 3/4 of the new chunk, then the new chunk alone.
        assert_eq!(seen[0], (0.25 * 101.0 + 0.75 * 5.0, true));
        assert_eq!(seen[2], (0.75 * 103.0 + 0.25 * 7.0, true));
        assert_eq!(seen[3], (104.0, false));
    }

    #[test]
    fn tick_does_not_allocate_or_touch_more_than_the_action() {
        let mut e = Executor::new(Transition::Switch, 1);
        e.accept(
            ChunkBuf {
                id: 1,
                obs_step: 0,
                horizon: 2,
                dim: 3,
                actions: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
                ready_at: None,
            },
            0,
        );
        let mut out = [9.0; 5];
        e.tick(1, &mut out);
        assert_eq!(out, [4.0, 5.0, 6.0, 9.0, 9.0]);
    }
}
