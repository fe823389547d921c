//! The control thread's side of recording must not allocate: checked with a counting allocator.
//!
//! The count is per thread, so the writer thread's own allocations do not show up.

use std::time::Duration;

use mowam::record::{ActionSource, LinkEvent, Record, RecordOptions, Recorder, SafetyKind};

#[path = "support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::allocations;

/// One control step's worth of hot-path records; returns how many were accepted.
fn control_step(sender: &mowam::record::RecordSender, step: u64) -> u64 {
    let source = ActionSource::Chunk {
        chunk_id: step / 10,
        index: (step % 10) as u32,
    };
    let records = [
        Record::action(step, step * 50_000_000, &[0.25; 7], source),
        Ok(Record::Safety {
            step,
            time_ns: step * 50_000_000,
            kind: SafetyKind::DeltaClipped,
            detail: [0.1, 0.05, 0.0, 0.0],
        }),
        Ok(Record::Link {
            time_ns: step * 50_000_000,
            kind: LinkEvent::FrameRejected,
            counter: step,
        }),
    ];
    let mut accepted = 0;
    for record in records.into_iter().flatten() {
        // A record handed back (channel full) is dropped here, on this thread.
        if sender.try_record(record).is_ok() {
            accepted += 1;
        }
    }
    accepted
}

#[test]
fn sending_hot_path_records_never_allocates_even_when_the_channel_is_full() {
    let dir = tempfile::tempdir().unwrap();
    for capacity in [4096, 2] {
        let path = dir.path().join(format!("hot-{capacity}.mcap"));
        let options = RecordOptions {
            channel_capacity: capacity,
            flush_interval: Duration::from_millis(50),
            ..RecordOptions::default()
        };
        let recorder = Recorder::create(&path, options).unwrap();
        let sender = recorder.sender();
        // Warm up (first use of thread-locals inside std and crossbeam).
        control_step(&sender, 0);

        let before = allocations();
        let mut accepted = 0;
        for step in 1..=3_000 {
            accepted += control_step(&sender, step);
        }
        let during = allocations() - before;
        assert_eq!(
            during, 0,
            "capacity {capacity}: {during} allocations on the control thread"
        );

        let stats = recorder.finish().unwrap();
        if capacity == 2 {
            assert!(stats.dropped > 0, "the tiny channel overflowed");
        }
        let written: u64 = stats.messages_per_topic.values().sum();
        assert!(written >= accepted, "every accepted record was written");
    }
}
