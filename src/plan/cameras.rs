//! The cameras a run reads: the robot's own (the simulator, or a serial robot's twin), or one
//! real source per view, decided with the rest of the plan and opened once per run.

use std::time::Duration;

use crate::{
    bundle::{Bundle, ObservationSpec},
    camera::{
        CameraError, CameraRig, RigInput, RigSettings, SharedRig, SourceSpec, ViewConfig,
        ViewSource,
    },
    config::CamerasConfig,
    pipeline::PipelineError,
    rt::CorePlan,
};

/// Where the observation images come from.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraPlan {
    /// The robot's own: the simulator's renderer with `--robot sim`, the twin at the measured
    /// joints with `--robot serial:`.
    Robot,
    /// One source per view, in the bundle's view order.
    Sources {
        /// `(view, its table)`.
        views: Vec<(String, ViewConfig)>,
        /// Sync and stall settings.
        rig: RigSettings,
    },
}

fn config_err(e: impl Into<String>) -> crate::Error {
    PipelineError::Config(e.into()).into()
}

impl CameraPlan {
    /// The cameras for `bundle`: `--cameras SOURCE` for every view, else the config's
    /// `[cameras.<view>]` tables (which must name every view of the bundle and no other),
    /// else the robot's own. `virtual_time`: real sources cannot follow `--fast`.
    pub fn resolve(
        bundle: &Bundle,
        config: &CamerasConfig,
        flag: Option<&SourceSpec>,
        virtual_time: bool,
    ) -> Result<CameraPlan, crate::Error> {
        let bundle_views = &bundle.manifest.observation.views;
        let views: Vec<(String, ViewConfig)> = match flag {
            Some(SourceSpec::Sim) => return Ok(CameraPlan::Robot),
            Some(source) => bundle_views
                .iter()
                .map(|v| {
                    let mut table = config
                        .views
                        .get(v)
                        .cloned()
                        .unwrap_or_else(|| ViewConfig::new(source.clone()));
                    table.source = source.clone();
                    if !matches!(source, SourceSpec::V4l2(_)) {
                        table.format = None;
                        table.buffers = None;
                    }
                    (v.clone(), table)
                })
                .collect(),
            None if config.views.is_empty() => return Ok(CameraPlan::Robot),
            None => {
                if let Some(extra) = config.views.keys().find(|k| !bundle_views.contains(k)) {
                    return Err(config_err(format!(
                        "[cameras.{extra}]: the bundle has no view {extra:?}; its views are {bundle_views:?}"
                    )));
                }
                let mut out = Vec::new();
                for v in bundle_views {
                    let Some(table) = config.views.get(v) else {
                        return Err(config_err(format!(
                            "view {v:?} of the bundle has no [cameras.{v}] table; give every view a source ({bundle_views:?})"
                        )));
                    };
                    out.push((v.clone(), table.clone()));
                }
                out
            }
        };
        let sims = views
            .iter()
            .filter(|(_, t)| t.source == SourceSpec::Sim)
            .count();
        if sims == views.len() {
            return Ok(CameraPlan::Robot);
        }
        if sims > 0 {
            return Err(config_err(
                "some views have source = \"sim\" and others real sources; the simulator renders every view or none",
            ));
        }
        if virtual_time {
            return Err(config_err(
                "--fast runs in virtual time, which real cameras and replays cannot follow; drop --fast or use the simulator's cameras",
            ));
        }
        for (view, table) in &views {
            table.validate(view).map_err(config_err)?;
            match &table.source {
                #[cfg(not(feature = "gstreamer"))]
                SourceSpec::Gst(_) => {
                    return Err(config_err(format!(
                        "[cameras.{view}] gst: this mowam-run was built without GStreamer; build with `--features gstreamer` (the Jetson package has it)"
                    )))
                }
                #[cfg(not(target_os = "linux"))]
                SourceSpec::V4l2(_) => {
                    return Err(config_err(format!(
                        "[cameras.{view}] v4l2: V4L2 exists on Linux only"
                    )))
                }
                _ => {}
            }
        }
        Ok(CameraPlan::Sources {
            views,
            rig: config.rig,
        })
    }

    /// One line per view, for the run's header (`None` for the robot's own cameras).
    pub fn describe(&self) -> Option<String> {
        match self {
            CameraPlan::Robot => None,
            CameraPlan::Sources { views, .. } => Some(
                views
                    .iter()
                    .map(|(v, t)| format!("{v} = {}", t.source.spelling()))
                    .collect::<Vec<_>>()
                    .join(", "),
            ),
        }
    }

    /// Opens every source and starts the rig (`None` for the robot's own cameras). A missing
    /// device or a format it does not offer is an error naming the view and the device.
    pub fn open(
        &self,
        bundle: &Bundle,
        max_age: Duration,
        cores: &CorePlan,
    ) -> Result<Option<SharedRig>, crate::Error> {
        let CameraPlan::Sources { views, rig } = self else {
            return Ok(None);
        };
        let obs = &bundle.manifest.observation;
        let mut inputs = Vec::with_capacity(views.len());
        for (view, table) in views {
            let source = open_source(view, table, obs).map_err(PipelineError::from)?;
            // A device that goes away (unplugged) is opened again while the arm holds.
            let reopen: Option<crate::camera::rig::Reopen> = match table.source {
                SourceSpec::V4l2(_) | SourceSpec::Gst(_) => {
                    let (view, table, obs) = (view.clone(), table.clone(), obs.clone());
                    Some(Box::new(move || open_source(&view, &table, &obs)))
                }
                _ => None,
            };
            inputs.push(RigInput {
                view: view.clone(),
                source,
                reopen,
            });
        }
        let frame_len = obs.height * obs.width * 3;
        let rig = CameraRig::start(inputs, frame_len, *rig, max_age, cores)
            .map_err(PipelineError::from)?;
        Ok(Some(SharedRig::new(rig)))
    }
}

/// Opens one view's source, converting into the bundle's size with its resize mode.
pub fn open_source(
    view: &str,
    table: &ViewConfig,
    obs: &ObservationSpec,
) -> Result<Box<dyn ViewSource>, CameraError> {
    let (h, w, resize) = (obs.height, obs.width, obs.resize);
    match &table.source {
        SourceSpec::Sim => Err(CameraError::Config {
            view: view.into(),
            message:
                "the simulator's cameras render every view together; they are not a per-view source"
                    .into(),
        }),
        SourceSpec::Replay(path) => Ok(Box::new(crate::camera::replay::ReplaySource::open(
            view, path, h, w, resize,
        )?)),
        #[cfg(target_os = "linux")]
        SourceSpec::V4l2(path) => Ok(Box::new(crate::camera::v4l2::V4l2Source::open(
            view,
            path,
            &table.request(),
            h,
            w,
            resize,
        )?)),
        #[cfg(not(target_os = "linux"))]
        SourceSpec::V4l2(_) => Err(CameraError::Config {
            view: view.into(),
            message: "V4L2 exists on Linux only".into(),
        }),
        #[cfg(feature = "gstreamer")]
        SourceSpec::Gst(pipeline) => Ok(Box::new(crate::camera::gst::GstSource::open(
            view, pipeline, h, w, resize,
        )?)),
        #[cfg(not(feature = "gstreamer"))]
        SourceSpec::Gst(_) => Err(CameraError::Config {
            view: view.into(),
            message:
                "this mowam-run was built without GStreamer; build with `--features gstreamer`"
                    .into(),
        }),
    }
}
