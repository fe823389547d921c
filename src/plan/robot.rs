//! The robot a run drives: parsed once, connected once per episode.

use std::{str::FromStr, sync::Arc};

use serde::Deserialize;

use super::RunPlan;
#[cfg(unix)]
use crate::robot::serial::{
    host_limits, serial_pair, LinkMonitor, LinkRecorder, SerialConfig, SerialError,
};
use crate::{
    camera::Cameras,
    pipeline::PipelineError,
    record::RecordSender,
    robot::{sim::sim_pair, Arm},
    rt::Clock,
    tasks::{Task, Watch, WatchedArm},
};

/// Which robot: `sim` (the built-in simulated arm) or `serial:PATH[?key=value&…]` (an arm
/// controller on a serial line, see [`SerialConfig::from_spec`]).
#[derive(Debug, Clone, PartialEq)]
pub enum RobotSpec {
    /// The built-in simulated 7-DoF arm and its cameras.
    Sim,
    /// A controller speaking the firmware-bridge protocol; without real cameras configured,
    /// images come from a simulator twin rendered at the measured joints.
    #[cfg(unix)]
    Serial(Box<SerialConfig>),
}

impl FromStr for RobotSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "sim" {
            return Ok(Self::Sim);
        }
        match s.strip_prefix("serial:") {
            #[cfg(unix)]
            Some(spec) => SerialConfig::from_spec(spec)
                .map(|c| Self::Serial(Box::new(c)))
                .map_err(|e| e.to_string()),
            #[cfg(not(unix))]
            Some(_) => Err("--robot serial:PATH needs a Unix host".into()),
            None => Err(format!(
                "robot {s:?}: expected `sim` or `serial:/dev/PATH[?baud=N&...]`"
            )),
        }
    }
}

impl<'de> Deserialize<'de> for RobotSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl RobotSpec {
    /// Whether the robot can follow virtual time (`--fast`): only the simulator can.
    pub fn follows_virtual_time(&self) -> bool {
        matches!(self, Self::Sim)
    }

    /// `the simulated arm` / `the controller at /dev/ttyACM0 (1000000 baud)`.
    pub fn describe(&self) -> String {
        match self {
            Self::Sim => "the simulated arm".into(),
            #[cfg(unix)]
            Self::Serial(c) => format!("the controller at {} ({} baud)", c.path.display(), c.baud),
        }
    }

    /// How the robot I/O thread is scheduled: a real controller keeps real time (its
    /// setpoints and the link's heartbeats must not wait behind inference).
    pub fn io_role(&self) -> crate::rt::ThreadRole {
        match self {
            Self::Sim => crate::rt::ThreadRole::Worker,
            #[cfg(unix)]
            Self::Serial(_) => crate::rt::ThreadRole::Io,
        }
    }

    /// Where the images come from, when that is not obvious from the robot.
    pub fn camera_note(&self) -> Option<&'static str> {
        match self {
            Self::Sim => None,
            #[cfg(unix)]
            Self::Serial(_) => Some("stand-in: the simulator rendered at the measured joints"),
        }
    }
}

/// One episode's robot, connected.
pub struct Connected {
    /// The arm side (robot I/O thread).
    pub arm: Box<dyn Arm>,
    /// The cameras (observation thread).
    pub cameras: Box<dyn Cameras>,
    /// The task's success watch, when the instruction is one of the simulator's tasks.
    pub task: Option<(Task, Watch)>,
    /// The serial link's counters and status.
    #[cfg(unix)]
    pub link: Option<LinkMonitor>,
}

impl RunPlan {
    /// Connects the robot for episode `episode`: a simulator scene reset with the episode's
    /// seed, or the serial controller (a fresh handshake) with its twin, and the cameras
    /// (`cameras`, the run's real ones, when it has them). `clock` and `recorder` time-stamp
    /// and record link events. `None`: Ctrl-C came while connecting.
    pub fn connect(
        &self,
        episode: u32,
        clock: &Arc<dyn Clock>,
        recorder: Option<&RecordSender>,
        cameras: Option<&crate::camera::SharedRig>,
    ) -> Result<Option<Connected>, crate::Error> {
        let connected = self.connect_robot(episode, clock, recorder)?;
        // Real cameras replace the robot's own; the rig lives across episodes.
        Ok(connected.map(|mut c| {
            if let Some(rig) = cameras {
                c.cameras = Box::new(rig.clone());
            }
            c
        }))
    }

    fn connect_robot(
        &self,
        episode: u32,
        clock: &Arc<dyn Clock>,
        recorder: Option<&RecordSender>,
    ) -> Result<Option<Connected>, crate::Error> {
        let seed = self.seed.wrapping_add(u64::from(episode));
        match &self.robot {
            RobotSpec::Sim => {
                let _ = (clock, recorder);
                let (io, cameras) = sim_pair(self.sim.clone(), seed)
                    .map_err(|e| PipelineError::Config(e.to_string()))?;
                // An instruction that is one of the sim's tasks gets its success test run.
                let (arm, task): (Box<dyn Arm>, _) = match Task::parse(&self.instruction).ok() {
                    Some(t) => {
                        let (arm, watch) = WatchedArm::new(io, t)?;
                        (Box::new(arm), Some((t, watch)))
                    }
                    None => (Box::new(io), None),
                };
                Ok(Some(Connected {
                    arm,
                    cameras: Box::new(cameras),
                    task,
                    #[cfg(unix)]
                    link: None,
                }))
            }
            #[cfg(unix)]
            RobotSpec::Serial(config) => {
                let link_recorder = recorder.map(|sender| LinkRecorder {
                    sender: sender.clone(),
                    clock: clock.clone(),
                });
                let mut config = (**config).clone();
                config
                    .limits
                    .get_or_insert_with(|| host_limits(&self.spec.safety, self.rate_hz));
                // A controller that does not answer, or cannot be used, is a robot fault (exit
                // 6), at start-up as mid-run; a setting that cannot work is bad input (exit 2).
                let (arm, cameras) =
                    match serial_pair(config, self.sim.clone(), seed, link_recorder) {
                        Ok(pair) => pair,
                        // Stopped before anything was enabled: the run ends as a stopped one.
                        Err(SerialError::Interrupted { .. }) => return Ok(None),
                        Err(e) if e.is_robot_side() => {
                            return Err(PipelineError::Robot(crate::robot::RobotError(
                                e.to_string(),
                            ))
                            .into())
                        }
                        Err(e) => return Err(PipelineError::Config(e.to_string()).into()),
                    };
                let link = arm.monitor();
                Ok(Some(Connected {
                    arm: Box::new(arm),
                    cameras: Box::new(cameras),
                    task: None,
                    link: Some(link),
                }))
            }
        }
    }
}
