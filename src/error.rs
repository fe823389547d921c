//! The crate-wide error, and the process exit code for each kind.

/// Any error from mowam's library.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The bundle is missing, unreadable or breaks the contract.
    #[error(transparent)]
    Bundle(#[from] crate::bundle::BundleError),
    /// ONNX Runtime or an execution provider cannot be used.
    #[error(transparent)]
    Engine(#[from] crate::engine::EngineError),
    /// The policy could not produce a chunk.
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    /// An input or output file is wrong.
    #[error(transparent)]
    Npz(#[from] crate::npz::NpzError),
    /// The config file is wrong.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The closed loop could not run or stopped on a fault.
    #[error(transparent)]
    Pipeline(#[from] crate::pipeline::PipelineError),
    /// Profiling could not measure or write its output.
    #[error(transparent)]
    Profiling(#[from] crate::profiling::ProfilingError),
    /// A task, demonstration or evaluation request is wrong, or its files cannot be written.
    #[error(transparent)]
    Task(#[from] crate::tasks::TaskError),
    /// The controller emulator was given a setting that cannot work, or cannot open its line.
    #[error(transparent)]
    Emulator(#[from] crate::robot::emulator::EmulatorError),
    /// A policy served elsewhere, or serving one, failed.
    #[error(transparent)]
    Remote(#[from] crate::remote::RemoteError),
    /// A dataset export's input, output or video encoder (`export-lerobot`).
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    /// A recording cannot be read, or replayed with the bundle given (`replay`).
    #[error(transparent)]
    Replay(#[from] crate::commands::replay::ReplayError),
    /// A request the command line cannot make as given (no bundle or language named, a log
    /// filter that does not parse); the message says what to pass.
    #[error("{0}")]
    Usage(String),
    /// Standard output could not be written (a full disk, a closed pipe).
    #[error("cannot write to standard output: {0}")]
    Output(std::io::Error),
}

impl Error {
    /// Every exit status `mowam-run` can return, with its meaning: [`Error::exit_code`] for
    /// errors, plus success and the signals. The README's table and `mowam-run --help` show
    /// this list; tests check both against it and it against `exit_code`.
    pub const EXIT_CODES: &'static [(i32, &'static str)] = &[
        (
            0,
            "ok; also when the reader of the output went away early (a closed pipe, as with head)",
        ),
        (
            2,
            "bad input or request: a flag, the config file, an input file, or an output that cannot be written",
        ),
        (
            3,
            "invalid bundle: its files or manifest, or a graph ONNX Runtime cannot load",
        ),
        (4, "ONNX Runtime or execution provider unavailable"),
        (
            5,
            "inference failed (a graph errored or returned NaN; nothing is written)",
        ),
        (
            6,
            "robot fault (the arm was left holding, or no usable controller or policy server answered)",
        ),
        (
            130,
            "Ctrl-C (SIGINT) not handled cleanly: a second one while run or emulate-controller stops (the first stops them, with exit 0), or the first in another command",
        ),
        (143, "SIGTERM, likewise"),
    ];

    /// Exit code, one of [`Error::EXIT_CODES`]: 2 bad input or request, 3 invalid bundle, 4
    /// ONNX Runtime or provider unavailable, 5 inference failed (a graph errored or produced
    /// NaN), 6 robot fault (the arm was left holding, or no usable controller answered).
    pub fn exit_code(&self) -> i32 {
        use crate::pipeline::PipelineError as Pl;
        use crate::policy::PolicyError as P;
        match self {
            Error::Npz(_)
            | Error::Config(_)
            | Error::Profiling(_)
            | Error::Task(_)
            | Error::Emulator(_)
            | Error::Usage(_)
            | Error::Dataset(_)
            | Error::Replay(_)
            | Error::Output(_) => 2,
            Error::Bundle(_) => 3,
            Error::Engine(e) => e.exit_code(),
            Error::Remote(r)
            | Error::Policy(P::Remote(r))
            | Error::Pipeline(Pl::Policy(P::Remote(r))) => r.exit_code(),
            Error::Policy(p) | Error::Pipeline(Pl::Policy(p)) => match p {
                P::Engine(e) => e.exit_code(),
                P::Input { .. } | P::Request(_) => 2,
                // Callers turn a stop between steps into a clean end; one that escapes is
                // the interrupt, not a failed inference.
                P::Interrupted => 130,
                _ => 5,
            },
            Error::Pipeline(Pl::Config(_)) => 2,
            Error::Pipeline(Pl::Camera(c)) if c.is_config() => 2,
            Error::Pipeline(_) => 6,
        }
    }

    /// Whether this is standard output closed by its reader (`mowam-run … | head`): not a
    /// failure, as for any Unix tool, so the binary ends quietly with 0.
    pub fn is_broken_pipe(&self) -> bool {
        matches!(self, Error::Output(e) if e.kind() == std::io::ErrorKind::BrokenPipe)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{engine::EngineError, pipeline::PipelineError, policy::PolicyError};

    fn session() -> EngineError {
        EngineError::Session {
            graph: "g.onnx".into(),
            message: "No Op registered for Foo".into(),
        }
    }

    /// One value of every variant, and of every inner variant `exit_code` tells apart.
    fn samples() -> Vec<Error> {
        let io = || std::io::Error::other("x");
        vec![
            crate::bundle::BundleError::NotFound {
                path: "b".into(),
                why: "no mowam.toml".into(),
            }
            .into(),
            session().into(),
            crate::commands::replay::ReplayError::Recording {
                path: "r.mcap".into(),
                problem: "format 1".into(),
            }
            .into(),
            EngineError::Config("intra_threads is 0".into()).into(),
            EngineError::LibraryNotFound {
                tried: vec![],
                min_minor: 0,
            }
            .into(),
            PolicyError::Engine(session()).into(),
            PolicyError::Request("K".into()).into(),
            PolicyError::Input {
                what: "state".into(),
                problem: "NaN".into(),
            }
            .into(),
            PolicyError::Run {
                graph: "g".into(),
                message: "m".into(),
            }
            .into(),
            PolicyError::Interrupted.into(),
            crate::npz::NpzError {
                path: "o.npz".into(),
                problem: "p".into(),
            }
            .into(),
            crate::config::ConfigError {
                path: "c.toml".into(),
                message: "m".into(),
            }
            .into(),
            PipelineError::Config("c".into()).into(),
            PipelineError::Policy(PolicyError::NonFinite {
                graph: "g".into(),
                output: "o".into(),
                step: None,
                index: 0,
            })
            .into(),
            PipelineError::Tracking(crate::pipeline::TrackingFault {
                error_m: 1.0,
                worst_m: 1.0,
                limit_m: 0.1,
                ticks: 10,
            })
            .into(),
            crate::profiling::ProfilingError::Write {
                path: "t.json".into(),
                source: io(),
            }
            .into(),
            crate::tasks::TaskError::Unknown { given: "t".into() }.into(),
            crate::robot::emulator::EmulatorError::Config("--tick-hz".into()).into(),
            Error::Usage("no bundle given".into()),
            Error::Output(io()),
            crate::remote::RemoteError::Config("--max-clients 0".into()).into(),
            crate::dataset::DatasetError::Request("--task".into()).into(),
            crate::remote::RemoteError::Lost {
                url: "ws://a:1/".into(),
                away_ms: 5000,
                limit_ms: 5000,
                why: "reset".into(),
            }
            .into(),
            PipelineError::Policy(PolicyError::Remote(crate::remote::RemoteError::Server {
                url: "ws://a:1/".into(),
                message: "boom".into(),
            }))
            .into(),
        ]
    }

    /// Which variant `e` is; a match without a wildcard, so a new variant does not compile
    /// until it has a sample above.
    fn variant(e: &Error) -> usize {
        match e {
            Error::Bundle(_) => 0,
            Error::Engine(_) => 1,
            Error::Policy(_) => 2,
            Error::Npz(_) => 3,
            Error::Config(_) => 4,
            Error::Pipeline(_) => 5,
            Error::Profiling(_) => 6,
            Error::Task(_) => 7,
            Error::Emulator(_) => 8,
            Error::Usage(_) => 9,
            Error::Output(_) => 10,
            Error::Remote(_) => 11,
            Error::Dataset(_) => 12,
            Error::Replay(_) => 13,
        }
    }

    #[test]
    fn every_exit_code_is_in_the_table_and_every_error_code_of_the_table_is_returned() {
        let samples = samples();
        let mut seen = [false; 14];
        for e in &samples {
            seen[variant(e)] = true;
        }
        assert!(
            seen.iter().all(|&s| s),
            "a variant without a sample: {seen:?}"
        );
        let table: std::collections::BTreeSet<i32> =
            Error::EXIT_CODES.iter().map(|&(c, _)| c).collect();
        let returned: std::collections::BTreeSet<i32> =
            samples.iter().map(Error::exit_code).collect();
        for e in &samples {
            assert!(
                table.contains(&e.exit_code()),
                "{e} exits {} which the table lacks",
                e.exit_code()
            );
        }
        // Beyond the error codes, the table has success and the signal exits only.
        for c in table.difference(&returned) {
            assert!(
                [0, 130, 143].contains(c),
                "no error exits {c}, yet the table lists it"
            );
        }
    }

    #[test]
    fn graphs_onnx_runtime_cannot_load_are_invalid_bundles_and_bad_settings_bad_input() {
        assert_eq!(Error::from(session()).exit_code(), 3);
        assert_eq!(Error::from(PolicyError::Engine(session())).exit_code(), 3);
        assert_eq!(Error::from(EngineError::Config("x".into())).exit_code(), 2);
        let pipe = Error::Output(std::io::ErrorKind::BrokenPipe.into());
        assert!(pipe.is_broken_pipe());
        assert!(!Error::Output(std::io::Error::other("full")).is_broken_pipe());
    }
}
