//! The attention masks: causal in time in the encoder, aligned by timestep in the decoder.

use candle_core::{DType, Device, Tensor};

use super::config::{ObsAlignment, TenmaConfig};
use crate::error::Result;
use crate::nn::additive_mask;

/// Block-causal mask of the full-attention encoder, [B, 1, N, N] with N = L + T S: prompt tokens
/// see (valid) prompt tokens; observation tokens see valid prompt tokens and observation tokens
/// of the same or earlier timesteps.
pub(super) fn full_attention_mask(lang_mask: &Tensor, t: usize, s: usize) -> Result<Tensor> {
    let (b, l) = lang_mask.dims2()?;
    let n = l + t * s;
    let mut structural = vec![0f32; n * n];
    for i in 0..n {
        for j in 0..n {
            let ok = j < l || (i >= l && (j - l) / s <= (i - l) / s);
            structural[i * n + j] = ok as u8 as f32;
        }
    }
    let dev = lang_mask.device();
    let structural = Tensor::from_vec(structural, (1, 1, n, n), dev)?;
    let keys = Tensor::cat(
        &[lang_mask.to_dtype(DType::F32)?, Tensor::ones((b, t * s), DType::F32, dev)?],
        1,
    )?;
    Ok(additive_mask(&structural.broadcast_mul(&keys.reshape((b, 1, 1, n))?)?)?)
}

/// Causal mask over T timesteps, additive [T, T].
pub(super) fn causal_mask(t: usize, dev: &Device) -> Result<Tensor> {
    let allowed: Vec<f32> = (0..t * t).map(|k| (k % t <= k / t) as u8 as f32).collect();
    Ok(additive_mask(&Tensor::from_vec(allowed, (t, t), dev)?)?)
}

/// The observation timestep each action step cross-attends to.
pub(super) fn action_obs_timestep(alignment: ObsAlignment, j: usize, n: usize, h: usize) -> usize {
    match alignment {
        ObsAlignment::Chunked => j * h / n,
        ObsAlignment::Latest => h - 1,
    }
}

/// Decoder cross-attention mask, additive [n, T S].
pub(super) fn alignment_mask(cfg: &TenmaConfig, s: usize, dev: &Device) -> Result<Tensor> {
    let (n, t) = (cfg.action_horizon, cfg.obs_horizon);
    let mut allowed = vec![0f32; n * t * s];
    for j in 0..n {
        let tau = action_obs_timestep(cfg.obs_alignment, j, n, t);
        allowed[j * t * s + tau * s..j * t * s + (tau + 1) * s].fill(1.0);
    }
    Ok(additive_mask(&Tensor::from_vec(allowed, (n, t * s), dev)?)?)
}
