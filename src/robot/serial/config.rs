//! [`SerialConfig`]: the device, its baud rate and the link's timing, from code or from a
//! `--robot serial:PATH?key=value&...` spec.

use std::{path::PathBuf, time::Duration};

use firmware_bridge::Limits;

use super::SerialError;

/// Baud rate used when none is given. A pseudo-terminal ignores it; CDC-ACM devices mostly do
/// too; a UART behind a USB-serial adapter needs the firmware's rate.
pub const DEFAULT_BAUD: u32 = 115_200;

/// How to reach the controller and how patient to be with it.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialConfig {
    /// The device (a udev symlink such as `/dev/mowam-arm` survives replugging).
    pub path: PathBuf,
    /// Line rate.
    pub baud: u32,
    /// No state feedback for this long (or our heartbeats not echoed for this long) and the
    /// link is declared lost.
    pub link_timeout: Duration,
    /// A link down (or never up) for this long fails for good.
    pub give_up_after: Duration,
    /// How often a heartbeat feeds the controller's watchdog, whatever the pipeline does.
    pub heartbeat_period: Duration,
    /// How long each handshake step waits for its answer before resending.
    pub handshake_timeout: Duration,
    /// Pause between attempts to reopen the device.
    pub retry_interval: Duration,
    /// Longest a write may block (a device that stops draining).
    pub write_timeout: Duration,
    /// Setpoints target the controller's time now + one control period + this, so that they
    /// arrive before they are due.
    pub lead: Duration,
    /// The lead grows (by half a control period per `Late` nak) up to this when setpoints
    /// arrive late, e.g. on a slow or delayed line.
    pub max_lead: Duration,
    /// Limits sent with ConfigureLimits at every handshake (they must be within the firmware's
    /// hard limits); `None` keeps the firmware's.
    pub limits: Option<Limits>,
    /// The controller must report this many joints; `None` accepts any.
    pub expected_joints: Option<u8>,
    /// How many times a latched controller fault may be cleared automatically (a fresh
    /// Hello) in one run. 0, the default: a fault stops the run, the arm held, for a person.
    pub recover_faults: u32,
    /// State feedback that cannot be used (non-finite values, a joint count other than the
    /// handshake's) for this long stops the run; until then the host commands Hold.
    pub bad_feedback_timeout: Duration,
}

impl SerialConfig {
    /// Defaults for `path`: 115200 baud, 200 ms link timeout, give up after 2 s, heartbeats
    /// every 25 ms, 10 ms lead.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            baud: DEFAULT_BAUD,
            link_timeout: Duration::from_millis(200),
            give_up_after: Duration::from_secs(2),
            heartbeat_period: Duration::from_millis(25),
            handshake_timeout: Duration::from_millis(250),
            retry_interval: Duration::from_millis(50),
            write_timeout: Duration::from_millis(20),
            lead: Duration::from_millis(10),
            max_lead: Duration::from_millis(250),
            limits: None,
            expected_joints: None,
            recover_faults: 0,
            bad_feedback_timeout: Duration::from_millis(200),
        }
    }

    /// Parses `PATH[?key=value&...]`, the part after `serial:` in `--robot serial:...`.
    ///
    /// Keys: `baud`, `timeout_ms` (link timeout), `give_up_ms`, `heartbeat_ms`, `lead_ms`,
    /// `recover_faults` (automatic fault recoveries allowed, default 0), `bad_feedback_ms`.
    /// Example: `/dev/ttyUSB0?baud=1000000&give_up_ms=5000`.
    pub fn from_spec(spec: &str) -> Result<Self, SerialError> {
        let fail = |message: String| SerialError::Spec {
            spec: spec.to_string(),
            message,
        };
        let (path, query) = spec.split_once('?').unwrap_or((spec, ""));
        if path.is_empty() {
            return Err(fail(
                "no device path; expected PATH[?baud=N&timeout_ms=N&give_up_ms=N&heartbeat_ms=N&lead_ms=N]".into(),
            ));
        }
        let mut config = Self::new(path);
        for pair in query.split('&').filter(|p| !p.is_empty()) {
            let (key, value) = pair
                .split_once('=')
                .ok_or_else(|| fail(format!("{pair:?} is not key=value")))?;
            let number: u64 = value
                .parse()
                .map_err(|_| fail(format!("{key}={value:?} is not a whole number")))?;
            let ms = Duration::from_millis(number);
            match key {
                "baud" => {
                    config.baud = u32::try_from(number)
                        .map_err(|_| fail(format!("baud={number} is too large")))?
                }
                "timeout_ms" => config.link_timeout = ms,
                "give_up_ms" => config.give_up_after = ms,
                "heartbeat_ms" => config.heartbeat_period = ms,
                "lead_ms" => config.lead = ms,
                "recover_faults" => {
                    config.recover_faults = u32::try_from(number)
                        .map_err(|_| fail(format!("recover_faults={number} is too large")))?
                }
                "bad_feedback_ms" => config.bad_feedback_timeout = ms,
                _ => {
                    return Err(fail(format!(
                        "unknown key {key:?}; known: baud, timeout_ms, give_up_ms, heartbeat_ms, lead_ms, recover_faults, bad_feedback_ms"
                    )))
                }
            }
        }
        config.validate()?;
        Ok(config)
    }

    /// Checks the settings can work together; the error names the setting.
    pub fn validate(&self) -> Result<(), SerialError> {
        let bad = |field, message: String| Err(SerialError::Config { field, message });
        if self.baud == 0 {
            return bad("baud", "must be positive".into());
        }
        for (field, d) in [
            ("link_timeout", self.link_timeout),
            ("heartbeat_period", self.heartbeat_period),
            ("handshake_timeout", self.handshake_timeout),
            ("retry_interval", self.retry_interval),
            ("write_timeout", self.write_timeout),
            ("bad_feedback_timeout", self.bad_feedback_timeout),
        ] {
            if d.is_zero() {
                return bad(field, "must be positive".into());
            }
        }
        if self.heartbeat_period * 2 > self.link_timeout {
            return bad(
                "heartbeat_period",
                format!(
                    "{} ms is more than half the link timeout ({} ms): one lost heartbeat would look like a lost link",
                    self.heartbeat_period.as_millis(),
                    self.link_timeout.as_millis()
                ),
            );
        }
        if self.give_up_after < self.link_timeout {
            return bad(
                "give_up_after",
                format!(
                    "{} ms is shorter than the link timeout ({} ms)",
                    self.give_up_after.as_millis(),
                    self.link_timeout.as_millis()
                ),
            );
        }
        if self.lead > Duration::from_secs(1) {
            return bad(
                "lead (lead_ms)",
                format!(
                    "{} ms is more than a second: setpoints would be due that far ahead of the arm; give 0 to 1000",
                    self.lead.as_millis()
                ),
            );
        }
        if self.max_lead < self.lead {
            return bad("max_lead", "must not be below lead".into());
        }
        if let Some(l) = &self.limits {
            if let Err(e) = l.validate() {
                return bad("limits", e.to_string());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_with_options_parses() {
        let c = SerialConfig::from_spec("/dev/ttyUSB0?baud=1000000&give_up_ms=5000&lead_ms=20")
            .unwrap();
        assert_eq!(c.path, PathBuf::from("/dev/ttyUSB0"));
        assert_eq!(c.baud, 1_000_000);
        assert_eq!(c.give_up_after, Duration::from_secs(5));
        assert_eq!(c.lead, Duration::from_millis(20));
        let plain = SerialConfig::from_spec("/dev/ttyACM0").unwrap();
        assert_eq!(plain.baud, DEFAULT_BAUD);
    }

    #[test]
    fn bad_specs_say_what_is_wrong() {
        for (spec, needle) in [
            ("", "no device path"),
            ("/dev/x?baud", "key=value"),
            ("/dev/x?baud=fast", "whole number"),
            ("/dev/x?speed=9600", "unknown key"),
            ("/dev/x?baud=0", "baud"),
            (
                "/dev/x?timeout_ms=100&heartbeat_ms=80",
                "half the link timeout",
            ),
            ("/dev/x?give_up_ms=50", "shorter than the link timeout"),
            ("/dev/x?lead_ms=18446744073709551615", "lead_ms"),
        ] {
            let e = SerialConfig::from_spec(spec).unwrap_err().to_string();
            assert!(e.contains(needle), "{spec}: {e}");
        }
    }
}
