//! The sending side, safe to call from the real-time control thread.

use std::sync::{
    atomic::{AtomicU64, Ordering},
    Arc,
};

use crossbeam_channel::{Sender, TrySendError};

use super::{Images, Record};

/// A cloneable handle that hands records to the recorder's writer thread.
///
/// [`try_record`](Self::try_record) never blocks, locks or allocates: the channel is a bounded
/// array allocated up front, and the writer thread polls it instead of sleeping on it, so a send
/// never has to take the channel's waker lock to wake a sleeping receiver.
#[derive(Debug, Clone)]
pub struct RecordSender {
    tx: Sender<Record>,
    shared: Arc<Shared>,
}

#[derive(Debug)]
struct Shared {
    dropped: AtomicU64,
    observations: AtomicU64,
    image_every: u32,
}

impl RecordSender {
    pub(crate) fn new(tx: Sender<Record>, image_every: u32) -> Self {
        Self {
            tx,
            shared: Arc::new(Shared {
                dropped: AtomicU64::new(0),
                observations: AtomicU64::new(0),
                image_every,
            }),
        }
    }

    /// Queues a record for writing; never blocks.
    ///
    /// When the channel is full, or the writer has stopped, the record is counted as dropped and
    /// handed back. Dropping the returned value is real-time safe for the fixed-size variants
    /// ([`Record::is_fixed_size`]).
    #[allow(
        clippy::result_large_err,
        reason = "handing the record back is the point (as crossbeam's TrySendError::Full does)"
    )]
    pub fn try_record(&self, record: Record) -> Result<(), Record> {
        match self.tx.try_send(record) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(r) | TrySendError::Disconnected(r)) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                Err(r)
            }
        }
    }

    /// Queues an observation, asking `images` for its images only when this observation is due
    /// to have them recorded (every `image_every`th observation through any clone of this
    /// sender, the first included), so the caller copies images only when they are kept.
    #[allow(clippy::result_large_err, reason = "as try_record")]
    pub fn record_observation(
        &self,
        step: u64,
        time_ns: u64,
        state: &[f32],
        frames: Vec<(u64, u64)>,
        keypoints: Vec<(String, [f32; 6])>,
        images: impl FnOnce() -> Option<Images>,
    ) -> Result<(), Record> {
        let n = self.shared.observations.fetch_add(1, Ordering::Relaxed);
        let every = u64::from(self.shared.image_every);
        let images = if every != 0 && n.is_multiple_of(every) {
            images()
        } else {
            None
        };
        self.try_record(Record::Observation {
            step,
            time_ns,
            state: state.to_vec(),
            frames,
            images,
            keypoints,
        })
    }

    /// Marks the start of episode `index` (scene seed `seed`): its records' times, which
    /// start at 0 again, are written after the previous episode's. Send it before the
    /// episode's first record.
    #[allow(clippy::result_large_err, reason = "as try_record")]
    pub fn begin_episode(&self, index: u32, seed: u64) -> Result<(), Record> {
        self.try_record(Record::Episode { index, seed })
    }

    /// Records dropped so far because the channel was full or the writer had stopped.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Records waiting in the channel now.
    pub fn queued(&self) -> usize {
        self.tx.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::ActionSource;

    #[test]
    fn full_channel_counts_drops_and_hands_the_record_back() {
        let (tx, rx) = crossbeam_channel::bounded(2);
        let s = RecordSender::new(tx, 0);
        let rec = |step| Record::action(step, step, &[0.5], ActionSource::Hold).unwrap();
        assert!(s.try_record(rec(0)).is_ok());
        assert!(s.clone().try_record(rec(1)).is_ok());
        assert_eq!(s.try_record(rec(2)), Err(rec(2)));
        assert_eq!(s.dropped(), 1);
        drop(rx);
        assert!(s.try_record(rec(3)).is_err());
        assert_eq!(s.dropped(), 2);
    }

    #[test]
    fn images_are_taken_every_nth_observation_across_clones() {
        let (tx, rx) = crossbeam_channel::bounded(64);
        let s = RecordSender::new(tx, 3);
        let clones = [s.clone(), s.clone()];
        let mut asked = Vec::new();
        for step in 0..7u64 {
            clones[step as usize % 2]
                .record_observation(step, step, &[1.0], vec![], vec![], || {
                    asked.push(step);
                    Some(Images {
                        views: vec!["front".into()],
                        height: 1,
                        width: 1,
                        data: vec![0, 0, 0],
                    })
                })
                .unwrap();
        }
        assert_eq!(asked, [0, 3, 6]);
        let with_images = rx
            .try_iter()
            .filter(|r| {
                matches!(
                    r,
                    Record::Observation {
                        images: Some(_),
                        ..
                    }
                )
            })
            .count();
        assert_eq!(with_images, 3);
    }

    #[test]
    fn image_every_zero_never_asks() {
        let (tx, _rx) = crossbeam_channel::bounded(8);
        let s = RecordSender::new(tx, 0);
        for step in 0..4 {
            s.record_observation(step, 0, &[], vec![], vec![], || panic!("asked for images"))
                .unwrap();
        }
    }
}
