//! TensorRT (and CUDA) options: precision, engine and timing caches, optimisation profiles.
//!
//! TensorRT compiles each graph into an engine for one GPU, one TensorRT and one ONNX Runtime;
//! on an Orin that takes minutes. Engines are therefore built ahead of time (`mowam-run engines
//! build`) into a cache folder whose name is a hash of everything an engine depends on: the
//! bundle's file checksums, the ONNX Runtime version, the TensorRT version, the GPU, the
//! precision flags and the largest K. A change in any of them is a different folder, so a cache
//! is never reused where it does not belong. Every dynamic input gets explicit min/opt/max
//! shapes from the bundle's dims and the largest K, so no shape seen at run time falls outside
//! the profile (which would rebuild the engine on the control path).
//!
//! # What "built" means
//!
//! ONNX Runtime's TensorRT execution provider silently builds any engine it does not find, so
//! a marker file alone proves nothing. A key folder counts as built only when its marker
//! ([`BUILT_MARKER`]) records this plan *and* every graph of the bundle has its engine there.
//! That check relies on how the provider names its cache files (ONNX Runtime 1.17 and later):
//!
//! - with `trt_engine_cache_prefix` = `P`, each TensorRT subgraph of a graph is cached as
//!   `<trt_engine_cache_path>/P_<model hash>_<subgraph id>[_fp16|_int8|…]_sm<compute
//!   capability>.engine`, its explicit shape profile next to it with the same stem and
//!   `.profile` (written only when explicit profiles are given, as mowam does for every graph
//!   with dynamic inputs) — onnxruntime PR #19083 (`FRCNN_2068723788287043730_*_sm80.engine`,
//!   "engine profile follows same pattern"), `GetCacheSuffix` in the provider's sources;
//! - the timing cache is `<trt_timing_cache_path>/TensorrtExecutionProvider_cache_sm<cc>.timing`
//!   (`GetTimingCachePath`; onnxruntime PR #17865), shared by all graphs and never required;
//! - a graph TensorRT splits has one engine per subgraph, so "at least one engine" per graph.
//!
//! The model hash is a decimal u64 and the subgraph id a decimal number, which is what tells
//! `denoiser_123_0_sm87.engine` (prefix `denoiser`) from the engines of a graph `denoiser_2`.

use std::{
    collections::BTreeMap,
    fmt::Write as _,
    path::{Path, PathBuf},
};

use serde::Deserialize;
use sha2::{Digest, Sha256};

use ort::ep::ArbitrarilyConfigurableExecutionProvider as _;

use super::{EngineError, Provider};
use crate::bundle::{contract_input_dims, Bundle, ContractDim, Dim, Role};

/// Name of the file that marks a cache folder as completely built.
pub const BUILT_MARKER: &str = "mowam-engines.toml";

/// Candidates the engines are built for when nothing says otherwise (the paper's largest K).
pub const DEFAULT_CANDIDATES_MAX: usize = 8;

/// `[runtime.tensorrt]` of the config file.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TensorrtConfig {
    /// Let TensorRT use float16 kernels.
    pub fp16: bool,
    /// Let TensorRT use bfloat16 kernels (TensorRT 10+).
    pub bf16: bool,
    /// Let TensorRT use int8 kernels; needs a calibration table in the graph or cache.
    pub int8: bool,
    /// Folder for engine caches (one sub-folder per cache key); default
    /// `$XDG_CACHE_HOME/mowam/engines` or `~/.cache/mowam/engines`.
    pub cache_dir: Option<PathBuf>,
    /// Keep a TensorRT timing cache per TensorRT version and GPU, which makes rebuilds
    /// several times faster.
    pub timing_cache: bool,
    /// Largest K the engines accept (the profile's max and opt).
    pub candidates_max: usize,
    /// TensorRT builder optimisation level (0-5; ONNX Runtime's default when unset).
    pub builder_optimization_level: Option<u8>,
    /// Workspace TensorRT may use while building, in bytes.
    pub max_workspace_bytes: Option<usize>,
}

impl Default for TensorrtConfig {
    fn default() -> Self {
        Self {
            fp16: false,
            bf16: false,
            int8: false,
            cache_dir: None,
            timing_cache: true,
            candidates_max: DEFAULT_CANDIDATES_MAX,
            builder_optimization_level: None,
            max_workspace_bytes: None,
        }
    }
}

impl TensorrtConfig {
    /// The engine cache root in use.
    pub fn cache_root(&self) -> PathBuf {
        if let Some(d) = &self.cache_dir {
            return d.clone();
        }
        let base = std::env::var_os("XDG_CACHE_HOME")
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
            .or_else(|| {
                std::env::var_os("HOME")
                    .filter(|v| !v.is_empty())
                    .map(|h| PathBuf::from(h).join(".cache"))
            })
            .unwrap_or_else(|| PathBuf::from("/var/cache"));
        base.join("mowam").join("engines")
    }

    /// Checks values that ONNX Runtime would only reject later, or not at all.
    pub fn validate(&self) -> Result<(), EngineError> {
        if self.candidates_max == 0 || self.candidates_max > crate::policy::MAX_CANDIDATES {
            return Err(EngineError::Config(format!(
                "runtime.tensorrt.candidates_max is {}; it must be between 1 and {}",
                self.candidates_max,
                crate::policy::MAX_CANDIDATES
            )));
        }
        if let Some(l) = self.builder_optimization_level {
            if l > 5 {
                return Err(EngineError::Config(format!(
                    "runtime.tensorrt.builder_optimization_level is {l}; TensorRT accepts 0 to 5"
                )));
            }
        }
        Ok(())
    }
}

/// What engines depend on besides the bundle: read from the machine at run time.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Platform {
    /// ONNX Runtime version string, e.g. `1.31.1`.
    pub ort_version: String,
    /// TensorRT version from libnvinfer, e.g. `10.3.0`, or `unknown`.
    pub tensorrt_version: String,
    /// Where [`Platform::tensorrt_version`] was read: the libnvinfer ONNX Runtime's TensorRT
    /// provider mapped into this process, or the one mowam opened by name (for reports; not
    /// part of the cache key).
    pub tensorrt_source: String,
    /// GPU model name, or `unknown`.
    pub gpu: String,
}

impl Platform {
    /// Reads the TensorRT version and GPU name of this machine.
    ///
    /// The TensorRT version is the one of the libnvinfer ONNX Runtime's TensorRT provider
    /// loads (a pip TensorRT wheel or a second install can differ from the system's): if no
    /// libnvinfer is mapped yet, ONNX Runtime is asked to load its TensorRT provider library
    /// (which links libnvinfer), and the mapped library is read from `/proc/self/maps`. Only
    /// when that finds none is libnvinfer opened by name, as before. Call it once ONNX Runtime
    /// is loaded ([`crate::engine::Engine::load`]).
    pub fn detect(ort_version: &str, device_id: i32) -> Self {
        let loaded = loaded_tensorrt().or_else(|| {
            load_tensorrt_provider();
            loaded_tensorrt()
        });
        let (tensorrt_version, tensorrt_source) = match loaded {
            Some((v, path)) => (
                v,
                format!(
                    "{} (loaded by ONNX Runtime's TensorRT provider)",
                    path.display()
                ),
            ),
            None => match tensorrt_version() {
                Some(v) => (
                    v,
                    "libnvinfer opened by name by mowam (the provider's was not found loaded)"
                        .to_string(),
                ),
                None => ("unknown".into(), "no libnvinfer found".into()),
            },
        };
        Self {
            ort_version: ort_version.to_string(),
            tensorrt_version,
            tensorrt_source,
            gpu: gpu_name(device_id).unwrap_or_else(|| "unknown".into()),
        }
    }
}

/// TensorRT's version from `getInferLibVersion` in libnvinfer, if the library can be opened.
pub fn tensorrt_version() -> Option<String> {
    for name in ["libnvinfer.so.10", "libnvinfer.so.8", "libnvinfer.so"] {
        if let Some(v) = tensorrt_version_of(name.as_ref()) {
            return Some(v);
        }
    }
    None
}

/// `getInferLibVersion` of the libnvinfer at `path` (a file name is searched like `dlopen`
/// does; a path already mapped into the process is that very library, not a second copy).
fn tensorrt_version_of(path: &std::ffi::OsStr) -> Option<String> {
    // SAFETY: libnvinfer's initialisers only register TensorRT's own globals; we open it
    // to read one integer and keep it open (ONNX Runtime's TensorRT provider loads it too).
    let lib = unsafe { libloading::Library::new(path) }.ok()?;
    // SAFETY: `int32_t getInferLibVersion()` is TensorRT's stable C entry point.
    let version = unsafe {
        lib.get::<unsafe extern "C" fn() -> i32>(b"getInferLibVersion")
            .ok()
            .map(|f| f())
    };
    std::mem::forget(lib);
    version.map(decode_trt_version)
}

/// The TensorRT version and file of the libnvinfer mapped into this process (by ONNX
/// Runtime's TensorRT provider, which links it), if one is.
pub fn loaded_tensorrt() -> Option<(String, PathBuf)> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    mapped_libraries(&maps, is_libnvinfer)
        .into_iter()
        .find_map(|path| tensorrt_version_of(path.as_os_str()).map(|v| (v, path)))
}

/// `libnvinfer.so`, `libnvinfer.so.10`, `libnvinfer.so.10.3.0`; not the plugin, lean,
/// dispatch or builder-resource libraries.
fn is_libnvinfer(path: &Path) -> bool {
    path.file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n == "libnvinfer.so" || n.starts_with("libnvinfer.so."))
}

/// The files mapped in a `/proc/<pid>/maps` text that `wanted` accepts, each once, in the
/// order they first appear. A line is `address perms offset dev inode [path]`; the path may
/// contain spaces and ends in ` (deleted)` when the file was replaced after mapping.
pub fn mapped_libraries(maps: &str, wanted: impl Fn(&Path) -> bool) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = Vec::new();
    for line in maps.lines() {
        let mut rest = line;
        let mut fields = 0;
        while fields < 5 {
            rest = rest.trim_start();
            let Some(end) = rest.find(char::is_whitespace) else {
                rest = "";
                break;
            };
            rest = &rest[end..];
            fields += 1;
        }
        let path = rest.trim();
        let path = path.strip_suffix(" (deleted)").unwrap_or(path);
        if fields < 5 || !path.starts_with('/') {
            continue;
        }
        let path = PathBuf::from(path);
        if wanted(&path) && !out.contains(&path) {
            out.push(path);
        }
    }
    out
}

/// Asks ONNX Runtime to load its TensorRT provider library (and with it the libnvinfer it
/// links) without building a session: `CreateTensorRTProviderOptions` and an
/// `UpdateTensorRTProviderOptions` with no keys, which loads the provider to parse them
/// (`UpdateProviderInfo_Tensorrt` in ONNX Runtime's provider bridge). Failures (a library
/// without TensorRT, a provider that cannot load) leave nothing mapped, which the caller sees.
fn load_tensorrt_provider() {
    let api = ort::api();
    let mut options: *mut ort::sys::OrtTensorRTProviderOptionsV2 = std::ptr::null_mut();
    // SAFETY: ONNX Runtime is loaded (see `Platform::detect`); the options are created,
    // updated with zero keys (the key and value arrays are never read) and released by the
    // same library, and every returned status is released.
    unsafe {
        let status = (api.CreateTensorRTProviderOptions)(&mut options);
        if !status.0.is_null() {
            (api.ReleaseStatus)(status.0);
            return;
        }
        if options.is_null() {
            return;
        }
        let none: [*const std::ffi::c_char; 0] = [];
        let status = (api.UpdateTensorRTProviderOptions)(options, none.as_ptr(), none.as_ptr(), 0);
        if !status.0.is_null() {
            (api.ReleaseStatus)(status.0);
        }
        (api.ReleaseTensorRTProviderOptions)(options);
    }
}

/// `getInferLibVersion` packs major·10000 + minor·100 + patch since TensorRT 10, and
/// major·1000 + minor·100 + patch before it.
fn decode_trt_version(v: i32) -> String {
    if v >= 10_000 {
        format!("{}.{}.{}", v / 10_000, (v / 100) % 100, v % 100)
    } else {
        format!("{}.{}.{}", v / 1000, (v / 100) % 10, v % 100)
    }
}

/// The GPU's model: from the NVIDIA driver's /proc entries on a discrete GPU, else the
/// device-tree model on a Jetson (its integrated GPU has no /proc/driver/nvidia/gpus entry).
pub fn gpu_name(device_id: i32) -> Option<String> {
    gpu_name_from(
        Path::new("/proc/driver/nvidia/gpus"),
        Path::new("/proc/device-tree/model"),
        device_id,
    )
}

fn gpu_name_from(gpus: &Path, device_tree_model: &Path, device_id: i32) -> Option<String> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(gpus)
        .ok()
        .map(|rd| rd.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    // Entries are PCI bus ids, which is the order CUDA enumerates by default.
    entries.sort();
    if let Some(dir) = entries.get(usize::try_from(device_id).ok()?) {
        if let Ok(text) = std::fs::read_to_string(dir.join("information")) {
            if let Some(model) = text
                .lines()
                .find_map(|l| l.strip_prefix("Model:"))
                .map(|m| m.trim().to_string())
                .filter(|m| !m.is_empty())
            {
                return Some(model);
            }
        }
    }
    std::fs::read(device_tree_model).ok().and_then(|b| {
        let s = String::from_utf8_lossy(&b)
            .trim_end_matches('\0')
            .trim()
            .to_string();
        (!s.is_empty()).then_some(s)
    })
}

/// min/opt/max shapes of one graph's dynamic inputs, in ONNX Runtime's
/// `name:AxBxC,name2:...` syntax.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Profile {
    /// `trt_profile_min_shapes`.
    pub min: String,
    /// `trt_profile_opt_shapes`.
    pub opt: String,
    /// `trt_profile_max_shapes`.
    pub max: String,
}

/// The profile of every graph of `bundle` with dynamic inputs, K from 1 to `k_max`.
///
/// A dynamic axis must be the candidate axis or one the contract fixes; anything else has no
/// size mowam could promise TensorRT, and is an error naming the input and axis.
pub fn profiles(bundle: &Bundle, k_max: usize) -> Result<BTreeMap<Role, Profile>, EngineError> {
    let mut out = BTreeMap::new();
    for (role, graph) in &bundle.graphs {
        let (mut min, mut opt, mut max) = (Vec::new(), Vec::new(), Vec::new());
        for input in &graph.signature.inputs {
            let Some(shape) = &input.shape else {
                return Err(EngineError::Config(format!(
                    "{}: input {} declares no rank, so TensorRT cannot be given a shape profile; re-export it with a declared shape",
                    graph.file, input.name
                )));
            };
            if shape.iter().all(|d| matches!(d, Dim::Fixed(_))) {
                continue;
            }
            let contract = contract_input_dims(*role, &input.name, &bundle.dims);
            let upstream = encoder_output_shape(bundle, &input.name);
            let mut lo = Vec::with_capacity(shape.len());
            let mut hi = Vec::with_capacity(shape.len());
            for (axis, dim) in shape.iter().enumerate() {
                let (a, b) = match dim {
                    Dim::Fixed(n) => (*n as usize, *n as usize),
                    _ => match contract.as_ref().and_then(|c| c.get(axis)) {
                        Some(ContractDim::Candidates) => (1, k_max),
                        Some(ContractDim::One) => (1, 1),
                        Some(ContractDim::Size(n)) => (*n, *n),
                        None => match upstream.as_ref().and_then(|u| u.get(axis)) {
                            Some(Dim::Fixed(n)) => (*n as usize, *n as usize),
                            // Encoder outputs are observation-level: their batch is 1.
                            _ if axis == 0 => (1, 1),
                            _ => {
                                return Err(EngineError::Config(format!(
                                    "{}: input {} axis {axis} is {dim}, which neither the bundle's dims nor the encoder fix; TensorRT needs a size for it. Re-export with that axis fixed",
                                    graph.file, input.name
                                )))
                            }
                        },
                    },
                };
                lo.push(a);
                hi.push(b);
            }
            let fmt = |dims: &[usize]| {
                format!(
                    "{}:{}",
                    input.name,
                    dims.iter()
                        .map(usize::to_string)
                        .collect::<Vec<_>>()
                        .join("x")
                )
            };
            min.push(fmt(&lo));
            // The largest K is the one that must not miss its deadline, so tune for it.
            opt.push(fmt(&hi));
            max.push(fmt(&hi));
        }
        if !min.is_empty() {
            out.insert(
                *role,
                Profile {
                    min: min.join(","),
                    opt: opt.join(","),
                    max: max.join(","),
                },
            );
        }
    }
    Ok(out)
}

fn encoder_output_shape(bundle: &Bundle, name: &str) -> Option<Vec<Dim>> {
    bundle
        .graph(Role::Encoder)?
        .signature
        .outputs
        .iter()
        .find(|o| o.name == name)?
        .shape
        .clone()
}

/// Everything an engine cache depends on, hashed into the cache folder's name.
pub fn cache_key(
    checksums: &[(String, String)],
    platform: &Platform,
    config: &TensorrtConfig,
) -> String {
    let mut text = String::from("mowam-tensorrt-cache 1\n");
    let mut files: Vec<&(String, String)> = checksums.iter().collect();
    files.sort();
    for (file, sha) in files {
        let _ = writeln!(text, "file {file} {sha}");
    }
    let _ = writeln!(text, "onnxruntime {}", platform.ort_version);
    let _ = writeln!(text, "tensorrt {}", platform.tensorrt_version);
    let _ = writeln!(text, "gpu {}", platform.gpu);
    let _ = writeln!(
        text,
        "precision fp16={} bf16={} int8={}",
        config.fp16, config.bf16, config.int8
    );
    let _ = writeln!(text, "candidates_max {}", config.candidates_max);
    let _ = writeln!(
        text,
        "builder_optimization_level {:?}",
        config.builder_optimization_level
    );
    let digest = Sha256::digest(text.as_bytes());
    digest[..8].iter().map(|b| format!("{b:02x}")).collect()
}

/// The timing cache depends on TensorRT and the GPU only, so it outlives model changes.
pub fn timing_cache_key(platform: &Platform) -> String {
    let digest = Sha256::digest(
        format!(
            "mowam-timing-cache 1\ntensorrt {}\ngpu {}\n",
            platform.tensorrt_version, platform.gpu
        )
        .as_bytes(),
    );
    digest[..8].iter().map(|b| format!("{b:02x}")).collect()
}

/// Where ONNX Runtime's TensorRT provider caches one graph's engines (see the module docs
/// for the naming this relies on).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GraphCache {
    /// The graph's role.
    pub role: Role,
    /// Its file in the bundle (the name sessions and messages use).
    pub file: String,
    /// `trt_engine_cache_prefix` of its session.
    pub prefix: String,
    /// Whether it has dynamic inputs, hence an explicit profile and a `.profile` file.
    pub dynamic: bool,
}

impl GraphCache {
    /// `<dir>/<prefix>_<hash>_<id>[_<precision>]_sm<cc>.engine`, for messages.
    pub fn engine_pattern(&self, dir: &Path) -> String {
        format!(
            "{}/{}_<hash>_<id>[_fp16|_int8]_sm<cc>.engine",
            dir.display(),
            self.prefix
        )
    }

    /// The engine files of this graph in `dir`, sorted.
    pub fn engine_files(&self, dir: &Path) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map(|rd| {
                rd.flatten()
                    .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
                    .filter_map(|e| e.file_name().into_string().ok())
                    .filter(|n| {
                        n.strip_suffix(".engine")
                            .is_some_and(|stem| is_engine_stem(stem, &self.prefix))
                    })
                    .map(|n| dir.join(n))
                    .collect()
            })
            .unwrap_or_default();
        files.sort();
        files
    }

    /// What of this graph's cache is missing in `dir`, or its engine files.
    pub fn check(&self, dir: &Path) -> Result<Vec<PathBuf>, String> {
        let engines = self.engine_files(dir);
        if engines.is_empty() {
            return Err(format!(
                "{} has no TensorRT engine ({} not found)",
                self.file,
                self.engine_pattern(dir)
            ));
        }
        if self.dynamic
            && !engines
                .iter()
                .any(|e| e.with_extension("profile").is_file())
        {
            return Err(format!(
                "{} has dynamic inputs but none of its engines ({}) has its shape profile next to it (the same name ending in .profile), so TensorRT would rebuild it",
                self.file,
                engines
                    .iter()
                    .map(|e| e.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        Ok(engines)
    }
}

/// Whether `stem` (an engine file name without `.engine`) is `<prefix>_<hash>_<id>` followed
/// by optional precision tags and a final `sm<cc>` tag, as ONNX Runtime names engines.
fn is_engine_stem(stem: &str, prefix: &str) -> bool {
    let Some(rest) = stem.strip_prefix(prefix).and_then(|r| r.strip_prefix('_')) else {
        return false;
    };
    let parts: Vec<&str> = rest.split('_').collect();
    let digits = |p: &str| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit());
    parts.len() >= 3
        && digits(parts[0])
        && digits(parts[1])
        && parts
            .last()
            .is_some_and(|p| p.starts_with("sm") && p.len() > 2)
        && parts[2..parts.len() - 1]
            .iter()
            .all(|p| !p.is_empty() && !digits(p))
}

/// `trt_engine_cache_prefix` for the graph file `file`.
fn cache_prefix(file: &str) -> String {
    file.trim_end_matches(".onnx").replace(['/', '\\'], "_")
}

/// The TensorRT plan for one bundle on this machine: where its engines live and how every
/// graph is built.
#[derive(Debug, Clone)]
pub struct EnginePlan {
    /// Key folder of the engines (`<cache root>/<key>`).
    pub dir: PathBuf,
    /// Timing cache folder (`<cache root>/timing-<key>`).
    pub timing_dir: PathBuf,
    /// The cache key.
    pub key: String,
    /// What the key was computed from, besides the bundle.
    pub platform: Platform,
    /// Profiles of graphs with dynamic inputs.
    pub profiles: BTreeMap<Role, Profile>,
    /// The settings the plan was made from.
    pub config: TensorrtConfig,
    /// The bundle folder (for the `engines build` command in messages).
    pub bundle_dir: PathBuf,
    /// Where each graph's engines are cached, in role order.
    pub graphs: Vec<GraphCache>,
}

/// Layout of the marker: 2 records the graphs and their prefixes, and is only trusted
/// together with their engine files (`bundle`, `tensorrt_source` and `engines` in it are
/// informational).
const MARKER_FORMAT: &str = "2";

impl EnginePlan {
    /// Plans the engines of `bundle` for `platform`.
    pub fn new(
        bundle: &Bundle,
        platform: Platform,
        config: &TensorrtConfig,
    ) -> Result<Self, EngineError> {
        config.validate()?;
        let key = cache_key(&bundle.verified, &platform, config);
        let root = config.cache_root();
        let profiles = profiles(bundle, config.candidates_max)?;
        let graphs = bundle
            .graphs
            .values()
            .map(|g| GraphCache {
                role: g.role,
                file: g.file.clone(),
                prefix: cache_prefix(&g.file),
                dynamic: profiles.contains_key(&g.role),
            })
            .collect();
        Ok(Self {
            dir: root.join(&key),
            timing_dir: root.join(format!("timing-{}", timing_cache_key(&platform))),
            key,
            profiles,
            platform,
            config: config.clone(),
            bundle_dir: bundle.dir.clone(),
            graphs,
        })
    }

    /// `<timing folder>/TensorrtExecutionProvider_cache_sm<cc>.timing` when timing caches are
    /// on (shared by every graph; it only speeds builds up, so "built" never requires it).
    pub fn timing_cache_pattern(&self) -> Option<String> {
        self.config.timing_cache.then(|| {
            format!(
                "{}/TensorrtExecutionProvider_cache_sm<cc>.timing",
                self.timing_dir.display()
            )
        })
    }

    /// The `engines build` command that builds this plan's engines (to run with the same
    /// `--config` and provider settings).
    pub fn build_command(&self) -> String {
        format!(
            "mowam-run engines build --model {} --candidates-max {}",
            self.bundle_dir.display(),
            self.config.candidates_max
        )
    }

    /// Whether `engines build` (or an allowed build) completed for this key: the marker
    /// records this plan and every graph's engine files are there. See
    /// [`EnginePlan::not_built_reason`] for what is missing.
    pub fn is_built(&self) -> bool {
        self.not_built_reason().is_none()
    }

    /// Why this key folder does not count as built (naming the graph whose engine files are
    /// missing, and the command that builds them), or `None` when it does.
    pub fn not_built_reason(&self) -> Option<String> {
        let marker = self.dir.join(BUILT_MARKER);
        let text = match std::fs::read_to_string(&marker) {
            Ok(t) => t,
            Err(_) => {
                return Some(format!(
                    "{} has never been marked built (no {}); run `{}` with the same --config and provider settings",
                    self.dir.display(),
                    BUILT_MARKER,
                    self.build_command()
                ))
            }
        };
        if let Some(why) = self.marker_mismatch(&text) {
            return Some(format!(
                "its marker {} {why}; run `{}` with the same --config and provider settings",
                marker.display(),
                self.build_command()
            ));
        }
        let missing: Vec<String> = self
            .graphs
            .iter()
            .filter_map(|g| g.check(&self.dir).err())
            .collect();
        if missing.is_empty() {
            None
        } else {
            Some(format!(
                "{}; ONNX Runtime's TensorRT provider would silently build what is missing at start-up (minutes on a Jetson). Run `{}` with the same --config and provider settings",
                missing.join("; "),
                self.build_command()
            ))
        }
    }

    /// Creates the cache folders.
    pub fn create_dirs(&self) -> Result<(), EngineError> {
        for d in [&self.dir, &self.timing_dir] {
            std::fs::create_dir_all(d).map_err(|e| {
                EngineError::Config(format!(
                    "cannot create the TensorRT cache folder {}: {e}; set [runtime.tensorrt] cache_dir to a writable folder on persistent storage",
                    d.display()
                ))
            })?;
        }
        Ok(())
    }

    /// The fields of the marker that must match this plan.
    fn marker_fields(&self) -> Vec<(&'static str, String)> {
        vec![
            ("format", MARKER_FORMAT.to_string()),
            ("key", format!("{:?}", self.key)),
            ("onnxruntime", format!("{:?}", self.platform.ort_version)),
            ("tensorrt", format!("{:?}", self.platform.tensorrt_version)),
            ("gpu", format!("{:?}", self.platform.gpu)),
            ("fp16", self.config.fp16.to_string()),
            ("bf16", self.config.bf16.to_string()),
            ("int8", self.config.int8.to_string()),
            ("candidates_max", self.config.candidates_max.to_string()),
            (
                "graphs",
                format!(
                    "{:?}",
                    self.graphs
                        .iter()
                        .map(|g| format!("{}={}", g.file, g.prefix))
                        .collect::<Vec<_>>()
                        .join(",")
                ),
            ),
        ]
    }

    /// How a marker's text differs from this plan, if it does.
    fn marker_mismatch(&self, text: &str) -> Option<String> {
        let recorded: BTreeMap<&str, &str> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .filter_map(|l| l.split_once('='))
            .map(|(k, v)| (k.trim(), v.trim()))
            .collect();
        self.marker_fields()
            .into_iter()
            .find_map(|(field, want)| match recorded.get(field) {
                Some(got) if *got == want => None,
                Some(got) => Some(format!(
                    "records {field} = {got} where this plan has {want} (written for other settings or by another mowam)"
                )),
                None => Some(format!(
                    "does not record {field} (written by an older mowam, which did not check the engine files)"
                )),
            })
    }

    /// Records that every engine of the bundle is built, with what the key was made of —
    /// after checking it is true. `stages` is each session's (graph file, provider it runs
    /// on, fallback reason), as [`crate::policy::Policy::providers`] gives them; every stage
    /// listed must run on TensorRT without a fallback, and every graph of the plan must have
    /// its engine files in the key folder (and, when a libnvinfer is loaded, it must be the
    /// TensorRT version the key was made with). Otherwise nothing is written and the error
    /// says which graph and why.
    pub fn mark_built_checked(
        &self,
        bundle: &Bundle,
        stages: &[(String, Provider, Option<String>)],
    ) -> Result<(), EngineError> {
        let refuse = |reason: String| EngineError::ProviderUnavailable {
            provider: Provider::Tensorrt,
            reason: format!(
                "the engines in {} are not marked built: {reason}",
                self.dir.display()
            ),
            can_fall_back: false,
        };
        for (graph, provider, fallback) in stages {
            if let Some(why) = fallback {
                return Err(refuse(format!(
                    "{graph} fell back to {provider} ({why}); engines count as built only when every graph runs on TensorRT"
                )));
            }
            if *provider != Provider::Tensorrt {
                return Err(refuse(format!("{graph} runs on {provider}, not tensorrt")));
            }
        }
        if !stages.is_empty() {
            if let Some(g) = self
                .graphs
                .iter()
                .find(|g| !stages.iter().any(|(graph, _, _)| *graph == g.file))
            {
                return Err(refuse(format!(
                    "no session was built for {}, so nothing shows its engine was",
                    g.file
                )));
            }
        }
        let mut engines = Vec::new();
        let mut missing = Vec::new();
        for g in &self.graphs {
            match g.check(&self.dir) {
                Ok(files) => engines.extend(files),
                Err(why) => missing.push(why),
            }
        }
        if !missing.is_empty() {
            return Err(refuse(format!(
                "{}. ONNX Runtime's TensorRT provider wrote no such file; if TensorRT took none of the graph's nodes there is no engine to build (`mowam-run --log ort=trace engines build …` shows the provider's reasons)",
                missing.join("; ")
            )));
        }
        if let Some((loaded, path)) = loaded_tensorrt() {
            if loaded != self.platform.tensorrt_version {
                return Err(refuse(format!(
                    "the key was made for TensorRT {} ({}), but ONNX Runtime's TensorRT provider loaded TensorRT {loaded} from {}",
                    self.platform.tensorrt_version,
                    self.platform.tensorrt_source,
                    path.display()
                )));
            }
        }
        let mut s = String::new();
        let _ = writeln!(s, "# Written by mowam when these engines were built; `is_built` also checks that every graph's engine files below are still here.");
        for (field, value) in self.marker_fields() {
            let _ = writeln!(s, "{field} = {value}");
        }
        let _ = writeln!(s, "bundle = {:?}", bundle.dir.display().to_string());
        let _ = writeln!(s, "tensorrt_source = {:?}", self.platform.tensorrt_source);
        let _ = writeln!(
            s,
            "engines = {:?}",
            engines
                .iter()
                .filter_map(|e| e.file_name().map(|n| n.to_string_lossy().into_owned()))
                .collect::<Vec<_>>()
                .join(",")
        );
        std::fs::write(self.dir.join(BUILT_MARKER), s).map_err(|e| {
            EngineError::Config(format!(
                "cannot write {}: {e}",
                self.dir.join(BUILT_MARKER).display()
            ))
        })
    }

    /// The TensorRT options for the graph of `role` (file `file`).
    pub fn graph_options(&self, role: Role, file: &str) -> GraphOptions {
        GraphOptions {
            cache_dir: self.dir.clone(),
            timing_dir: self.config.timing_cache.then(|| self.timing_dir.clone()),
            prefix: cache_prefix(file),
            profile: self.profiles.get(&role).cloned(),
            fp16: self.config.fp16,
            bf16: self.config.bf16,
            int8: self.config.int8,
            builder_optimization_level: self.config.builder_optimization_level,
            max_workspace_bytes: self.config.max_workspace_bytes,
        }
    }
}

/// TensorRT options of one graph's session.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphOptions {
    /// `trt_engine_cache_path`.
    pub cache_dir: PathBuf,
    /// `trt_timing_cache_path`, when timing caches are on.
    pub timing_dir: Option<PathBuf>,
    /// `trt_engine_cache_prefix`: the graph's name, so engines are recognisable on disk.
    pub prefix: String,
    /// Explicit shape profile, when the graph has dynamic inputs.
    pub profile: Option<Profile>,
    /// `trt_fp16_enable`.
    pub fp16: bool,
    /// `trt_bf16_enable`.
    pub bf16: bool,
    /// `trt_int8_enable`.
    pub int8: bool,
    /// `trt_builder_optimization_level`.
    pub builder_optimization_level: Option<u8>,
    /// `trt_max_workspace_size`.
    pub max_workspace_bytes: Option<usize>,
}

impl GraphOptions {
    /// The TensorRT provider options these settings send, in order, as ONNX Runtime's keys
    /// and values.
    ///
    /// ONNX Runtime rejects a key it does not know ("Unknown provider option", from
    /// `ProviderOptionsParser::Parse`), and keys were added over releases. Every key sent
    /// unconditionally is one ONNX Runtime 1.19's TensorRT provider knows (its
    /// `tensorrt_execution_provider_info.cc`); a newer key is sent only when its setting is
    /// on: `trt_bf16_enable` (onnxruntime PR #24743, after 1.22) only with bf16, so an older
    /// provider fails only a configuration that asks for bf16, naming the key.
    pub fn provider_options(&self) -> Vec<(&'static str, String)> {
        let flag = |on: bool| if on { "1" } else { "0" }.to_string();
        let mut o = vec![
            ("trt_engine_cache_enable", flag(true)),
            (
                "trt_engine_cache_path",
                self.cache_dir.display().to_string(),
            ),
            ("trt_engine_cache_prefix", self.prefix.clone()),
            ("trt_fp16_enable", flag(self.fp16)),
            ("trt_int8_enable", flag(self.int8)),
        ];
        if self.bf16 {
            o.push(("trt_bf16_enable", flag(true)));
        }
        if let Some(t) = &self.timing_dir {
            o.push(("trt_timing_cache_enable", flag(true)));
            o.push(("trt_timing_cache_path", t.display().to_string()));
        }
        if let Some(p) = &self.profile {
            o.push(("trt_profile_min_shapes", p.min.clone()));
            o.push(("trt_profile_opt_shapes", p.opt.clone()));
            o.push(("trt_profile_max_shapes", p.max.clone()));
        }
        if let Some(l) = self.builder_optimization_level {
            o.push(("trt_builder_optimization_level", l.to_string()));
        }
        if let Some(w) = self.max_workspace_bytes {
            o.push(("trt_max_workspace_size", w.to_string()));
        }
        o
    }

    /// The TensorRT execution provider with these options
    /// ([`GraphOptions::provider_options`], exactly).
    pub fn apply(&self, mut ep: ort::ep::TensorRT) -> ort::ep::TensorRT {
        for (key, value) in self.provider_options() {
            ep = ep.with_arbitrary_config(key, value);
        }
        ep
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Bundle {
        Bundle::open(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/mowam-tiny")).unwrap()
    }

    fn platform() -> Platform {
        Platform {
            ort_version: "1.31.1".into(),
            tensorrt_version: "10.3.0".into(),
            tensorrt_source: "test".into(),
            gpu: "Orin (nvgpu)".into(),
        }
    }

    /// A plan for the tiny bundle in a fresh cache root.
    fn plan_in(dir: &Path, b: &Bundle) -> EnginePlan {
        let cfg = TensorrtConfig {
            cache_dir: Some(dir.to_path_buf()),
            fp16: true,
            ..TensorrtConfig::default()
        };
        let plan = EnginePlan::new(b, platform(), &cfg).unwrap();
        plan.create_dirs().unwrap();
        plan
    }

    /// Writes what ONNX Runtime's TensorRT provider writes for each graph (an engine, and its
    /// profile for a graph with dynamic inputs), named as it names them.
    fn write_engines(plan: &EnginePlan) {
        for (i, g) in plan.graphs.iter().enumerate() {
            let stem = format!(
                "{}_{}_{i}_fp16_sm87",
                g.prefix,
                2068723788287043730u64 + i as u64
            );
            std::fs::write(plan.dir.join(format!("{stem}.engine")), b"engine").unwrap();
            if g.dynamic {
                std::fs::write(plan.dir.join(format!("{stem}.profile")), b"profile").unwrap();
            }
        }
    }

    fn on_tensorrt(plan: &EnginePlan) -> Vec<(String, Provider, Option<String>)> {
        plan.graphs
            .iter()
            .map(|g| (g.file.clone(), Provider::Tensorrt, None))
            .collect()
    }

    #[test]
    fn profiles_cover_every_dynamic_input_from_one_to_k_max() {
        let p = profiles(&tiny(), 8).unwrap();
        let d = &p[&Role::Denoiser];
        assert_eq!(d.min, "x_action:1x32x7,x_motion:1x32x1x10,t:1");
        assert_eq!(d.opt, "x_action:8x32x7,x_motion:8x32x1x10,t:8");
        assert_eq!(d.max, d.opt);
        let v = &p[&Role::Verifier];
        assert_eq!(v.min, "motion:1x32x1x10");
        assert_eq!(v.max, "motion:8x32x1x10");
        // The encoder's inputs are all fixed: it needs no profile.
        assert!(!p.contains_key(&Role::Encoder));
        assert_eq!(
            profiles(&tiny(), 3).unwrap()[&Role::Denoiser].max,
            "x_action:3x32x7,x_motion:3x32x1x10,t:3"
        );
    }

    #[test]
    fn the_cache_key_changes_with_every_component() {
        let files = vec![
            ("encoder.onnx".to_string(), "aa".to_string()),
            ("denoiser.onnx".to_string(), "bb".to_string()),
        ];
        let cfg = TensorrtConfig::default();
        let base = cache_key(&files, &platform(), &cfg);
        assert_eq!(base.len(), 16);
        // Order of the checksum list does not matter; content does.
        let mut reversed = files.clone();
        reversed.reverse();
        assert_eq!(cache_key(&reversed, &platform(), &cfg), base);
        let mut other_model = files.clone();
        other_model[1].1 = "bc".into();
        let mut p_ort = platform();
        p_ort.ort_version = "1.24.4".into();
        let mut p_trt = platform();
        p_trt.tensorrt_version = "10.13.0".into();
        let mut p_gpu = platform();
        p_gpu.gpu = "NVIDIA Thor".into();
        let fp16 = TensorrtConfig {
            fp16: true,
            ..cfg.clone()
        };
        let k4 = TensorrtConfig {
            candidates_max: 4,
            ..cfg.clone()
        };
        let variants = [
            cache_key(&other_model, &platform(), &cfg),
            cache_key(&files, &p_ort, &cfg),
            cache_key(&files, &p_trt, &cfg),
            cache_key(&files, &p_gpu, &cfg),
            cache_key(&files, &platform(), &fp16),
            cache_key(&files, &platform(), &k4),
        ];
        for (i, v) in variants.iter().enumerate() {
            assert_ne!(v, &base, "variant {i} kept the key");
        }
        // The timing cache follows TensorRT and the GPU, not the model or ONNX Runtime.
        assert_eq!(timing_cache_key(&platform()), timing_cache_key(&p_ort));
        assert_ne!(timing_cache_key(&platform()), timing_cache_key(&p_trt));
        assert_ne!(timing_cache_key(&platform()), timing_cache_key(&p_gpu));
    }

    #[test]
    fn a_plan_keys_the_folder_and_names_each_graph() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = TensorrtConfig {
            cache_dir: Some(dir.path().to_path_buf()),
            fp16: true,
            ..TensorrtConfig::default()
        };
        let b = tiny();
        let plan = EnginePlan::new(&b, platform(), &cfg).unwrap();
        assert_eq!(plan.dir, dir.path().join(&plan.key));
        assert!(!plan.is_built());
        plan.create_dirs().unwrap();
        // No engine files: the marker is not written.
        assert!(plan.mark_built_checked(&b, &on_tensorrt(&plan)).is_err());
        assert!(!plan.dir.join(BUILT_MARKER).exists());
        write_engines(&plan);
        plan.mark_built_checked(&b, &on_tensorrt(&plan)).unwrap();
        assert!(plan.is_built(), "{:?}", plan.not_built_reason());
        assert_eq!(
            plan.graphs
                .iter()
                .map(|g| (g.file.as_str(), g.prefix.as_str(), g.dynamic))
                .collect::<Vec<_>>(),
            [
                ("encoder.onnx", "encoder", false),
                ("denoiser.onnx", "denoiser", true),
                ("verifier.onnx", "verifier", true)
            ]
        );
        let g = plan.graph_options(Role::Denoiser, "denoiser.onnx");
        assert_eq!(g.prefix, "denoiser");
        assert!(g.fp16 && !g.bf16 && !g.int8);
        assert_eq!(g.timing_dir.as_deref(), Some(plan.timing_dir.as_path()));
        assert_eq!(
            g.profile.unwrap().min,
            "x_action:1x32x7,x_motion:1x32x1x10,t:1"
        );
        assert!(plan
            .graph_options(Role::Encoder, "encoder.onnx")
            .profile
            .is_none());
        let bad = TensorrtConfig {
            candidates_max: 0,
            ..TensorrtConfig::default()
        };
        assert!(EnginePlan::new(&b, platform(), &bad)
            .unwrap_err()
            .to_string()
            .contains("candidates_max"));
    }

    #[test]
    fn gpu_names_come_from_the_driver_then_the_device_tree() {
        let dir = tempfile::tempdir().unwrap();
        let gpus = dir.path().join("gpus");
        std::fs::create_dir_all(gpus.join("0000:01:00.0")).unwrap();
        std::fs::write(
            gpus.join("0000:01:00.0/information"),
            "Model: \t\t NVIDIA H100 80GB HBM3\nIRQ: 1\n",
        )
        .unwrap();
        let dt = dir.path().join("model");
        std::fs::write(&dt, b"NVIDIA Jetson AGX Orin Developer Kit\0").unwrap();
        assert_eq!(
            gpu_name_from(&gpus, &dt, 0).as_deref(),
            Some("NVIDIA H100 80GB HBM3")
        );
        assert_eq!(
            gpu_name_from(&dir.path().join("none"), &dt, 0).as_deref(),
            Some("NVIDIA Jetson AGX Orin Developer Kit")
        );
        assert_eq!(gpu_name_from(&gpus, &dir.path().join("none"), 1), None);
    }

    #[test]
    fn tensorrt_versions_decode() {
        assert_eq!(decode_trt_version(100300), "10.3.0");
        assert_eq!(decode_trt_version(101301), "10.13.1");
        assert_eq!(decode_trt_version(8601), "8.6.1");
    }

    #[test]
    fn built_needs_the_marker_and_every_graphs_engine_files() {
        let dir = tempfile::tempdir().unwrap();
        let b = tiny();
        let plan = plan_in(dir.path(), &b);
        let reason = plan.not_built_reason().unwrap();
        assert!(reason.contains("never been marked built"), "{reason}");
        assert!(
            reason.contains(&format!(
                "mowam-run engines build --model {} --candidates-max 8",
                b.dir.display()
            )),
            "{reason}"
        );
        write_engines(&plan);
        plan.mark_built_checked(&b, &on_tensorrt(&plan)).unwrap();
        assert!(plan.is_built(), "{:?}", plan.not_built_reason());
        let marker = std::fs::read_to_string(plan.dir.join(BUILT_MARKER)).unwrap();
        assert!(
            marker.contains("denoiser_2068723788287043731_1_fp16_sm87.engine"),
            "{marker}"
        );

        // The denoiser's engine goes missing (a cleaned cache, a copied marker): not built,
        // and the reason names that graph, where its engine should be and what to run.
        let engine = plan.graphs[1].engine_files(&plan.dir).remove(0);
        std::fs::remove_file(&engine).unwrap();
        assert!(!plan.is_built());
        let reason = plan.not_built_reason().unwrap();
        assert!(
            reason.starts_with("denoiser.onnx has no TensorRT engine"),
            "{reason}"
        );
        assert!(reason.contains("denoiser_<hash>_<id>"), "{reason}");
        assert!(
            !reason.contains("encoder.onnx") && !reason.contains("verifier.onnx"),
            "{reason}"
        );
        assert!(
            reason.contains("mowam-run engines build --model"),
            "{reason}"
        );

        // An engine without its profile is rebuilt by TensorRT when the graph is dynamic.
        std::fs::write(&engine, b"engine").unwrap();
        assert!(plan.is_built());
        std::fs::remove_file(engine.with_extension("profile")).unwrap();
        let reason = plan.not_built_reason().unwrap();
        assert!(
            reason.contains("denoiser.onnx has dynamic inputs"),
            "{reason}"
        );
        // The encoder has fixed inputs: its engine needs no profile.
        assert!(plan.graphs[0].check(&plan.dir).is_ok());
    }

    #[test]
    fn a_marker_that_does_not_record_this_plan_is_not_built() {
        let dir = tempfile::tempdir().unwrap();
        let b = tiny();
        let plan = plan_in(dir.path(), &b);
        write_engines(&plan);
        // What an older mowam wrote: no format, no graphs, no check of the files.
        std::fs::write(
            plan.dir.join(BUILT_MARKER),
            format!("key = {:?}\nfp16 = true\n", plan.key),
        )
        .unwrap();
        let reason = plan.not_built_reason().unwrap();
        assert!(reason.contains("does not record format"), "{reason}");
        plan.mark_built_checked(&b, &[]).unwrap();
        assert!(plan.is_built());
        let marker = plan.dir.join(BUILT_MARKER);
        let text = std::fs::read_to_string(&marker).unwrap();
        std::fs::write(&marker, text.replace("fp16 = true", "fp16 = false")).unwrap();
        let reason = plan.not_built_reason().unwrap();
        assert!(
            reason.contains("records fp16 = false where this plan has true"),
            "{reason}"
        );
        // The bundle's folder is informational: a moved bundle keeps its engines.
        std::fs::write(
            &marker,
            text.replace(&b.dir.display().to_string(), "/elsewhere"),
        )
        .unwrap();
        assert!(plan.is_built(), "{:?}", plan.not_built_reason());
    }

    #[test]
    fn marking_built_refuses_a_fallback_another_provider_and_missing_files() {
        let dir = tempfile::tempdir().unwrap();
        let b = tiny();
        let plan = plan_in(dir.path(), &b);
        write_engines(&plan);
        let marker = plan.dir.join(BUILT_MARKER);
        let mut stages = on_tensorrt(&plan);
        stages[1] = (
            "denoiser.onnx".into(),
            Provider::Cpu,
            Some("TensorrtExecutionProvider failed".into()),
        );
        let e = plan.mark_built_checked(&b, &stages).unwrap_err();
        assert_eq!(e.exit_code(), 4);
        let e = e.to_string();
        assert!(
            e.contains("denoiser.onnx fell back to cpu (TensorrtExecutionProvider failed)"),
            "{e}"
        );
        assert!(!marker.exists());
        stages[1].2 = None;
        let e = plan
            .mark_built_checked(&b, &stages)
            .unwrap_err()
            .to_string();
        assert!(e.contains("denoiser.onnx runs on cpu, not tensorrt"), "{e}");
        let e = plan
            .mark_built_checked(&b, &on_tensorrt(&plan)[..2])
            .unwrap_err()
            .to_string();
        assert!(e.contains("no session was built for verifier.onnx"), "{e}");
        assert!(!marker.exists());
        // Every stage on TensorRT, but the verifier's engine is not there.
        for f in plan.graphs[2].engine_files(&plan.dir) {
            std::fs::remove_file(f).unwrap();
        }
        let e = plan
            .mark_built_checked(&b, &on_tensorrt(&plan))
            .unwrap_err()
            .to_string();
        assert!(e.contains("verifier.onnx has no TensorRT engine"), "{e}");
        assert!(!marker.exists());
    }

    #[test]
    fn engine_files_are_recognised_by_the_providers_naming() {
        for (stem, ok) in [
            ("denoiser_2068723788287043730_0_sm87", true),
            ("denoiser_2068723788287043730_12_fp16_sm89", true),
            ("denoiser_229366337926929018_0_fp16_int8_sm80+", true),
            // Another graph whose name starts with this one's.
            ("denoiser_2_2068723788287043730_0_sm87", false),
            ("denoiser_v2_2068723788287043730_0_sm87", false),
            ("denoiser_2068723788287043730_sm87", false),
            ("denoiser_2068723788287043730_0_fp16", false),
            ("denoiser", false),
            ("TensorrtExecutionProvider_cache_sm87", false),
            (
                "TensorrtExecutionProvider_TRTKernel_graph_main_1_0_0_sm86",
                false,
            ),
        ] {
            assert_eq!(is_engine_stem(stem, "denoiser"), ok, "{stem}");
        }
        let dir = tempfile::tempdir().unwrap();
        for name in [
            "denoiser_11_0_sm87.engine",
            "denoiser_11_0_sm87.profile",
            "denoiser_11_1_sm87.engine.encrypted",
            "denoiser_v2_11_0_sm87.engine",
            "encoder_12_0_sm87.engine",
        ] {
            std::fs::write(dir.path().join(name), b"x").unwrap();
        }
        let g = GraphCache {
            role: Role::Denoiser,
            file: "denoiser.onnx".into(),
            prefix: "denoiser".into(),
            dynamic: true,
        };
        assert_eq!(
            g.engine_files(dir.path()),
            [dir.path().join("denoiser_11_0_sm87.engine")]
        );
        assert!(g.check(dir.path()).is_ok());
        assert!(g.check(&dir.path().join("absent")).is_err());
    }

    /// The TensorRT provider options ONNX Runtime 1.19 knows
    /// (onnxruntime/core/providers/tensorrt/tensorrt_execution_provider_info.cc); an option
    /// outside this list fails session creation on an older provider.
    const ORT_1_19_TENSORRT_KEYS: &[&str] = &[
        "device_id",
        "has_user_compute_stream",
        "user_compute_stream",
        "trt_max_partition_iterations",
        "trt_min_subgraph_size",
        "trt_max_workspace_size",
        "trt_fp16_enable",
        "trt_int8_enable",
        "trt_int8_calibration_table_name",
        "trt_int8_use_native_calibration_table",
        "trt_dla_enable",
        "trt_dla_core",
        "trt_dump_subgraphs",
        "trt_engine_cache_enable",
        "trt_engine_cache_path",
        "trt_weight_stripped_engine_enable",
        "trt_onnx_model_folder_path",
        "trt_engine_cache_prefix",
        "trt_engine_decryption_enable",
        "trt_engine_decryption_lib_path",
        "trt_force_sequential_engine_build",
        "trt_context_memory_sharing_enable",
        "trt_layer_norm_fp32_fallback",
        "trt_timing_cache_enable",
        "trt_timing_cache_path",
        "trt_force_timing_cache",
        "trt_detailed_build_log",
        "trt_build_heuristics_enable",
        "trt_sparsity_enable",
        "trt_builder_optimization_level",
        "trt_auxiliary_streams",
        "trt_tactic_sources",
        "trt_extra_plugin_lib_paths",
        "trt_profile_min_shapes",
        "trt_profile_max_shapes",
        "trt_profile_opt_shapes",
        "trt_cuda_graph_enable",
        "trt_ep_context_embed_mode",
        "trt_ep_context_file_path",
        "trt_dump_ep_context_model",
        "trt_engine_hw_compatible",
        "trt_onnx_bytestream",
        "trt_onnx_bytestream_size",
    ];

    #[test]
    fn bf16_is_sent_only_when_on_and_every_other_key_is_known_to_ort_1_19() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = TensorrtConfig {
            cache_dir: Some(dir.path().to_path_buf()),
            fp16: true,
            int8: true,
            builder_optimization_level: Some(3),
            max_workspace_bytes: Some(1 << 30),
            ..TensorrtConfig::default()
        };
        let plan = EnginePlan::new(&tiny(), platform(), &cfg).unwrap();
        let g = plan.graph_options(Role::Denoiser, "denoiser.onnx");
        let keys: Vec<&str> = g.provider_options().iter().map(|(k, _)| *k).collect();
        assert!(!keys.contains(&"trt_bf16_enable"), "{keys:?}");
        for k in &keys {
            assert!(
                ORT_1_19_TENSORRT_KEYS.contains(k),
                "{k} is newer than ONNX Runtime 1.19"
            );
        }
        for k in [
            "trt_engine_cache_prefix",
            "trt_timing_cache_path",
            "trt_profile_max_shapes",
            "trt_builder_optimization_level",
            "trt_max_workspace_size",
        ] {
            assert!(keys.contains(&k), "{k} missing from {keys:?}");
        }
        // What reaches ONNX Runtime is exactly that list (ort adds nothing of its own).
        let sent = format!("{:?}", g.apply(ort::ep::TensorRT::default()));
        assert!(!sent.contains("trt_bf16_enable"), "{sent}");
        assert!(sent.contains("\"trt_fp16_enable\": \"1\""), "{sent}");
        assert!(
            sent.contains("\"trt_engine_cache_prefix\": \"denoiser\""),
            "{sent}"
        );
        let bf16 = GraphOptions { bf16: true, ..g };
        let extra: Vec<(&str, String)> = bf16
            .provider_options()
            .into_iter()
            .filter(|(k, _)| !ORT_1_19_TENSORRT_KEYS.contains(k))
            .collect();
        assert_eq!(extra, [("trt_bf16_enable", "1".to_string())]);
        assert!(format!("{:?}", bf16.apply(ort::ep::TensorRT::default()))
            .contains("\"trt_bf16_enable\": \"1\""));
    }

    #[test]
    fn mapped_libnvinfer_is_read_from_proc_maps_lines() {
        let maps = "\
55d0c0a00000-55d0c0a21000 r--p 00000000 103:02 2097321                   /usr/bin/mowam-run
55d0c1e1f000-55d0c1e40000 rw-p 00000000 00:00 0                          [heap]
7f0a10000000-7f0a10021000 rw-p 00000000 00:00 0 
7f0a20000000-7f0a21000000 r--p 00000000 103:02 3145812                   /opt/venv/lib/python3.10/site-packages/tensorrt_libs/libnvinfer.so.10
7f0a21000000-7f0a2a000000 r-xp 01000000 103:02 3145812                   /opt/venv/lib/python3.10/site-packages/tensorrt_libs/libnvinfer.so.10
7f0a2a000000-7f0a2b000000 r--p 00000000 103:02 3145813                   /opt/venv/lib/python3.10/site-packages/tensorrt_libs/libnvinfer_builder_resource.so.10.3.0
7f0a2b000000-7f0a2b100000 r-xp 00000000 103:02 3145814                   /usr/lib/aarch64-linux-gnu/libnvinfer_plugin.so.10.3.0
7f0a2c000000-7f0a2c100000 r-xp 00000000 103:02 3145815                   /home/robot/My Libs/libnvinfer.so.10.3.0 (deleted)
7f0a2d000000-7f0a2d100000 r-xp 00000000 103:02 3145816                   /usr/lib/libonnxruntime_providers_tensorrt.so
7ffd1e5f0000-7ffd1e5f2000 r-xp 00000000 00:00 0                          [vdso]
";
        assert_eq!(
            mapped_libraries(maps, is_libnvinfer),
            [
                PathBuf::from(
                    "/opt/venv/lib/python3.10/site-packages/tensorrt_libs/libnvinfer.so.10"
                ),
                PathBuf::from("/home/robot/My Libs/libnvinfer.so.10.3.0"),
            ]
        );
        assert_eq!(
            mapped_libraries(maps, |p| p
                .ends_with("libonnxruntime_providers_tensorrt.so")),
            [PathBuf::from(
                "/usr/lib/libonnxruntime_providers_tensorrt.so"
            )]
        );
        assert!(mapped_libraries("", is_libnvinfer).is_empty());
        assert!(mapped_libraries("garbage\n7f-8f r-xp 0 0:0\n", |_| true).is_empty());
        assert!(is_libnvinfer(Path::new("/x/libnvinfer.so")));
        assert!(!is_libnvinfer(Path::new("/x/libnvinfer_lean.so.10")));
        assert!(!is_libnvinfer(Path::new("/x/libnvinfer_dispatch.so.10")));
    }
}
