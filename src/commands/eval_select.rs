//! `eval --select`: which candidate runs (the verifier's, or a control beside it), and the
//! verifier's diagnostics against each candidate's outcome.
//!
//! Every chunk with K > 1 is scored by an oracle: each candidate's actions (the rows the
//! executor would play, `delay .. delay + execute`) run open loop on a copy of the simulator
//! at the observation's state, and the task's staged value after them
//! ([`TaskMonitor::staged_value`]: progress, with the approach before contact for push and
//! pick) is the candidate's outcome (a success counts above any value). `oracle` runs the
//! best, and keeps the verifier's choice when it is among the best. The others are compared
//! with it: Spearman's rank correlation between the verifier's scores and the outcomes per
//! chunk, and the pairwise AUC (the share of candidate pairs with different outcomes the
//! verifier orders right).

use std::{
    str::FromStr,
    sync::{Arc, Mutex},
};

use rand::{Rng, SeedableRng};

use super::eval_dump::Recorder;
use crate::{
    pipeline::Selection,
    policy::Chunk,
    robot::{Arm, ArmState, Command, RobotError},
    sim::{SimArm, SimSnapshot},
    tasks::{TaskMonitor, WatchedArm},
};

/// How a chunk's candidate is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Select {
    /// The motion-aware verifier's choice (what `run` does).
    Verifier,
    /// Candidate 0, as if K were 1 with the same noise stream.
    First,
    /// A uniformly random candidate (seeded per episode).
    Random,
    /// The candidate whose actions do best on a copy of the simulator: an upper bound for any
    /// verifier.
    Oracle,
}

impl Select {
    /// The name on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Select::Verifier => "verifier",
            Select::First => "first",
            Select::Random => "random",
            Select::Oracle => "oracle",
        }
    }
}

impl FromStr for Select {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        [
            Select::Verifier,
            Select::First,
            Select::Random,
            Select::Oracle,
        ]
        .into_iter()
        .find(|v| v.as_str() == s)
        .ok_or_else(|| format!("--select {s:?}: choose verifier, first, random or oracle"))
    }
}

/// The verifier's ranking quality over an episode's chunks.
#[derive(Debug, Clone, Default)]
pub struct Diagnostics {
    /// Spearman's correlation of each chunk that had one (candidates with different
    /// outcomes), in chunk order: kept apart so that a row's mean sums them in one fixed
    /// order whichever worker ran the episode.
    pub spearman: Vec<f64>,
    /// Candidate pairs with different outcomes that the verifier ordered right (ties ½; a
    /// sum of halves, exact in any order).
    pub pairs_right: f64,
    /// Candidate pairs with different outcomes.
    pub pairs: u64,
}

impl Diagnostics {
    /// Appends the next episode's.
    pub fn add(&mut self, o: &Diagnostics) {
        self.spearman.extend_from_slice(&o.spearman);
        self.pairs_right += o.pairs_right;
        self.pairs += o.pairs;
    }
}

/// Ranks (1-based, ties averaged).
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            r[k] = avg;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rank correlation; `None` when either side is constant.
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    (saa > 0.0 && sbb > 0.0).then(|| sab / (saa * sbb).sqrt())
}

/// The simulator state at each observation, for the oracle: the episode's arm, publishing a
/// snapshot after every command (the cameras render the same state).
pub struct SnapshotArm {
    inner: WatchedArm,
    latest: Arc<Mutex<SimSnapshot>>,
}

impl SnapshotArm {
    /// Wraps `inner`; the returned handle always holds its latest state.
    pub fn new(inner: WatchedArm) -> (SnapshotArm, Arc<Mutex<SimSnapshot>>) {
        let latest = Arc::new(Mutex::new(inner.sim().snapshot()));
        (
            SnapshotArm {
                inner,
                latest: latest.clone(),
            },
            latest,
        )
    }
}

impl Arm for SnapshotArm {
    fn apply(&mut self, command: &Command) -> Result<(), RobotError> {
        self.inner.apply(command)?;
        if let Ok(mut l) = self.latest.lock() {
            *l = self.inner.sim().snapshot();
        }
        Ok(())
    }

    fn state(&self) -> ArmState {
        self.inner.state()
    }
}

/// What the oracle needs to score a chunk's candidates.
pub struct Oracle {
    /// The scene at reset (restored to each observation's state before a candidate runs).
    pub scratch: SimArm,
    /// The task's progress measure, started at reset.
    pub monitor: TaskMonitor,
    /// The arm's latest state.
    pub latest: Arc<Mutex<SimSnapshot>>,
    /// First row the executor plays (the inference delay).
    pub delay: usize,
    /// Rows it plays before the next chunk takes over.
    pub execute: usize,
}

impl Oracle {
    /// The state vector of the simulator state the oracle scores the next chunk from (for
    /// `--dump-candidates` to check that it is the observation's).
    pub fn scored_from(&mut self) -> Option<[f32; crate::sim::STATE_DIM]> {
        let snapshot = self.latest.lock().map(|s| *s).ok()?;
        self.scratch.restore(&snapshot).ok()?;
        Some(self.scratch.state())
    }

    /// Each candidate's outcome (higher is better): the task's staged value after its rows
    /// ([`TaskMonitor::staged_value`]), plus 1000 when the task's success test held during
    /// them.
    fn outcomes(&mut self, chunk: &Chunk) -> Vec<f64> {
        let Ok(snapshot) = self.latest.lock().map(|s| *s) else {
            return Vec::new();
        };
        let (k, h, _) = chunk.candidates_action.dim();
        let rows = self.delay.min(h)..(self.delay + self.execute).min(h);
        (0..k)
            .map(|j| {
                if self.scratch.restore(&snapshot).is_err() {
                    return f64::NEG_INFINITY;
                }
                let mut done = false;
                for r in rows.clone() {
                    let row = chunk.candidates_action.slice(ndarray::s![j, r, ..]);
                    let applied = match row.as_slice() {
                        Some(a) => self.scratch.apply_action(a),
                        None => self.scratch.apply_action(&row.to_vec()),
                    };
                    if applied.is_err() {
                        return f64::NEG_INFINITY;
                    }
                    done |= self.monitor.is_done_now(&self.scratch);
                }
                // Staged: before contact a push or pick chunk still has a better candidate.
                let value = self.monitor.staged_value(&self.scratch);
                if done {
                    1e3 + value
                } else {
                    value
                }
            })
            .collect()
    }
}

/// The producer's selection for `select`, scoring every chunk with `oracle`, adding the
/// verifier's diagnostics to `diag` and, with `dump`, each scored chunk to the episode's
/// records.
pub fn selection(
    select: Select,
    mut oracle: Oracle,
    seed: u64,
    diag: Arc<Mutex<Diagnostics>>,
    dump: Option<Recorder>,
) -> Selection {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5e1e_c7ed);
    Selection::Pick(Box::new(move |chunk: &Chunk| {
        let k = chunk.candidates_action.shape()[0];
        if k <= 1 {
            return 0;
        }
        let outcomes = oracle.outcomes(chunk);
        if let (Some(scores), Ok(mut d)) = (&chunk.scores, diag.lock()) {
            let s: Vec<f64> = scores.iter().map(|&x| f64::from(x)).collect();
            if let Some(rho) = spearman(&s, &outcomes) {
                d.spearman.push(rho);
            }
            for a in 0..k {
                for b in 0..k {
                    if outcomes[a] > outcomes[b] {
                        d.pairs += 1;
                        d.pairs_right += match s[a].total_cmp(&s[b]) {
                            std::cmp::Ordering::Greater => 1.0,
                            std::cmp::Ordering::Equal => 0.5,
                            std::cmp::Ordering::Less => 0.0,
                        };
                    }
                }
            }
        }
        let pick = match select {
            Select::Verifier => chunk.chosen,
            Select::First => 0,
            Select::Random => rng.random_range(0..k),
            // The best; among equals the verifier's choice, else the first.
            Select::Oracle => {
                let best = outcomes.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                if outcomes.get(chunk.chosen) == Some(&best) {
                    chunk.chosen
                } else {
                    outcomes.iter().position(|&o| o == best).unwrap_or(0)
                }
            }
        };
        if let Some(dump) = &dump {
            dump.record(chunk, &outcomes, pick, oracle.scored_from());
        }
        pick
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_is_one_for_the_same_order_and_none_for_a_constant() {
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[10.0, 20.0, 30.0]), Some(1.0));
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]), Some(-1.0));
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[5.0, 5.0, 5.0]), None);
        // Ties take their average rank.
        let r = spearman(&[1.0, 1.0, 2.0, 3.0], &[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert!((r - 0.9487).abs() < 1e-3, "{r}");
        assert!("oracle".parse::<Select>() == Ok(Select::Oracle));
        assert!("best".parse::<Select>().unwrap_err().contains("oracle"));
    }
}
