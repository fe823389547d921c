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

use std::{
    collections::BTreeMap,
    fmt::Write as _,
    path::{Path, PathBuf},
};

use serde::Deserialize;
use sha2::{Digest, Sha256};

use super::EngineError;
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
    /// GPU model name, or `unknown`.
    pub gpu: String,
}

impl Platform {
    /// Reads the TensorRT version and GPU name of this machine.
    pub fn detect(ort_version: &str, device_id: i32) -> Self {
        Self {
            ort_version: ort_version.to_string(),
            tensorrt_version: tensorrt_version().unwrap_or_else(|| "unknown".into()),
            gpu: gpu_name(device_id).unwrap_or_else(|| "unknown".into()),
        }
    }
}

/// TensorRT's version from `getInferLibVersion` in libnvinfer, if the library can be opened.
pub fn tensorrt_version() -> Option<String> {
    for name in ["libnvinfer.so.10", "libnvinfer.so.8", "libnvinfer.so"] {
        // SAFETY: libnvinfer's initialisers only register TensorRT's own globals; we open it
        // to read one integer and keep it open (ONNX Runtime's TensorRT provider loads it too).
        let Ok(lib) = (unsafe { libloading::Library::new(name) }) else {
            continue;
        };
        // SAFETY: `int32_t getInferLibVersion()` is TensorRT's stable C entry point.
        let version = unsafe {
            lib.get::<unsafe extern "C" fn() -> i32>(b"getInferLibVersion")
                .ok()
                .map(|f| f())
        };
        std::mem::forget(lib);
        if let Some(v) = version {
            return Some(decode_trt_version(v));
        }
    }
    None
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
}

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
        Ok(Self {
            dir: root.join(&key),
            timing_dir: root.join(format!("timing-{}", timing_cache_key(&platform))),
            key,
            profiles: profiles(bundle, config.candidates_max)?,
            platform,
            config: config.clone(),
        })
    }

    /// Whether `engines build` (or an allowed build) completed for this key.
    pub fn is_built(&self) -> bool {
        self.dir.join(BUILT_MARKER).is_file()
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

    /// Records that every engine of the bundle is built, with what the key was made of.
    pub fn mark_built(&self, bundle: &Bundle) -> Result<(), EngineError> {
        let mut s = String::new();
        let _ = writeln!(s, "# Written by mowam when these engines were built.");
        let _ = writeln!(s, "key = {:?}", self.key);
        let _ = writeln!(s, "bundle = {:?}", bundle.dir.display().to_string());
        let _ = writeln!(s, "onnxruntime = {:?}", self.platform.ort_version);
        let _ = writeln!(s, "tensorrt = {:?}", self.platform.tensorrt_version);
        let _ = writeln!(s, "gpu = {:?}", self.platform.gpu);
        let _ = writeln!(s, "fp16 = {}", self.config.fp16);
        let _ = writeln!(s, "bf16 = {}", self.config.bf16);
        let _ = writeln!(s, "int8 = {}", self.config.int8);
        let _ = writeln!(s, "candidates_max = {}", self.config.candidates_max);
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
            prefix: file.trim_end_matches(".onnx").replace(['/', '\\'], "_"),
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
    /// The TensorRT execution provider with these options.
    pub fn apply(&self, mut ep: ort::ep::TensorRT) -> ort::ep::TensorRT {
        ep = ep
            .with_engine_cache(true)
            .with_engine_cache_path(self.cache_dir.display())
            .with_engine_cache_prefix(&self.prefix)
            .with_fp16(self.fp16)
            .with_bf16(self.bf16)
            .with_int8(self.int8);
        if let Some(t) = &self.timing_dir {
            ep = ep
                .with_timing_cache(true)
                .with_timing_cache_path(t.display());
        }
        if let Some(p) = &self.profile {
            ep = ep
                .with_profile_min_shapes(&p.min)
                .with_profile_opt_shapes(&p.opt)
                .with_profile_max_shapes(&p.max);
        }
        if let Some(l) = self.builder_optimization_level {
            ep = ep.with_builder_optimization_level(l);
        }
        if let Some(w) = self.max_workspace_bytes {
            ep = ep.with_max_workspace_size(w);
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
            gpu: "Orin (nvgpu)".into(),
        }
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
        plan.mark_built(&b).unwrap();
        assert!(plan.is_built());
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
}
