//! Precomputed language embeddings: `.npy` `[L, D]` or `.npz` with `lang` and `mask`.

use std::{fs::File, path::Path};

use ndarray::{Array1, Array2, ArrayD, Ix1, Ix2};
use ndarray_npy::{NpzReader, ReadNpyExt};

/// One instruction's embedding, checked against the bundle's `[language]` sizes.
#[derive(Debug, Clone)]
pub struct Language {
    /// Float32 `[L, D]`.
    pub lang: Array2<f32>,
    /// Bool `[L]`; `false` marks padding.
    pub mask: Array1<bool>,
}

impl Language {
    /// Reads and checks an embedding file. `tokens`/`dim` are the manifest's L and D.
    ///
    /// The error string names the problem; callers prefix it with the file's location.
    pub fn read(path: &Path, tokens: usize, dim: usize) -> Result<Self, String> {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        let (lang, mask) = match ext {
            "npy" => {
                let file = File::open(path).map_err(|e| format!("cannot open: {e}"))?;
                let lang = ArrayD::<f32>::read_npy(file)
                    .map_err(|e| format!("not a float32 .npy array: {e}"))?;
                let lang = into_2d(lang)?;
                let mask = Array1::from_elem(lang.nrows(), true);
                (lang, mask)
            }
            "npz" => {
                let file = File::open(path).map_err(|e| format!("cannot open: {e}"))?;
                let mut npz =
                    NpzReader::new(file).map_err(|e| format!("not a readable .npz: {e}"))?;
                let lang: ArrayD<f32> = npz
                    .by_name("lang")
                    .map_err(|e| format!("no float32 array `lang` ({e})"))?;
                let mask: ArrayD<bool> = npz
                    .by_name("mask")
                    .map_err(|e| format!("no bool array `mask` ({e})"))?;
                let mask = mask
                    .into_dimensionality::<Ix1>()
                    .map_err(|_| "`mask` must be 1-D [L]".to_string())?;
                (into_2d(lang)?, mask)
            }
            _ => return Err("must be a .npy or .npz file".into()),
        };
        if lang.dim() != (tokens, dim) {
            return Err(format!(
                "embedding is [{}, {}], but the manifest's [language] says tokens = {tokens}, dim = {dim}",
                lang.nrows(),
                lang.ncols()
            ));
        }
        if mask.len() != tokens {
            return Err(format!(
                "mask has {} entries, but language.tokens is {tokens}",
                mask.len()
            ));
        }
        if !mask.iter().any(|&m| m) {
            return Err("mask marks every token as padding; at least one must be valid".into());
        }
        if let Some(pos) = lang.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "embedding holds a non-finite value at flat index {pos}"
            ));
        }
        Ok(Self { lang, mask })
    }
}

fn into_2d(a: ArrayD<f32>) -> Result<Array2<f32>, String> {
    let shape = a.shape().to_vec();
    a.into_dimensionality::<Ix2>()
        .map_err(|_| format!("embedding must be 2-D [L, D], got shape {shape:?}"))
}
