//! Image and language encoders: the frozen pretrained ones whose outputs Tenma consumes as
//! precomputed tokens, and the trainable ResNet trunk, pooling and spatial softmax of the baselines.

pub mod dinov2;
pub mod efficientnet;
pub mod minilm;
pub mod patch_stem;
pub mod pool;
pub mod resnet;
pub mod spatial_softmax;
pub mod t5;
pub mod unigram;
pub mod wordpiece;

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

use crate::error::{Error, Result};

/// The files `names` of a pretrained encoder in `dir` and its configuration, parsed from the
/// first of them; a missing file is refused with `help`, which says what belongs in `dir`.
fn pretrained_files<C: DeserializeOwned, const N: usize>(
    dir: &Path,
    names: [&str; N],
    help: impl FnOnce() -> String,
) -> Result<([PathBuf; N], C)> {
    let files = names.map(|f| dir.join(f));
    if let Some(missing) = files.iter().find(|f| !f.is_file()) {
        return Err(Error::Checkpoint { file: missing.clone(), message: help() });
    }
    let text = std::fs::read_to_string(&files[0])
        .map_err(|source| Error::Io { path: files[0].clone(), source })?;
    let cfg = serde_json::from_str(&text)
        .map_err(|source| Error::Json { path: files[0].clone(), source })?;
    Ok((files, cfg))
}
