//! Precomputed language embeddings: `.npy` `[L, D]` or `.npz` with `lang` and `mask`.

use std::path::Path;

use ndarray::{Array1, Array2, ArrayD, Ix1, Ix2};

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
        // Shapes are checked against L and D before any data is read (crate::npz).
        let (lang, mask) = crate::npz::read_language_arrays(path, tokens, dim)?;
        let lang = into_2d(lang)?;
        let mask = match mask {
            Some(m) => m
                .into_dimensionality::<Ix1>()
                .map_err(|_| "`mask` must be 1-D [L]".to_string())?,
            None => Array1::from_elem(lang.nrows(), true),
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
