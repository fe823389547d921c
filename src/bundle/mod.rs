//! Model bundles: a directory with `mowam.toml`, three ONNX graphs and language embeddings.
//!
//! [`Bundle::open`] validates everything before any graph runs — manifest fields, files and
//! checksums, ONNX versions, external data, and every graph input and output against the
//! contract — and reports all problems at once, each located by file, key or tensor.

mod contract;
mod error;
mod instructions;
mod manifest;
mod onnx;

use std::{
    collections::BTreeMap,
    fs,
    io::Read,
    path::{Component, Path, PathBuf},
};

use sha2::{Digest, Sha256};

pub use contract::{contract_input_dims, ContractDim, Dims, Role, Routing};
pub use error::{BundleError, Problem};
pub use instructions::Language;
pub use manifest::{
    ActionSpec, ControlSpec, GraphFiles, InstructionEntry, LanguageSpec, Manifest, MotionSpec,
    ObservationSpec, SamplerSpec, MAX_HORIZON, MAX_IMAGE_SIDE, MAX_INSTRUCTIONS, MAX_LANG_DIM,
    MAX_LANG_VALUES, MAX_MANIFEST_BYTES, MAX_RATE_HZ, MAX_SAMPLER_STEPS, MAX_SHIFT, MAX_TIME_SCALE,
    MAX_TOKENS, MAX_VIEWS, MIN_RATE_HZ, MOTION_COMPONENTS, SUPPORTED_FORMAT,
};
pub use onnx::{
    Dim, ElemType, GraphSignature, ProbeTensor, TensorSig, ARITHMETIC_PROBE_INPUTS,
    ARITHMETIC_PROBE_OUTPUT,
};

pub(crate) use onnx::{arithmetic_probe_model_bytes, euler_model_bytes};

/// Highest ONNX IR version the targeted ONNX Runtime (1.31) reads.
pub const MAX_IR_VERSION: i64 = 13;
/// Highest default-domain opset the targeted ONNX Runtime (1.31) implements.
pub const MAX_OPSET: i64 = 26;

/// Name of the manifest inside a bundle.
pub const MANIFEST_FILE: &str = "mowam.toml";

/// One graph of a validated bundle.
#[derive(Debug, Clone)]
pub struct Graph {
    /// Its role.
    pub role: Role,
    /// Path inside the bundle, as the manifest names it.
    pub file: String,
    /// Absolute path on disk.
    pub path: PathBuf,
    /// Declared signature.
    pub signature: GraphSignature,
}

/// A precomputed instruction of a validated bundle.
#[derive(Debug, Clone)]
pub struct Instruction {
    /// The text, matched exactly.
    pub text: String,
    /// Path inside the bundle.
    pub file: String,
    /// The embedding.
    pub language: Language,
}

/// A bundle that passed validation.
#[derive(Debug, Clone)]
pub struct Bundle {
    /// The bundle directory.
    pub dir: PathBuf,
    /// The manifest.
    pub manifest: Manifest,
    /// Sizes graphs are checked against.
    pub dims: Dims,
    /// Graphs by role.
    pub graphs: BTreeMap<Role, Graph>,
    /// How encoder outputs flow to the other graphs.
    pub routing: Routing,
    /// Instructions in manifest order.
    pub instructions: Vec<Instruction>,
    /// Every file whose checksum was verified, with its digest.
    pub verified: Vec<(String, String)>,
}

impl Bundle {
    /// Opens and validates the bundle in `dir`.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, BundleError> {
        let dir = dir.as_ref();
        if !dir.is_dir() {
            return Err(BundleError::NotFound {
                path: dir.to_path_buf(),
                why: if dir.exists() {
                    "not a directory".into()
                } else {
                    "no such directory".into()
                },
            });
        }
        let dir = dir.canonicalize().map_err(|source| BundleError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let manifest_path = dir.join(MANIFEST_FILE);
        if !manifest_path.is_file() {
            return Err(BundleError::NotFound {
                path: dir,
                why: if manifest_path.exists() {
                    format!("{MANIFEST_FILE} is not a regular file")
                } else {
                    format!("{MANIFEST_FILE} is missing")
                },
            });
        }
        let text = read_manifest(&manifest_path)?;
        let manifest: Manifest = toml::from_str(&text).map_err(|e| BundleError::Manifest {
            path: manifest_path.clone(),
            message: e.to_string().trim_end().to_string(),
        })?;

        let mut problems: Vec<Problem> = manifest
            .check_fields()
            .into_iter()
            .map(|p| Problem::new(format!("{MANIFEST_FILE}: {}", p.key), p.problem))
            .collect();
        let dims = Dims::of(&manifest);

        // Files named by the manifest: inside the bundle, present, checksummed.
        let mut verified = Vec::new();
        let mut present: Vec<String> = Vec::new();
        for (key, file) in manifest.named_files() {
            let at = format!("{MANIFEST_FILE}: {key} = {file:?}");
            let Some(path) = inside(&dir, file.as_str()) else {
                problems.push(Problem::new(
                    at,
                    "must be a relative path inside the bundle",
                ));
                continue;
            };
            if !path.is_file() {
                problems.push(Problem::new(at, "names a file that is not in the bundle"));
                continue;
            }
            present.push(file.clone());
            check_digest(&dir, &file, &manifest, true, &mut verified, &mut problems);
        }

        // Graphs: versions, external data, signatures.
        let mut graphs = BTreeMap::new();
        let mut external: Vec<String> = Vec::new();
        let roles = [
            (Role::Encoder, Some(&manifest.graphs.encoder)),
            (Role::Denoiser, Some(&manifest.graphs.denoiser)),
            (Role::Verifier, manifest.graphs.verifier.as_ref()),
        ];
        for (role, file) in roles {
            let Some(file) = file else { continue };
            if !present.contains(file) {
                continue;
            }
            let path = dir.join(file);
            let bytes = fs::read(&path).map_err(|source| BundleError::Io {
                path: path.clone(),
                source,
            })?;
            let signature = match GraphSignature::from_bytes(&bytes) {
                Ok(s) => s,
                Err(e) => {
                    problems.push(Problem::new(
                        file.as_str(),
                        format!("{e}; re-export the {} graph", role.name()),
                    ));
                    continue;
                }
            };
            check_versions(file, &signature, &mut problems);
            let graph_dir = Path::new(file.as_str()).parent().unwrap_or(Path::new(""));
            for loc in &signature.external_locations {
                let rel = graph_dir.join(loc);
                let at = format!("{file}: external data {loc:?}");
                match inside(&dir, &rel.to_string_lossy()) {
                    None => problems.push(Problem::new(
                        at,
                        "points outside the bundle; external data must live beside the graph, inside the bundle",
                    )),
                    Some(p) if !p.is_file() => problems.push(Problem::new(at, "is missing from the bundle")),
                    Some(_) => {
                        let rel = normalise(&rel);
                        check_digest(&dir, &rel, &manifest, false, &mut verified, &mut problems);
                        if !external.contains(&rel) {
                            external.push(rel);
                        }
                    }
                }
            }
            graphs.insert(
                role,
                Graph {
                    role,
                    file: file.clone(),
                    path,
                    signature,
                },
            );
        }

        let sigs: BTreeMap<Role, (String, GraphSignature)> = graphs
            .iter()
            .map(|(r, g)| (*r, (g.file.clone(), g.signature.clone())))
            .collect();
        let (routing, contract_problems) = contract::check(&dims, &sigs);
        problems.extend(contract_problems);

        // Checksums for files the manifest does not name.
        for key in manifest.checksums.keys() {
            if !manifest.named_files().iter().any(|(_, f)| f == key) && !external.contains(key) {
                problems.push(Problem::new(
                    format!("{MANIFEST_FILE}: checksums.{key:?}"),
                    "is a checksum for a file the manifest does not name; remove the entry",
                ));
            }
        }

        // Files nobody named.
        let mut known: Vec<String> = present.clone();
        known.extend(external.iter().cloned());
        known.push(MANIFEST_FILE.into());
        for file in walk(&dir).map_err(|source| BundleError::Io {
            path: dir.clone(),
            source,
        })? {
            let is_doc = file.ends_with(".md") && !file.contains('/');
            if !known.contains(&file) && !is_doc {
                problems.push(Problem::new(
                    file.as_str(),
                    "is in the bundle but the manifest does not name it; remove it or list it in mowam.toml",
                ));
            }
        }

        let mut instructions = Vec::new();
        for entry in &manifest.language.instructions {
            if !present.contains(&entry.file) {
                continue;
            }
            match Language::read(&dir.join(&entry.file), dims.tokens, dims.lang_dim) {
                Ok(language) => instructions.push(Instruction {
                    text: entry.text.clone(),
                    file: entry.file.clone(),
                    language,
                }),
                Err(msg) => problems.push(Problem::new(entry.file.as_str(), msg)),
            }
        }

        if !problems.is_empty() {
            return Err(BundleError::Invalid { dir, problems });
        }
        Ok(Self {
            dir,
            manifest,
            dims,
            graphs,
            routing,
            instructions,
            verified,
        })
    }

    /// The graph with `role`, if the bundle has one.
    pub fn graph(&self, role: Role) -> Option<&Graph> {
        self.graphs.get(&role)
    }

    /// The instruction whose text is exactly `text`.
    pub fn instruction(&self, text: &str) -> Option<&Instruction> {
        self.instructions.iter().find(|i| i.text == text)
    }

    /// The instruction texts, quoted and comma-separated ("none" if there are none), for
    /// errors that name what the bundle offers.
    pub fn instruction_list(&self) -> String {
        if self.instructions.is_empty() {
            return "none".into();
        }
        let known: Vec<String> = self
            .instructions
            .iter()
            .map(|i| format!("{:?}", i.text))
            .collect();
        known.join(", ")
    }
}

/// Reads the manifest, refusing one larger than [`manifest::MAX_MANIFEST_BYTES`] without
/// reading past that (a manifest that is a device or a huge file must not fill memory).
fn read_manifest(path: &Path) -> Result<String, BundleError> {
    let io = |source| BundleError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut bytes = Vec::new();
    fs::File::open(path)
        .map_err(io)?
        .take(manifest::MAX_MANIFEST_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > manifest::MAX_MANIFEST_BYTES {
        return Err(BundleError::Manifest {
            path: path.to_path_buf(),
            message: format!(
                "is larger than {} KiB; a manifest is a short TOML file, this is not one",
                manifest::MAX_MANIFEST_BYTES / 1024
            ),
        });
    }
    String::from_utf8(bytes).map_err(|e| BundleError::Manifest {
        path: path.to_path_buf(),
        message: format!(
            "is not UTF-8 text (invalid byte at offset {})",
            e.utf8_error().valid_up_to()
        ),
    })
}

fn check_versions(file: &str, sig: &GraphSignature, problems: &mut Vec<Problem>) {
    if sig.ir_version > MAX_IR_VERSION || sig.ir_version < 3 {
        problems.push(Problem::new(
            file,
            format!(
                "has ONNX IR version {}; the ONNX Runtime this build targets reads IR versions 3 to {MAX_IR_VERSION}; \
                 re-export with an explicit IR version (e.g. onnx.helper.make_model(..., ir_version={MAX_IR_VERSION}))",
                sig.ir_version
            ),
        ));
    }
    match sig.default_opset {
        Some(v) if v > MAX_OPSET => problems.push(Problem::new(
            file,
            format!(
                "uses opset {v} of the default ONNX domain; the ONNX Runtime this build targets implements opsets up to {MAX_OPSET}; re-export with opset_version <= {MAX_OPSET}"
            ),
        )),
        _ => {}
    }
}

fn check_digest(
    dir: &Path,
    file: &str,
    manifest: &Manifest,
    required: bool,
    verified: &mut Vec<(String, String)>,
    problems: &mut Vec<Problem>,
) {
    let at = format!("{MANIFEST_FILE}: checksums.{file:?}");
    let Some(expected) = manifest.checksums.get(file) else {
        if required {
            problems.push(Problem::new(
                at,
                "is missing; add the sha256 of the file (sha256sum prints it)",
            ));
        }
        return;
    };
    match sha256_file(&dir.join(file)) {
        Ok(actual) if actual.eq_ignore_ascii_case(expected.trim()) => verified.push((file.to_string(), actual)),
        Ok(actual) => problems.push(Problem::new(
            at,
            format!("does not match: the manifest says {expected}, the file hashes to {actual}; the file is corrupt or was changed after export"),
        )),
        Err(e) => problems.push(Problem::new(file, format!("cannot read: {e}"))),
    }
}

/// Hex sha256 of a file, streamed.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut file = fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// Resolves a bundle-relative path, refusing anything that could leave the bundle.
fn inside(dir: &Path, rel: &str) -> Option<PathBuf> {
    let rel_path = Path::new(rel);
    let mut depth: i32 = 0;
    for c in rel_path.components() {
        match c {
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
            Component::ParentDir => {
                depth -= 1;
                if depth < 0 {
                    return None;
                }
            }
            Component::RootDir | Component::Prefix(_) => return None,
        }
    }
    let full = dir.join(rel_path);
    // A symlink could still lead out; resolve it when the target exists.
    match full.canonicalize() {
        Ok(real) if !real.starts_with(dir) => None,
        _ => Some(full),
    }
}

fn normalise(p: &Path) -> String {
    let mut parts: Vec<String> = Vec::new();
    for c in p.components() {
        match c {
            Component::Normal(s) => parts.push(s.to_string_lossy().into_owned()),
            Component::ParentDir => {
                parts.pop();
            }
            _ => {}
        }
    }
    parts.join("/")
}

/// Every regular file under `dir`, as `/`-separated relative paths, sorted.
fn walk(dir: &Path) -> std::io::Result<Vec<String>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in fs::read_dir(&d)? {
            let entry = entry?;
            let path = entry.path();
            if entry.file_type()?.is_dir() {
                stack.push(path);
            } else if let Ok(rel) = path.strip_prefix(dir) {
                out.push(normalise(rel));
            }
        }
    }
    out.sort();
    Ok(out)
}
