//! `.npz` / `.npy` files of the one-shot `infer` command: observation, language, noise, result.

use std::{fs::File, path::Path};

use ndarray::{arr0, Array3, Array4, ArrayD, Ix1, Ix3, Ix4};
use ndarray_npy::{NpzReader, NpzWriter, ReadNpyExt, ReadableElement};

use crate::{
    bundle::Language,
    policy::{Chunk, Noise, Observation},
};

/// A problem with an input or output file, naming the file and the array.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {problem}")]
pub struct NpzError {
    /// The file.
    pub path: String,
    /// What is wrong.
    pub problem: String,
}

fn err(path: &Path, problem: impl Into<String>) -> NpzError {
    NpzError {
        path: path.display().to_string(),
        problem: problem.into(),
    }
}

fn open(path: &Path) -> Result<NpzReader<File>, NpzError> {
    let file = File::open(path).map_err(|e| err(path, format!("cannot open: {e}")))?;
    NpzReader::new(file).map_err(|e| err(path, format!("not a readable .npz archive: {e}")))
}

fn array<T: ReadableElement>(
    npz: &mut NpzReader<File>,
    path: &Path,
    name: &str,
    what: &str,
) -> Result<ArrayD<T>, NpzError> {
    let names = npz.names().unwrap_or_default();
    if !names
        .iter()
        .any(|n| n == name || n == &format!("{name}.npy"))
    {
        return Err(err(
            path,
            format!(
                "has no array `{name}` (it has: {}); expected {what}",
                names.join(", ")
            ),
        ));
    }
    npz.by_name(name)
        .map_err(|e| err(path, format!("array `{name}` is not {what}: {e}")))
}

/// Reads `images` uint8 `[V, H, W, 3]` and `state` float32 `[state_dim]`.
pub fn read_observation(path: &Path) -> Result<Observation, NpzError> {
    let mut npz = open(path)?;
    let images = array::<u8>(&mut npz, path, "images", "uint8 [V, height, width, 3]")?;
    let shape = images.shape().to_vec();
    let images = images.into_dimensionality::<Ix4>().map_err(|_| {
        err(
            path,
            format!("`images` has shape {shape:?}; expected uint8 [V, height, width, 3]"),
        )
    })?;
    let state = array::<f32>(&mut npz, path, "state", "float32 [state_dim]")?;
    let shape = state.shape().to_vec();
    let state = state.into_dimensionality::<Ix1>().map_err(|_| {
        err(
            path,
            format!("`state` has shape {shape:?}; expected float32 [state_dim]"),
        )
    })?;
    Ok(Observation { images, state })
}

/// Reads `--lang`: float32 `[L, D]` `.npy` (all tokens valid) or `.npz` with `lang` and `mask`.
pub fn read_language(path: &Path, tokens: usize, dim: usize) -> Result<Language, NpzError> {
    Language::read(path, tokens, dim).map_err(|p| err(path, p))
}

/// Reads `--noise`: `action` float32 `[K, H, A]`, `motion` float32 `[K, H, Vm, 10]`.
pub fn read_noise(path: &Path) -> Result<Noise, NpzError> {
    let mut npz = open(path)?;
    let action = array::<f32>(&mut npz, path, "action", "float32 [K, H, A]")?;
    let shape = action.shape().to_vec();
    let action: Array3<f32> = action.into_dimensionality::<Ix3>().map_err(|_| {
        err(
            path,
            format!("`action` has shape {shape:?}; expected float32 [K, H, A]"),
        )
    })?;
    let motion = array::<f32>(&mut npz, path, "motion", "float32 [K, H, Vm, 10]")?;
    let shape = motion.shape().to_vec();
    let motion: Array4<f32> = motion.into_dimensionality::<Ix4>().map_err(|_| {
        err(
            path,
            format!("`motion` has shape {shape:?}; expected float32 [K, H, Vm, 10]"),
        )
    })?;
    if action.shape()[0] != motion.shape()[0] {
        return Err(err(
            path,
            format!(
                "`action` has {} candidates but `motion` has {}",
                action.shape()[0],
                motion.shape()[0]
            ),
        ));
    }
    Ok(Noise::Given { action, motion })
}

/// Reads a plain `.npy` float32 array (e.g. a language embedding for tests).
pub fn read_npy_f32(path: &Path) -> Result<ArrayD<f32>, NpzError> {
    let file = File::open(path).map_err(|e| err(path, format!("cannot open: {e}")))?;
    ArrayD::<f32>::read_npy(file).map_err(|e| err(path, format!("not a float32 .npy: {e}")))
}

/// Writes the result of `infer` in the contract's layout.
pub fn write_chunk(path: &Path, chunk: &Chunk) -> Result<(), NpzError> {
    let io = |e: &dyn std::fmt::Display| err(path, format!("cannot write: {e}"));
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| io(&e))?;
    }
    let file = File::create(path).map_err(|e| io(&e))?;
    let mut npz = NpzWriter::new(file);
    npz.add_array("action", &chunk.action).map_err(|e| io(&e))?;
    npz.add_array("motion", &chunk.motion).map_err(|e| io(&e))?;
    if let Some(scores) = &chunk.scores {
        npz.add_array("scores", scores).map_err(|e| io(&e))?;
    }
    npz.add_array("chosen", &arr0(chunk.chosen as i64))
        .map_err(|e| io(&e))?;
    npz.add_array("candidates_action", &chunk.candidates_action)
        .map_err(|e| io(&e))?;
    npz.finish().map_err(|e| io(&e))?;
    Ok(())
}
