//! Finding and loading the ONNX Runtime shared library.
//!
//! Search order: `--ort-lib`, `ORT_DYLIB_PATH`, `lib/` beside the executable, `../lib/mowam/lib`
//! from the executable's folder (the package layout: `/usr/bin/mowam-run` finds
//! `/usr/lib/mowam/lib`), then the project's local install (`.ort/lib`, written by
//! `scripts/setup.sh`). An explicit choice that does not
//! exist is an error rather than a reason to keep looking: running a different ONNX Runtime than
//! the one asked for is a silent fallback. The library is loaded once per process; a failed load
//! is final, because ONNX Runtime cannot be re-initialised in the same process.

use std::{
    path::{Path, PathBuf},
    sync::{Mutex, OnceLock},
};

use super::EngineError;

/// Minor version of ONNX Runtime 1.x this build needs at least (its API level).
pub const MIN_ORT_MINOR: u32 = ort::MINOR_VERSION;

/// File name of the library on this platform.
pub const LIB_NAME: &str = if cfg!(target_os = "macos") {
    "libonnxruntime.dylib"
} else if cfg!(windows) {
    "onnxruntime.dll"
} else {
    "libonnxruntime.so"
};

/// Where a candidate library path came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LibrarySource {
    /// `--ort-lib` or the config file.
    Explicit,
    /// The `ORT_DYLIB_PATH` environment variable.
    Environment,
    /// `lib/` beside the running executable.
    BesideExecutable,
    /// `../lib/mowam/lib` from the executable's folder, where the package puts it.
    Installed,
    /// The project's local install from `scripts/setup.sh`.
    ProjectLocal,
}

impl std::fmt::Display for LibrarySource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Explicit => "--ort-lib",
            Self::Environment => "ORT_DYLIB_PATH",
            Self::BesideExecutable => "lib/ beside the executable",
            Self::Installed => "package (../lib/mowam/lib)",
            Self::ProjectLocal => "project install (.ort/lib)",
        })
    }
}

/// The loaded library.
#[derive(Debug, Clone)]
pub struct LoadedLibrary {
    /// The file that was loaded.
    pub path: PathBuf,
    /// How it was found.
    pub source: LibrarySource,
    /// `GetVersionString`, e.g. `1.31.1`.
    pub version: String,
    /// The API level this build of mowam uses.
    pub api_level: u32,
    /// ONNX Runtime's build-info string.
    pub build_info: String,
    /// Execution providers compiled into the library.
    pub providers: Vec<String>,
}

/// The project-local install directory baked in at build time.
pub fn project_local_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(".ort")
        .join("lib")
}

/// Lists the candidates in search order; `explicit` is `--ort-lib`.
pub fn candidates(explicit: Option<&Path>) -> Vec<(LibrarySource, PathBuf)> {
    let mut out = Vec::new();
    if let Some(p) = explicit {
        out.push((LibrarySource::Explicit, p.to_path_buf()));
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        out.push((LibrarySource::Environment, PathBuf::from(p)));
    }
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        out.push((LibrarySource::BesideExecutable, dir.join("lib")));
        if let Some(prefix) = dir.parent() {
            out.push((
                LibrarySource::Installed,
                prefix.join("lib").join("mowam").join("lib"),
            ));
        }
    }
    out.push((LibrarySource::ProjectLocal, project_local_dir()));
    out
}

/// A directory resolves to the library inside it.
fn resolve(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join(LIB_NAME)
    } else {
        path.to_path_buf()
    }
}

/// Picks the library to load, without loading it.
pub fn locate(explicit: Option<&Path>) -> Result<(LibrarySource, PathBuf), EngineError> {
    let mut tried = Vec::new();
    for (source, path) in candidates(explicit) {
        let file = resolve(&path);
        if file.is_file() {
            return Ok((source, file));
        }
        let why = format!("  - {source}: {} (not found)", file.display());
        if matches!(source, LibrarySource::Explicit | LibrarySource::Environment) {
            return Err(EngineError::LibraryLoad {
                path: file,
                source_of: source.to_string(),
                reason: "no such file".into(),
                hint: "Point it at an existing libonnxruntime.so, or leave it unset to use the project's install".into(),
            });
        }
        tried.push(why);
    }
    Err(EngineError::LibraryNotFound {
        tried,
        min_minor: MIN_ORT_MINOR,
    })
}

struct Loaded {
    env: ort::environment::Environment,
    info: LoadedLibrary,
    pools: ThreadPools,
}

/// ONNX Runtime's one set of thread pools for the process (environment-level, shared by every
/// session), fixed when the library is loaded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ThreadPools {
    /// Intra-op threads, the calling (inference) thread included.
    pub intra: usize,
    /// Inter-op threads (only used by parallel execution).
    pub inter: Option<usize>,
    /// Whether idle pool threads spin before they sleep; `None` is ONNX Runtime's default (on).
    pub spin: Option<bool>,
    /// Where the pool's threads may run.
    pub plan: crate::rt::CorePlan,
}

impl ThreadPools {
    /// Pools for `intra_threads` (default: one per non-control core), on the non-control
    /// cores of `plan` whatever the count: more threads than cores share them, and then do
    /// not spin unless `spin` says so.
    pub fn new(
        intra_threads: Option<usize>,
        inter: Option<usize>,
        spin: Option<bool>,
        plan: &crate::rt::CorePlan,
    ) -> Self {
        let intra = intra_threads.unwrap_or(plan.others.len()).max(1);
        Self {
            intra,
            inter,
            // More threads than cores: a spinning thread holds the core the thread with work
            // needs (measured 2–3.5× slower chunks, Performance), so idle threads sleep unless
            // asked otherwise.
            spin: spin.or_else(|| (intra > plan.others.len().max(1)).then_some(false)),
            plan: plan.clone(),
        }
    }
}

/// Starts ONNX Runtime's pool threads ourselves, so each gets the worker class and the
/// non-control cores explicitly instead of whatever the creating thread had.
struct PinnedPoolThreads(crate::rt::CorePlan);

impl ort::environment::ThreadManager for PinnedPoolThreads {
    type Thread = std::thread::JoinHandle<()>;

    fn create(&self, work: impl FnOnce() + Send + 'static) -> ort::Result<Self::Thread> {
        crate::rt::threads::spawn(
            "mowam-ort-pool",
            crate::rt::ThreadRole::Worker,
            &self.0,
            work,
        )
        .map_err(|e| ort::Error::new(format!("cannot start an ONNX Runtime pool thread: {e}")))
    }

    fn join(thread: Self::Thread) -> ort::Result<()> {
        thread
            .join()
            .map_err(|_| ort::Error::new("an ONNX Runtime pool thread panicked"))
    }
}

static LOADED: OnceLock<Result<Loaded, String>> = OnceLock::new();
static LOADING: Mutex<()> = Mutex::new(());

/// Loads ONNX Runtime once per process and returns the environment and what was loaded.
pub(crate) fn load(
    explicit: Option<&Path>,
    pools: &ThreadPools,
) -> Result<(ort::environment::Environment, LoadedLibrary), EngineError> {
    let _guard = LOADING.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(done) = LOADED.get() {
        return match done {
            Ok(l) => {
                if let Some(p) = explicit {
                    let want = resolve(p);
                    if want.canonicalize().ok() != l.info.path.canonicalize().ok() {
                        return Err(EngineError::AlreadyLoaded {
                            loaded: l.info.path.clone(),
                            requested: want,
                        });
                    }
                }
                if &l.pools != pools {
                    return Err(EngineError::Config(format!(
                        "ONNX Runtime's thread pool was set up for {} intra-op threads on cores {:?} (spinning {:?}) when it was loaded; it cannot change in the same process (asked: {} on {:?}, spinning {:?})",
                        l.pools.intra, l.pools.plan.others, l.pools.spin, pools.intra, pools.plan.others, pools.spin
                    )));
                }
                Ok((l.env.clone(), l.info.clone()))
            }
            Err(e) => Err(EngineError::EarlierFailure(e.clone())),
        };
    }
    let (source, path) = locate(explicit)?;
    let result = load_from(source, &path, pools);
    let stored = result.as_ref().map(|_| ()).map_err(|e| e.to_string());
    match result {
        Ok(loaded) => {
            let out = (loaded.env.clone(), loaded.info.clone());
            let _ = LOADED.set(Ok(loaded));
            Ok(out)
        }
        Err(e) => {
            if let Err(msg) = stored {
                let _ = LOADED.set(Err(msg));
            }
            Err(e)
        }
    }
}

fn load_from(
    source: LibrarySource,
    path: &Path,
    pools: &ThreadPools,
) -> Result<Loaded, EngineError> {
    let fail = |reason: String, hint: &str| EngineError::LibraryLoad {
        path: path.to_path_buf(),
        source_of: source.to_string(),
        reason,
        hint: hint.to_string(),
    };
    // Check the version ourselves first, so a library that is too old gives our message and
    // never reaches ort's one-shot initialisation.
    let version = probe_version(path).map_err(|r| {
        fail(r, "Check that the file is a libonnxruntime.so for this CPU architecture and that its dependencies resolve (ldd)")
    })?;
    if !version_supported(&version, MIN_ORT_MINOR) {
        return Err(fail(
            format!("it is version {version}, this build needs 1.{MIN_ORT_MINOR} or newer"),
            "Use ONNX Runtime 1.31 (scripts/setup.sh installs it), or build mowam for the older library with its API-level feature (e.g. --no-default-features --features api-24)",
        ));
    }
    let builder = ort::init_from(path)
        .map_err(|e| fail(e.to_string(), "The library could not be initialised"))?;
    let init = |e: ort::Error| {
        fail(
            e.to_string(),
            "ONNX Runtime rejected its thread-pool settings",
        )
    };
    // One pool for every session, pinned explicitly: ONNX Runtime's default pools (one per
    // session) pin their threads by themselves, onto any core, the control core included.
    let mut options = ort::environment::GlobalThreadPoolOptions::default()
        .with_intra_threads(pools.intra)
        .map_err(init)?
        .with_thread_manager(PinnedPoolThreads(pools.plan.clone()))
        .map_err(init)?;
    if pools.intra > 1 {
        options = options
            .with_intra_affinity(pools.plan.ort_affinity(pools.intra - 1))
            .map_err(init)?;
    }
    if let Some(n) = pools.inter {
        options = options.with_inter_threads(n).map_err(init)?;
    }
    if let Some(spin) = pools.spin {
        options = options.with_spin_control(spin).map_err(init)?;
    }
    let env = builder
        .with_name("mowam")
        .with_global_thread_pool(options)
        .build()
        .map_err(|e| {
            fail(
                e.to_string(),
                "ONNX Runtime loaded but could not create its environment",
            )
        })?;
    let providers = available_providers()
        .map_err(|e| fail(e, "ONNX Runtime loaded but does not answer queries"))?;
    let info = LoadedLibrary {
        path: path.to_path_buf(),
        source,
        version,
        api_level: MIN_ORT_MINOR,
        build_info: ort::info().to_string(),
        providers,
    };
    Ok(Loaded {
        env,
        info,
        pools: pools.clone(),
    })
}

/// Whether a `1.x.y` version string is at least `1.min_minor`.
fn version_supported(version: &str, min_minor: u32) -> bool {
    let mut parts = version.split('.');
    let major = parts.next().and_then(|m| m.trim().parse::<u32>().ok());
    let minor = parts.next().and_then(|m| m.trim().parse::<u32>().ok());
    match (major, minor) {
        (Some(1), Some(minor)) => minor >= min_minor,
        (Some(major), Some(_)) => major > 1,
        _ => false,
    }
}

/// Opens the library and asks it for its version, without initialising ONNX Runtime.
fn probe_version(path: &Path) -> Result<String, String> {
    // SAFETY: loading a shared library runs its initialisers; we only load files the user or
    // our own install pointed at as ONNX Runtime.
    let lib = unsafe { libloading::Library::new(path) }.map_err(|e| {
        let mut msg = e.to_string();
        let mut src = std::error::Error::source(&e);
        while let Some(s) = src {
            msg = format!("{msg}: {s}");
            src = s.source();
        }
        msg
    })?;
    // SAFETY: `OrtGetApiBase` has this signature in every ONNX Runtime release.
    let get_base: libloading::Symbol<unsafe extern "C" fn() -> *const ort::sys::OrtApiBase> =
        unsafe { lib.get(b"OrtGetApiBase") }.map_err(|_| {
            "it does not export OrtGetApiBase, so it is not ONNX Runtime".to_string()
        })?;
    // SAFETY: the base is a static table inside the library; `GetVersionString` returns a
    // static NUL-terminated string. Both stay valid while `lib` is loaded, and we copy it out.
    let version = unsafe {
        let base = get_base();
        if base.is_null() {
            return Err("OrtGetApiBase returned null".into());
        }
        std::ffi::CStr::from_ptr(((*base).GetVersionString)())
            .to_string_lossy()
            .into_owned()
    };
    // Keep it mapped: ort opens the same file next, and unloading ONNX Runtime in between
    // would only run its global destructors for nothing.
    std::mem::forget(lib);
    Ok(version)
}

/// Names of the execution providers compiled into the loaded library.
fn available_providers() -> Result<Vec<String>, String> {
    let api = ort::api();
    let mut list: *mut *mut std::ffi::c_char = std::ptr::null_mut();
    let mut len: std::ffi::c_int = 0;
    // SAFETY: both out-pointers are valid for writes; on success ONNX Runtime hands us `len`
    // NUL-terminated strings that stay valid until `ReleaseAvailableProviders`.
    let status = unsafe { (api.GetAvailableProviders)(&mut list, &mut len) };
    if !status.0.is_null() {
        // SAFETY: a non-null status is an owned OrtStatus; we read its message, then free it.
        let msg = unsafe {
            let m = std::ffi::CStr::from_ptr((api.GetErrorMessage)(status.0))
                .to_string_lossy()
                .into_owned();
            (api.ReleaseStatus)(status.0);
            m
        };
        return Err(msg);
    }
    let mut out = Vec::with_capacity(len.max(0) as usize);
    for i in 0..len.max(0) as usize {
        // SAFETY: `i < len`, and each entry is a valid C string (see above).
        let name = unsafe { std::ffi::CStr::from_ptr(*list.add(i)) };
        out.push(name.to_string_lossy().into_owned());
    }
    // SAFETY: releases exactly the array returned above, once.
    let status = unsafe { (api.ReleaseAvailableProviders)(list, len) };
    if !status.0.is_null() {
        // SAFETY: as above.
        unsafe { (api.ReleaseStatus)(status.0) };
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn oversubscribed_pools_do_not_spin_unless_asked() {
        let plan = crate::rt::CorePlan::split(&[0, 1, 2]); // control core 2, others 0 and 1
        assert_eq!(ThreadPools::new(None, None, None, &plan).spin, None);
        assert_eq!(ThreadPools::new(Some(2), None, None, &plan).spin, None);
        assert_eq!(
            ThreadPools::new(Some(3), None, None, &plan).spin,
            Some(false)
        );
        assert_eq!(
            ThreadPools::new(Some(3), None, Some(true), &plan).spin,
            Some(true)
        );
        assert_eq!(
            ThreadPools::new(Some(1), None, Some(false), &plan).spin,
            Some(false)
        );
    }

    #[test]
    fn versions_are_compared_by_minor_within_major_one() {
        assert!(version_supported("1.31.1", 31));
        assert!(version_supported("1.32.0", 31));
        assert!(!version_supported("1.24.4", 31));
        assert!(version_supported("1.24.4", 24));
        assert!(!version_supported("garbage", 31));
        assert!(!version_supported("", 31));
    }

    #[test]
    fn the_package_lib_folder_comes_after_lib_beside_the_executable() {
        let c = candidates(None);
        let sources: Vec<&LibrarySource> = c.iter().map(|(s, _)| s).collect();
        let at = |s: LibrarySource| sources.iter().position(|x| **x == s).unwrap();
        assert!(at(LibrarySource::BesideExecutable) < at(LibrarySource::Installed));
        assert!(at(LibrarySource::Installed) < at(LibrarySource::ProjectLocal));
        let exe_dir = std::env::current_exe()
            .unwrap()
            .parent()
            .unwrap()
            .to_path_buf();
        let installed = &c[at(LibrarySource::Installed)].1;
        // /usr/bin/mowam-run looks in /usr/lib/mowam/lib.
        assert_eq!(installed, &exe_dir.parent().unwrap().join("lib/mowam/lib"));
    }

    #[test]
    fn explicit_paths_that_do_not_exist_are_errors_not_skipped() {
        let e = locate(Some(Path::new("/definitely/not/here.so")))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/definitely/not/here.so (--ort-lib): no such file"),
            "{e}"
        );
    }
}
