//! Line faults the emulator injects, in both directions: corrupted bytes, dropped frames,
//! delayed frames. Seeded, so a failing run can be repeated.

use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Faults on the emulated line. Applied to the bytes the controller receives and to the frames
/// it sends.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Faults {
    /// Probability that any one byte has one bit flipped (0 ..= 1).
    pub corrupt_byte_rate: f64,
    /// Probability that a whole frame is lost (0 ..= 1).
    pub drop_frame_rate: f64,
    /// Extra latency added to every frame.
    pub delay: Duration,
}

impl Faults {
    /// No faults.
    pub const NONE: Self = Self {
        corrupt_byte_rate: 0.0,
        drop_frame_rate: 0.0,
        delay: Duration::ZERO,
    };

    /// Checks the rates are probabilities; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        for (name, p) in [
            ("corrupt_byte_rate", self.corrupt_byte_rate),
            ("drop_frame_rate", self.drop_frame_rate),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("{name} is {p}, must be within 0..=1"));
            }
        }
        Ok(())
    }
}

/// What the injector did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Injected {
    /// Bytes with a flipped bit.
    pub bytes_corrupted: u64,
    /// Frames (outgoing) or reads (incoming) that had at least one flipped bit.
    pub chunks_corrupted: u64,
    /// Frames dropped.
    pub frames_dropped: u64,
    /// Frames held back by the delay.
    pub frames_delayed: u64,
}

/// Draws the faults.
#[derive(Debug, Clone)]
pub(crate) struct Injector {
    pub(crate) faults: Faults,
    rng: ChaCha8Rng,
    pub(crate) done: Injected,
}

impl Injector {
    pub(crate) fn new(faults: Faults, seed: u64) -> Self {
        Self {
            faults,
            rng: ChaCha8Rng::seed_from_u64(seed),
            done: Injected::default(),
        }
    }

    /// Whether to lose this frame.
    pub(crate) fn drop_frame(&mut self) -> bool {
        let p = self.faults.drop_frame_rate;
        let drop = p > 0.0 && self.rng.random_bool(p);
        self.done.frames_dropped += u64::from(drop);
        drop
    }

    /// Flips one random bit in each byte chosen at the corruption rate.
    pub(crate) fn corrupt(&mut self, bytes: &mut [u8]) {
        let p = self.faults.corrupt_byte_rate;
        if p <= 0.0 {
            return;
        }
        let mut hit = false;
        for b in bytes.iter_mut() {
            if self.rng.random_bool(p) {
                *b ^= 1 << self.rng.random_range(0..8u32);
                self.done.bytes_corrupted += 1;
                hit = true;
            }
        }
        self.done.chunks_corrupted += u64::from(hit);
    }

    /// The delay for one frame (counted when non-zero).
    pub(crate) fn delay(&mut self) -> Duration {
        let d = self.faults.delay;
        self.done.frames_delayed += u64::from(!d.is_zero());
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_are_honoured_and_seeded() {
        let faults = Faults {
            corrupt_byte_rate: 0.01,
            drop_frame_rate: 0.1,
            delay: Duration::from_millis(3),
        };
        let mut a = Injector::new(faults, 7);
        let mut bytes = vec![0u8; 100_000];
        a.corrupt(&mut bytes);
        let flipped = bytes.iter().filter(|&&b| b != 0).count() as u64;
        assert_eq!(flipped, a.done.bytes_corrupted);
        assert!((800..1200).contains(&flipped), "{flipped}");
        assert!(
            bytes.iter().all(|b| b.count_ones() <= 1),
            "one bit per byte"
        );
        let drops = (0..10_000).filter(|_| a.drop_frame()).count();
        assert!((800..1200).contains(&drops), "{drops}");
        assert_eq!(a.delay(), Duration::from_millis(3));

        let mut b = Injector::new(faults, 7);
        let mut again = vec![0u8; 100_000];
        b.corrupt(&mut again);
        assert_eq!(bytes, again, "same seed, same faults");
    }

    #[test]
    fn none_touches_nothing_and_bad_rates_are_named() {
        let mut i = Injector::new(Faults::NONE, 1);
        let mut bytes = [0xAAu8; 64];
        i.corrupt(&mut bytes);
        assert_eq!(bytes, [0xAA; 64]);
        assert!(!i.drop_frame());
        assert_eq!(i.done, Injected::default());
        let bad = Faults {
            drop_frame_rate: 1.5,
            ..Faults::NONE
        };
        assert!(bad.validate().unwrap_err().contains("drop_frame_rate"));
    }
}
