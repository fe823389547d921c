//! The profiler: where stage timings go, from `tracing` spans and from the control thread.
//!
//! Spans (worker, observation and robot threads) arrive through [`ProfileLayer`]; the control
//! thread, which must not allocate or lock, calls [`record`], which only pushes a fixed-size
//! [`Sample`] onto a preallocated lock-free queue. Both end up in one sample list, drained
//! whenever a span closes or a report is taken.

use std::{
    cell::Cell,
    collections::BTreeMap,
    sync::{
        atomic::{AtomicU32, AtomicU64, Ordering},
        Arc, Mutex, OnceLock,
    },
    time::Instant,
};

use crossbeam_queue::ArrayQueue;
use tracing::{span, Subscriber};
use tracing_subscriber::{layer::Context, registry::LookupSpan, Layer};

use super::{Stage, TARGET};

/// Samples kept before further ones are counted as dropped (about 64 MB).
pub const MAX_SAMPLES: usize = 2_000_000;
/// Control-thread samples that can wait for a drain.
const QUEUE_CAPACITY: usize = 1 << 16;

/// One finished stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Which stage.
    pub stage: Stage,
    /// Profiler thread number (see [`Profiler::thread_names`]).
    pub thread: u32,
    /// Start, nanoseconds since the profiler was created.
    pub start_ns: u64,
    /// Duration in nanoseconds.
    pub dur_ns: u64,
}

struct Inner {
    epoch: Instant,
    queue: ArrayQueue<Sample>,
    samples: Mutex<Vec<Sample>>,
    threads: Mutex<BTreeMap<u32, String>>,
    dropped: AtomicU64,
}

/// Collects stage samples. Cheap to clone (one shared store).
#[derive(Clone)]
pub struct Profiler(Arc<Inner>);

impl Default for Profiler {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Debug for Profiler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Profiler").finish_non_exhaustive()
    }
}

static NEXT_THREAD: AtomicU32 = AtomicU32::new(1);
thread_local! {
    static THREAD: Cell<u32> = const { Cell::new(0) };
}

/// This thread's profiler number, assigned on first use (no allocation).
fn thread_number() -> u32 {
    THREAD.with(|t| {
        if t.get() == 0 {
            t.set(NEXT_THREAD.fetch_add(1, Ordering::Relaxed));
        }
        t.get()
    })
}

impl Profiler {
    /// An empty profiler; its clock starts now.
    pub fn new() -> Self {
        Self(Arc::new(Inner {
            epoch: Instant::now(),
            queue: ArrayQueue::new(QUEUE_CAPACITY),
            samples: Mutex::new(Vec::new()),
            threads: Mutex::new(BTreeMap::new()),
            dropped: AtomicU64::new(0),
        }))
    }

    /// The instant sample times count from.
    pub fn epoch(&self) -> Instant {
        self.0.epoch
    }

    fn sample(&self, stage: Stage, start: Instant, end: Instant) -> Sample {
        Sample {
            stage,
            thread: thread_number(),
            start_ns: start.saturating_duration_since(self.0.epoch).as_nanos() as u64,
            dur_ns: end.saturating_duration_since(start).as_nanos() as u64,
        }
    }

    /// Records a stage that ran from `start` to `end` on this thread. Lock-free and
    /// allocation-free: safe on the control thread.
    pub fn record(&self, stage: Stage, start: Instant, end: Instant) {
        if self.0.queue.push(self.sample(stage, start, end)).is_err() {
            self.0.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Names the calling thread in traces (allocates: call it before the hot loop).
    pub fn register_current_thread(&self) {
        let n = thread_number();
        if let Ok(mut t) = self.0.threads.lock() {
            // Called on every span close: name the thread once, allocate nothing after.
            t.entry(n).or_insert_with(|| {
                std::thread::current()
                    .name()
                    .map_or_else(|| format!("thread {n}"), str::to_string)
            });
        }
    }

    fn collect(&self, sample: Option<Sample>) {
        let Ok(mut samples) = self.0.samples.lock() else {
            return;
        };
        let mut keep = |s: Sample| {
            if samples.len() < MAX_SAMPLES {
                samples.push(s);
            } else {
                self.0.dropped.fetch_add(1, Ordering::Relaxed);
            }
        };
        while let Some(s) = self.0.queue.pop() {
            keep(s);
        }
        if let Some(s) = sample {
            keep(s);
        }
    }

    /// Every sample so far, oldest first by start.
    pub fn samples(&self) -> Vec<Sample> {
        self.collect(None);
        let mut out = self.0.samples.lock().map(|s| s.clone()).unwrap_or_default();
        out.sort_by_key(|s| s.start_ns);
        out
    }

    /// The samples so far, removing them (for per-configuration measurements).
    pub fn take(&self) -> Vec<Sample> {
        self.collect(None);
        let mut out = self
            .0
            .samples
            .lock()
            .map(|mut s| std::mem::take(&mut *s))
            .unwrap_or_default();
        out.sort_by_key(|s| s.start_ns);
        out
    }

    /// Samples lost because a queue or the store was full.
    pub fn dropped(&self) -> u64 {
        self.0.dropped.load(Ordering::Relaxed)
    }

    /// (thread number, name) of every thread that recorded through a span or registered.
    pub fn thread_names(&self) -> Vec<(u32, String)> {
        self.0
            .threads
            .lock()
            .map(|t| t.iter().map(|(n, s)| (*n, s.clone())).collect())
            .unwrap_or_default()
    }

    /// A `tracing` layer feeding this profiler from stage spans (target [`TARGET`]).
    pub fn layer<S>(&self) -> impl Layer<S> + Send + Sync + 'static
    where
        S: Subscriber + for<'a> LookupSpan<'a>,
    {
        ProfileLayer {
            profiler: self.clone(),
        }
        .with_filter(tracing_subscriber::filter::filter_fn(|m| {
            m.target() == TARGET
        }))
    }
}

static GLOBAL: OnceLock<Profiler> = OnceLock::new();

/// Makes `profiler` the process's profiler for [`record`]; false if one was installed before.
pub fn install_global(profiler: Profiler) -> bool {
    GLOBAL.set(profiler).is_ok()
}

/// The process's profiler, if one was installed.
pub fn global() -> Option<&'static Profiler> {
    GLOBAL.get()
}

/// Records a stage on the process's profiler, if any. Lock- and allocation-free.
pub fn record(stage: Stage, start: Instant, end: Instant) {
    if let Some(p) = GLOBAL.get() {
        p.record(stage, start, end);
    }
}

/// Feeds stage spans into a [`Profiler`].
struct ProfileLayer {
    profiler: Profiler,
}

struct Started(Instant);

impl<S> Layer<S> for ProfileLayer
where
    S: Subscriber + for<'a> LookupSpan<'a>,
{
    fn on_new_span(&self, _attrs: &span::Attributes<'_>, id: &span::Id, ctx: Context<'_, S>) {
        if let Some(span) = ctx.span(id) {
            span.extensions_mut().insert(Started(Instant::now()));
        }
    }

    fn on_close(&self, id: span::Id, ctx: Context<'_, S>) {
        let end = Instant::now();
        let Some(span) = ctx.span(&id) else {
            return;
        };
        let Some(stage) = Stage::from_name(span.name()) else {
            return;
        };
        let Some(start) = span.extensions().get::<Started>().map(|s| s.0) else {
            return;
        };
        let sample = self.profiler.sample(stage, start, end);
        self.profiler.register_current_thread();
        self.profiler.collect(Some(sample));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;
    use tracing_subscriber::layer::SubscriberExt;

    #[test]
    fn spans_and_direct_records_land_in_one_store() {
        let p = Profiler::new();
        let subscriber = tracing_subscriber::registry().with(p.layer());
        tracing::subscriber::with_default(subscriber, || {
            let _s = crate::stage_span!("encoder").entered();
            std::thread::sleep(Duration::from_millis(2));
        });
        let t0 = Instant::now();
        p.record(Stage::Safety, t0, t0 + Duration::from_micros(5));
        let s = p.samples();
        assert_eq!(s.len(), 2);
        let enc = s.iter().find(|s| s.stage == Stage::Encoder).unwrap();
        assert!(enc.dur_ns >= 2_000_000, "{enc:?}");
        let saf = s.iter().find(|s| s.stage == Stage::Safety).unwrap();
        assert_eq!(saf.dur_ns, 5_000);
        assert_eq!(p.take().len(), 2);
        assert!(p.samples().is_empty());
    }

    #[test]
    fn spans_of_other_targets_and_names_are_ignored() {
        let p = Profiler::new();
        let subscriber = tracing_subscriber::registry().with(p.layer());
        tracing::subscriber::with_default(subscriber, || {
            let _a = tracing::info_span!("encoder").entered(); // not the stage target
            let _b = crate::stage_span!("not_a_stage").entered();
        });
        assert!(p.samples().is_empty());
    }
}
