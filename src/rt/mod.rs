//! Real-time building blocks every stage uses: the injected clock, allocation-free duration
//! histograms, and thread placement (cores and scheduling class per thread role).
//!
//! A leaf module: it depends on nothing else in the crate, so the robot drivers and the
//! pipeline share it without reaching into each other.

pub mod clock;
pub mod stats;
pub mod threads;

pub use clock::{
    duration_from_millis, duration_from_secs, period_of_rate, Clock, ManualClock, RealClock,
};
pub use stats::DurationHistogram;
pub use threads::{CorePlan, RtStatus, ThreadRole};
