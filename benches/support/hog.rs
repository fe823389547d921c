//! A CPU hog for the real-time benchmarks: busy threads until dropped.

use std::sync::{
    atomic::{AtomicBool, Ordering},
    Arc,
};

use mowam::rt::{threads, CorePlan, ThreadRole};

/// Busy threads (SCHED_OTHER) until dropped.
pub struct Hog(Arc<AtomicBool>, Vec<std::thread::JoinHandle<()>>);

impl Hog {
    /// One busy thread per non-control core of `plan`, pinned there (`Some`), or one per core
    /// of the machine, left for the OS to spread (`None`).
    pub fn start(pinned: Option<&CorePlan>) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let count = pinned.map_or_else(
            || std::thread::available_parallelism().map_or(1, |n| n.get()),
            |p| p.others.len(),
        );
        let threads = (0..count)
            .map(|_| {
                let stop = stop.clone();
                let work = move || {
                    let mut x = 1u64;
                    while !stop.load(Ordering::Relaxed) {
                        x = std::hint::black_box(x.wrapping_mul(6364136223846793005) ^ 7);
                    }
                };
                match pinned {
                    Some(plan) => threads::spawn("bench-hog", ThreadRole::Worker, plan, work),
                    None => std::thread::Builder::new()
                        .name("bench-hog".into())
                        .spawn(work),
                }
                .expect("hog thread")
            })
            .collect();
        Self(stop, threads)
    }
}

impl Drop for Hog {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
        for t in self.1.drain(..) {
            let _ = t.join();
        }
    }
}
