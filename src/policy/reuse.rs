//! Encoder reuse: a chunk may skip the encoder and denoise against the keys/values the
//! previous chunk's encoder pass left, trading observation freshness for rate (deployments of
//! pi0.5 do the same to reach higher rates). Off by default.
//!
//! Only the encoder's outputs are reused. The denoiser still gets this chunk's state, and the
//! instruction is always this chunk's: a changed instruction (or a different image size)
//! always runs the encoder, whatever the policy says.

use std::{collections::HashMap, fmt, str::FromStr};

use ndarray::{Array1, Array2, Array4};
use ort::value::DynValue;
use serde::Deserialize;

/// When the encoder may be skipped (`[runtime] encoder_reuse`, `--encoder-reuse`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum EncoderReuse {
    /// Every chunk runs the encoder (the default).
    #[default]
    Off,
    /// The encoder runs on one chunk in `n` (n ≥ 2); the `n − 1` after it reuse its outputs.
    Every(u32),
    /// The encoder runs when the images differ from the ones it last saw by more than
    /// `threshold` (mean absolute difference over every pixel and channel, as a fraction of
    /// 255), and at the latest on the `max_age`-th chunk after its last run.
    Change {
        /// Mean absolute pixel difference, 0 < threshold < 1.
        threshold: f32,
        /// Most chunks in a row that reuse one encoder pass (≥ 1).
        max_age: u32,
    },
}

/// `change:T` without `,max-age=N` reuses at most this many chunks in a row: however still
/// the scene, the encoding is never older than the chunk before.
pub const DEFAULT_MAX_AGE: u32 = 1;

impl fmt::Display for EncoderReuse {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Off => write!(f, "off"),
            Self::Every(n) => write!(f, "every:{n}"),
            Self::Change { threshold, max_age } => {
                write!(f, "change:{threshold},max-age={max_age}")
            }
        }
    }
}

impl FromStr for EncoderReuse {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let usage = "give `off`, `every:N` (the encoder runs on one chunk in N, N ≥ 2) or `change:T[,max-age=N]` (it runs when the images' mean absolute difference exceeds T, 0 < T < 1, or after N reusing chunks)";
        let bad = |why: String| format!("encoder reuse {s:?}: {why}; {usage}");
        if s == "off" {
            return Ok(Self::Off);
        }
        if let Some(n) = s.strip_prefix("every:") {
            let n: u32 = n
                .parse()
                .map_err(|_| bad(format!("{n:?} is not a whole number")))?;
            if n < 2 {
                return Err(bad(format!("every:{n} would never reuse")));
            }
            return Ok(Self::Every(n));
        }
        if let Some(rest) = s.strip_prefix("change:") {
            let (t, age) = match rest.split_once(',') {
                Some((t, opt)) => {
                    let n = opt
                        .strip_prefix("max-age=")
                        .ok_or_else(|| bad(format!("unknown option {opt:?}")))?;
                    let n: u32 = n
                        .parse()
                        .map_err(|_| bad(format!("max-age {n:?} is not a whole number")))?;
                    (t, n)
                }
                None => (rest, DEFAULT_MAX_AGE),
            };
            let threshold: f32 = t
                .parse()
                .map_err(|_| bad(format!("threshold {t:?} is not a number")))?;
            if !(threshold > 0.0 && threshold < 1.0) {
                return Err(bad(format!("threshold {threshold} is outside (0, 1)")));
            }
            if age == 0 {
                return Err(bad("max-age=0 would never reuse".into()));
            }
            return Ok(Self::Change {
                threshold,
                max_age: age,
            });
        }
        Err(bad("unknown policy".into()))
    }
}

impl<'de> Deserialize<'de> for EncoderReuse {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// The last encoder pass: its outputs and what it was computed from.
pub(super) struct Encoding {
    /// The encoder outputs later graphs consume.
    pub(super) cache: HashMap<String, DynValue>,
    /// The images it saw, uint8 `[V, h, w, 3]`.
    images: Array4<u8>,
    /// The instruction it saw.
    lang: Array2<f32>,
    /// Its mask.
    mask: Array1<bool>,
    /// Chunks that reused it since it ran.
    age: u32,
}

impl Encoding {
    /// A fresh encoder pass's outputs for `images` and the instruction.
    pub(super) fn new(
        cache: HashMap<String, DynValue>,
        images: &Array4<u8>,
        lang: &Array2<f32>,
        mask: &Array1<bool>,
    ) -> Self {
        Self {
            cache,
            images: images.clone(),
            lang: lang.clone(),
            mask: mask.clone(),
            age: 0,
        }
    }

    /// Whether a chunk for `images` and this instruction may reuse this pass under `policy`;
    /// counts the reuse when it may.
    pub(super) fn admit(
        &mut self,
        policy: EncoderReuse,
        images: &Array4<u8>,
        lang: &Array2<f32>,
        mask: &Array1<bool>,
    ) -> bool {
        if self.images.dim() != images.dim() || self.lang != lang || self.mask != mask {
            return false;
        }
        let reuse = match policy {
            EncoderReuse::Off => false,
            EncoderReuse::Every(n) => self.age + 1 < n,
            EncoderReuse::Change { threshold, max_age } => {
                self.age < max_age && mean_abs_diff(&self.images, images) <= threshold
            }
        };
        if reuse {
            self.age += 1;
        }
        reuse
    }
}

/// Mean absolute difference of two same-shape uint8 images, as a fraction of 255.
pub fn mean_abs_diff(a: &Array4<u8>, b: &Array4<u8>) -> f32 {
    let n = a.len().max(1);
    let sum: u64 = a
        .iter()
        .zip(b.iter())
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    (sum as f64 / (n as f64 * 255.0)) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encoding(images: &Array4<u8>) -> Encoding {
        Encoding::new(
            HashMap::new(),
            images,
            &Array2::zeros((2, 3)),
            &Array1::from_elem(2, true),
        )
    }

    #[test]
    fn parses_and_prints_every_policy() {
        for (s, want) in [
            ("off", EncoderReuse::Off),
            ("every:2", EncoderReuse::Every(2)),
            (
                "change:0.02",
                EncoderReuse::Change {
                    threshold: 0.02,
                    max_age: DEFAULT_MAX_AGE,
                },
            ),
            (
                "change:0.05,max-age=4",
                EncoderReuse::Change {
                    threshold: 0.05,
                    max_age: 4,
                },
            ),
        ] {
            let got: EncoderReuse = s.parse().unwrap();
            assert_eq!(got, want, "{s}");
            assert_eq!(got.to_string().parse::<EncoderReuse>().unwrap(), want);
        }
        for bad in [
            "every:1",
            "every:x",
            "change:0",
            "change:1.5",
            "change:0.1,max-age=0",
            "change:0.1,age=3",
            "sometimes",
            "",
        ] {
            let e = bad.parse::<EncoderReuse>().unwrap_err();
            assert!(e.contains("every:N") && e.contains(bad), "{bad}: {e}");
        }
    }

    #[test]
    fn every_n_runs_the_encoder_on_one_chunk_in_n() {
        let img = Array4::<u8>::zeros((1, 2, 2, 3));
        let (lang, mask) = (Array2::zeros((2, 3)), Array1::from_elem(2, true));
        for n in 2..5u32 {
            let mut e = encoding(&img);
            let mut pattern = Vec::new();
            for _ in 0..(2 * n) {
                let reuse = e.admit(EncoderReuse::Every(n), &img, &lang, &mask);
                if !reuse {
                    e = encoding(&img);
                }
                pattern.push(reuse);
            }
            // After the first (fresh) pass: n − 1 reuses, then a run, and again.
            let runs = pattern.iter().filter(|r| !**r).count() as u32;
            assert_eq!(runs, 2, "every:{n}: {pattern:?}");
            assert!(!pattern[n as usize - 1], "every:{n}: {pattern:?}");
        }
        let mut e = encoding(&img);
        assert!(!e.admit(EncoderReuse::Off, &img, &lang, &mask));
    }

    #[test]
    fn change_reuses_only_while_the_images_stay_close_and_young() {
        let img = Array4::<u8>::from_elem((1, 4, 4, 3), 100);
        let (lang, mask) = (Array2::zeros((2, 3)), Array1::from_elem(2, true));
        let policy = EncoderReuse::Change {
            threshold: 0.05,
            max_age: 2,
        };
        let mut e = encoding(&img);
        let near = Array4::<u8>::from_elem((1, 4, 4, 3), 110); // 10/255 = 0.039
        let far = Array4::<u8>::from_elem((1, 4, 4, 3), 120); // 20/255 = 0.078
        assert!(e.admit(policy, &near, &lang, &mask));
        assert!(!e.admit(policy, &far, &lang, &mask));
        assert!(e.admit(policy, &img, &lang, &mask));
        assert!(!e.admit(policy, &img, &lang, &mask), "max-age 2 reached");
        // Another instruction or image size never reuses.
        let mut e = encoding(&img);
        assert!(!e.admit(policy, &img, &Array2::ones((2, 3)), &mask));
        assert!(!e.admit(policy, &img, &lang, &Array1::from_elem(2, false)));
        assert!(!e.admit(policy, &Array4::zeros((1, 4, 5, 3)), &lang, &mask));
    }
}
