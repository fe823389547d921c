//! The control thread's side of recording must not allocate: checked with a counting allocator.
//!
//! The count is per thread, so the writer thread's own allocations do not show up.

use std::{
    alloc::{GlobalAlloc, Layout, System},
    cell::Cell,
    time::Duration,
};

use mowam::record::{ActionSource, LinkEvent, Record, RecordOptions, Recorder, SafetyKind};

struct CountingAlloc;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards every call to the system allocator unchanged; the counter is a const-init
// thread-local Cell, which needs no allocation and no destructor.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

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
