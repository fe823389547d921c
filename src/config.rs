//! The TOML config file (`--config FILE`). Command-line flags override it.
//!
//! ```toml
//! [runtime]            # how graphs run
//! provider = "tensorrt"
//! fallback = "cpu"     # omit to make an unavailable provider an error
//! intra_threads = 4
//!
//! [model]
//! dir = "/opt/mowam/models/pick-banana"
//! candidates = 8
//! instruction = "pick up the banana"
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::{
    engine::EngineConfig,
    pipeline::{PipelineConfig, SafetyConfig},
};

/// The whole config file.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// ONNX Runtime and execution provider settings.
    #[serde(default)]
    pub runtime: EngineConfig,
    /// Which bundle to run and how.
    #[serde(default)]
    pub model: ModelConfig,
    /// The robot to drive.
    #[serde(default)]
    pub robot: RobotConfig,
    /// The robot's limits, enforced on every action.
    #[serde(default)]
    pub safety: SafetyConfig,
    /// Chunk transitions and scheduling.
    #[serde(default)]
    pub pipeline: PipelineConfig,
    /// `--record` defaults.
    #[serde(default)]
    pub record: RecordConfig,
    /// `[cameras]`: the simulator's camera placement and fields of view (plain keys), the
    /// sync and stall settings, and one `[cameras.<view>]` table per real camera.
    #[serde(default)]
    pub cameras: CamerasConfig,
}

/// `[cameras]`. Plain keys are the simulator's cameras (`agentview_fovy_deg`, `wrist_eye`, …)
/// or the rig's settings (`max_spread_ms`, `stall_after_ms`, `stall_timeout_ms`); each table
/// `[cameras.<view>]` names the source of one of the bundle's views.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CamerasConfig {
    /// The simulator's cameras.
    pub sim: crate::sim::CameraConfig,
    /// Real sources by view name (empty: the robot's own cameras, i.e. the simulator's).
    pub views: std::collections::BTreeMap<String, crate::camera::ViewConfig>,
    /// Sync and stall settings.
    pub rig: crate::camera::RigSettings,
}

impl<'de> Deserialize<'de> for CamerasConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error as _;
        let table = toml::Table::deserialize(d)?;
        let mut sim = toml::Table::new();
        let mut out = CamerasConfig::default();
        let ms = |key: &str, v: &toml::Value| -> Result<std::time::Duration, D::Error> {
            match v.as_integer() {
                Some(n) if (1..=3_600_000).contains(&n) => {
                    Ok(std::time::Duration::from_millis(n as u64))
                }
                _ => Err(D::Error::custom(format!(
                    "[cameras] {key} = {v}: give whole milliseconds from 1 to 3600000"
                ))),
            }
        };
        for (key, value) in table {
            match key.as_str() {
                "max_spread_ms" => out.rig.max_spread = Some(ms(&key, &value)?),
                "stall_after_ms" => out.rig.stall_after = ms(&key, &value)?,
                "stall_timeout_ms" => out.rig.stall_timeout = ms(&key, &value)?,
                _ if value.is_table() => {
                    let view: crate::camera::ViewConfig = value
                        .try_into()
                        .map_err(|e| D::Error::custom(format!("[cameras.{key}] {e}")))?;
                    view.validate(&key).map_err(D::Error::custom)?;
                    out.views.insert(key, view);
                }
                _ => {
                    sim.insert(key, value);
                }
            }
        }
        if out.rig.stall_timeout < out.rig.stall_after {
            return Err(D::Error::custom(format!(
                "[cameras] stall_timeout_ms ({}) is shorter than stall_after_ms ({}); a camera is reported stopped before the run gives up on it",
                out.rig.stall_timeout.as_millis(),
                out.rig.stall_after.as_millis()
            )));
        }
        out.sim = toml::Value::Table(sim)
            .try_into()
            .map_err(|e| D::Error::custom(format!("[cameras] {e}")))?;
        Ok(out)
    }
}

/// `[robot]`.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// `sim` (default) or `serial:/dev/PATH[?…]`, checked when the file is read.
    pub kind: Option<crate::plan::RobotSpec>,
    /// Control rate; default the bundle's `control.rate_hz`.
    pub rate_hz: Option<f64>,
    /// Seed of the simulated scene.
    pub sim_seed: Option<u64>,
    /// Position of the robot base in the frame the policy's state vector uses (m): the state
    /// reports `tcp + state_frame_base`, so a bundle trained in a world frame sees its own
    /// units. The safety layer's workspace box stays in the base frame.
    pub state_frame_base: Option<[f64; 3]>,
}

/// `[record]`.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RecordConfig {
    /// MCAP file to write.
    pub path: Option<PathBuf>,
    /// Record images with every Nth observation (0 = never; default 10).
    pub image_every: Option<u32>,
    /// Serve the run live to Foxglove on this `HOST:PORT` (as `--live`).
    pub live: Option<String>,
}

/// `[model]`.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Bundle directory; relative paths are relative to the config file.
    pub dir: Option<PathBuf>,
    /// Candidates per chunk.
    pub candidates: Option<usize>,
    /// Instruction text, as listed in the bundle.
    pub instruction: Option<String>,
    /// Noise seed.
    pub seed: Option<u64>,
}

/// A config file that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("config file {path}: {message}")]
pub struct ConfigError {
    /// The file.
    pub path: String,
    /// The parser's message (names key and line) or the I/O error.
    pub message: String,
}

/// Largest config file read: a hand-written config is a few kB; without a cap, a path such
/// as /dev/zero would grow memory until the process dies.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// The file's text, refusing more than [`MAX_CONFIG_BYTES`] (read with a limit, so an endless
/// file costs at most that much) and text that is not UTF-8.
fn read_capped(path: &Path) -> Result<String, String> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let mut bytes = Vec::new();
    file.take(MAX_CONFIG_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("cannot read: {e}"))?;
    if bytes.len() as u64 > MAX_CONFIG_BYTES {
        return Err(format!(
            "is larger than {} KiB, the most a config file may be; is this the right file?",
            MAX_CONFIG_BYTES / 1024
        ));
    }
    String::from_utf8(bytes).map_err(|e| {
        format!(
            "is not UTF-8 text (invalid byte at offset {}); a config file is TOML",
            e.utf8_error().valid_up_to()
        )
    })
}

impl Config {
    /// Reads and parses a config file; relative paths inside it resolve against its folder.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let fail = |message: String| ConfigError {
            path: path.display().to_string(),
            message,
        };
        let text = read_capped(path).map_err(fail)?;
        let mut config: Config =
            toml::from_str(&text).map_err(|e| fail(e.to_string().trim_end().to_string()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        for p in [
            config.model.dir.as_mut(),
            config.runtime.ort_lib.as_mut(),
            config.runtime.tensorrt.cache_dir.as_mut(),
            config.record.path.as_mut(),
        ]
        .into_iter()
        .flatten()
        {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        }
        for view in config.cameras.views.values_mut() {
            if let crate::camera::SourceSpec::Replay(p) = &mut view.source {
                if p.is_relative() {
                    *p = base.join(&*p);
                }
            }
        }
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{Fallback, Provider};

    #[test]
    fn parses_runtime_and_model_and_resolves_paths() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("mowam.toml");
        std::fs::write(
            &file,
            "[runtime]\nprovider = \"tensorrt\"\nfallback = \"cpu\"\nintra_threads = 3\n[model]\ndir = \"bundle\"\ncandidates = 8\n",
        )
        .unwrap();
        let c = Config::load(&file).unwrap();
        assert_eq!(c.runtime.provider, Provider::Tensorrt);
        assert_eq!(c.runtime.fallback, Some(Fallback::Cpu));
        assert_eq!(c.runtime.intra_threads, Some(3));
        assert_eq!(c.model.dir, Some(dir.path().join("bundle")));
        assert_eq!(c.model.candidates, Some(8));
        assert_eq!(c.cameras, CamerasConfig::default());
    }

    #[test]
    fn camera_settings_override_only_what_they_name() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("robot.toml");
        std::fs::write(
            &file,
            "[cameras]\nagentview_fovy_deg = 40.0\nwrist_eye = [-0.05, 0.0, 0.03]\n",
        )
        .unwrap();
        let c = Config::load(&file).unwrap();
        let d = crate::sim::CameraConfig::default();
        assert_eq!(c.cameras.sim.agentview_fovy_deg, 40.0);
        assert_eq!(c.cameras.sim.wrist_eye, [-0.05, 0.0, 0.03]);
        assert_eq!(c.cameras.sim.agentview_eye, d.agentview_eye);
        std::fs::write(&file, "[cameras]\nagentview_fov = 40.0\n").unwrap();
        assert!(Config::load(&file)
            .unwrap_err()
            .to_string()
            .contains("agentview_fov"));
    }

    #[test]
    fn camera_tables_are_views_and_plain_keys_the_simulators() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("robot.toml");
        std::fs::write(
            &file,
            "[cameras]\nagentview_fovy_deg = 40.0\nstall_timeout_ms = 5000\n[cameras.agentview]\nsource = \"v4l2:/dev/video0\"\nformat = \"mjpeg\"\nwidth = 640\nheight = 480\nfps = 30\n[cameras.wrist]\nsource = \"replay:run.mcap\"\n",
        )
        .unwrap();
        let c = Config::load(&file).unwrap();
        assert_eq!(c.cameras.sim.agentview_fovy_deg, 40.0);
        assert_eq!(
            c.cameras.rig.stall_timeout,
            std::time::Duration::from_secs(5)
        );
        assert_eq!(c.cameras.views.len(), 2);
        assert_eq!(c.cameras.views["agentview"].width, Some(640));
        // A replay path is relative to the config file, like every other path in it.
        assert_eq!(
            c.cameras.views["wrist"].source,
            crate::camera::SourceSpec::Replay(dir.path().join("run.mcap"))
        );
        for (bad, named) in [
            ("[cameras.wrist]\nsource = \"usb:0\"\n", "usb:0"),
            ("[cameras.wrist]\nsource = \"sim\"\nfsp = 30\n", "fsp"),
            ("[cameras]\nstall_timeout_ms = -1\n", "stall_timeout_ms"),
            (
                "[cameras]\nstall_after_ms = 900\nstall_timeout_ms = 800\n",
                "shorter",
            ),
        ] {
            std::fs::write(&file, bad).unwrap();
            let e = Config::load(&file).unwrap_err().to_string();
            assert!(e.contains(named), "{bad}: {e}");
        }
    }

    #[test]
    fn an_endless_or_huge_file_is_refused_after_reading_at_most_the_cap() {
        let e = Config::load(Path::new("/dev/zero"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/dev/zero") && e.contains("larger than 1024 KiB"),
            "{e}"
        );
    }

    #[test]
    fn unknown_keys_and_bad_providers_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(&file, "[runtime]\nprovidr = \"cpu\"\n").unwrap();
        let e = Config::load(&file).unwrap_err().to_string();
        assert!(e.contains("providr"), "{e}");
        std::fs::write(&file, "[runtime]\nprovider = \"tpu\"\n").unwrap();
        let e = Config::load(&file).unwrap_err().to_string();
        assert!(e.contains("tpu"), "{e}");
    }
}
