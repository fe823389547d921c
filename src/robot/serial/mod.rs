//! The arm's low-level controller on a serial line, speaking the `firmware-bridge` protocol
//! (`docs/firmware-protocol.md`).
//!
//! ```text
//!  robot I/O thread                         mowam-serial thread (one per link)
//!  SerialArm::apply(action)                 read ─► Decoder<ControllerMessage> ─► latest-state slot
//!    FK(measured q) + delta ─► IK ─► q*       │        (ArrayQueue, lock-free)      │
//!    JointSetpoint{seq, t_ctrl + T + lead}    ├► counters (sent/received/rejected, naks, RTT)
//!        │                                    ├► supervision: no feedback for link_timeout
//!        ▼                                    │  → Lost → reopen the device, Hello, Enable
//!  writer (Mutex, taken per frame) ◄──────────┴─ heartbeats every heartbeat_period
//!        │                                       give_up_after down → Failed: apply errors
//!  ──────┴──── /dev/ttyUSB0, /dev/ttyACM0, a pty ────► controller (firmware_bridge::Controller)
//! ```
//!
//! While the link is down the arm drops the pipeline's commands (counted), so nothing reaches
//! the controller and its watchdog holds the arm; when the device answers again the link runs
//! a fresh handshake (the controller's rule: recovery needs a new Hello) and motion resumes
//! from the measured joints. A link that stays down for `give_up_after` fails, and the next
//! [`Arm::apply`](super::Arm::apply) returns an error naming why, which stops the run.
//!
//! [`TwinCameras`] render the simulator at the measured joints: the stand-in a run uses when
//! no real cameras are configured (`[cameras.<view>]`, see `crate::camera`).

#![warn(missing_docs)]

mod arm;
mod config;
mod counters;
mod latency;
mod link;
mod supervisor;

pub use arm::{host_limits, serial_pair, SerialArm, TwinCameras};
pub use config::{SerialConfig, DEFAULT_BAUD};
pub use counters::{LinkStats, RejectCounts, RoundTrip};
pub use latency::{
    latency_timer_warning, parse_latency_timer, read_latency_timer, tty_name, LATENCY_TIMER_WARN_MS,
};
pub use link::{
    ControllerLimits, LinkFeedback, LinkMonitor, LinkRecorder, LinkStatus, SendError, SerialLink,
};

/// Why the serial link could not be set up or went away for good.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SerialError {
    /// The `--robot serial:...` text could not be read.
    #[error("serial robot spec {spec:?}: {message}")]
    Spec {
        /// The text given.
        spec: String,
        /// What is wrong with it, and the expected form.
        message: String,
    },
    /// A setting that cannot work.
    #[error("serial link setting {field}: {message}")]
    Config {
        /// The setting.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// No controller came up on the device within the time allowed.
    #[error(
        "no controller answered on serial port {path}: {reason} (gave up after {waited_ms} ms)"
    )]
    NotConnected {
        /// The device.
        path: String,
        /// The last thing that went wrong (open error, handshake timeout...).
        reason: String,
        /// How long it kept trying.
        waited_ms: u64,
    },
    /// The controller answered but cannot be used (wrong joint count, refused limits).
    #[error("controller on {path} cannot be used: {reason}")]
    Incompatible {
        /// The device.
        path: String,
        /// Why.
        reason: String,
    },
    /// The simulator used for kinematics and the camera stand-in could not be built.
    #[error("simulator twin: {0}")]
    Sim(crate::sim::SimError),
    /// The link thread could not be started.
    #[error("cannot start the serial link thread: {0}")]
    Thread(std::io::Error),
    /// Ctrl-C (or SIGTERM) came while the host was still connecting; nothing was enabled.
    #[error("stopped by interrupt while connecting to the controller on {path}")]
    Interrupted {
        /// The device.
        path: String,
    },
}

impl SerialError {
    /// Whether the controller (or the line to it) is at fault, rather than the request: no
    /// controller answered, or the one that did cannot be used. A run maps these to the
    /// robot-fault exit code (6), the others to bad input (2).
    pub fn is_robot_side(&self) -> bool {
        matches!(self, Self::NotConnected { .. } | Self::Incompatible { .. })
    }
}
