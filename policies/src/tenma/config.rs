//! Tenma's configuration and the paper's preset.

use serde::{Deserialize, Serialize};

use crate::diffusion::{DdimConfig, Prediction, Spacing};
use crate::inputs::{FrozenEncoder, LanguageInput};
use crate::standardizer::NUM_SLOTS;

/// Where the image features come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum VisionInput {
    /// Weight-free: raw RGB patches of `patch_size`² pixels are the tokens' features.
    Patch { patch_size: usize },
    /// A trainable hierarchical patch stem ([`PatchStem`]): one token per `patch_size`² pixels,
    /// from log2(patch_size) 2x2 merge steps starting at `width` channels, and, when `keypoints`
    /// is not 0, one more token per camera from that many spatial-softmax keypoints.
    Stem {
        patch_size: usize,
        width: usize,
        // Left out of the JSON when 0, so configurations written before keypoints existed
        // (and the run hashes made from them) stay the same.
        #[serde(default, skip_serializing_if = "is_zero")]
        keypoints: usize,
        /// Adds each token's 2-D patch position ([`sinusoidal_grid`]) to it, as a ViT (DINOv2
        /// among them) does inside the encoder: Tenma's own spatial embedding only numbers the
        /// tokens of a timestep in one dimension, from which a patch's column is hard to read.
        /// Left out of the JSON when off, for the same reason as `keypoints`.
        #[serde(default, skip_serializing_if = "is_false")]
        grid_positions: bool,
    },
    /// Precomputed tokens of a frozen encoder (DINOv2-S: 384 wide), all of them, or pooled to
    /// `per_camera` per frame in the controlled comparison ([`Camera::pooled_tokens`]).
    Tokens {
        dim: usize,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        per_camera: Option<usize>,
        /// Left out of the JSON when DINOv2-S, so configurations written before the choice
        /// existed (and the run hashes made from them) stay the same.
        #[serde(default, skip_serializing_if = "FrozenEncoder::is_dinov2")]
        encoder: FrozenEncoder,
    },
}

impl VisionInput {
    /// The pixel patch each image token covers, for the pixel inputs (images must divide into it).
    pub fn patch_size(&self) -> Option<usize> {
        match *self {
            VisionInput::Patch { patch_size } | VisionInput::Stem { patch_size, .. } => {
                Some(patch_size)
            }
            VisionInput::Tokens { .. } => None,
        }
    }

    /// Tokens per camera frame beyond the image tokens: the keypoint token of a stem with keypoints.
    pub fn keypoint_tokens(&self) -> usize {
        match *self {
            VisionInput::Stem { keypoints, .. } if keypoints > 0 => 1,
            _ => 0,
        }
    }
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_false(b: &bool) -> bool {
    !*b
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderAttention {
    /// Joint State-Time attention: causal temporal, per-timestep state, language cross-attention.
    Factorized,
    /// One block-causal self-attention over [language; all observation tokens] (the ablation).
    Full,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObsAlignment {
    Chunked,
    Latest,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TenmaConfig {
    pub dim: usize,
    pub num_heads: usize,
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    /// MLP hidden width = mlp_ratio * dim.
    pub mlp_ratio: usize,
    /// h, observation timesteps.
    pub obs_horizon: usize,
    /// n, predicted action steps.
    pub action_horizon: usize,
    pub proprio_dim: usize,
    pub action_dim: usize,
    pub vision: VisionInput,
    pub language: LanguageInput,
    pub encoder_attention: EncoderAttention,
    pub obs_alignment: ObsAlignment,
    pub train_timesteps: usize,
    /// Noisy copies of each window's action chunk per training step, each with its own timestep
    /// and noise: the encoder runs once per window and the decoder once per copy. More than one
    /// gives the denoiser more signal per (costly) encoder pass; 1 is plain DDPM training.
    #[serde(default = "one")]
    pub noise_samples: usize,
    /// Training timesteps are drawn as N u^(1/power) ([`NoiseSchedule::sample_timesteps`]):
    /// 1 (the paper's DDPM) is uniform, above 1 favours the noisiest steps.
    /// Always written (a profile can only override keys the paper's JSON has); configs written
    /// before it existed read as 1.
    #[serde(default = "one_f64")]
    pub timestep_power: f64,
    /// The decoder's AdaLN conditioning adds the mean of the current frame's encoder tokens
    /// (through Linear -> GELU -> Linear) to the timestep embedding, so every action token gets
    /// the observation without first learning where to look by cross-attention, as DiT-Policy
    /// conditions. Off in the paper's Tenma. Configs written before it existed read as off.
    #[serde(default)]
    pub pooled_condition: bool,
    /// 0 (the paper): one proprio tokenizer, noisy-action embedder and output head for every
    /// embodiment, which the standardizer's canonical slots make possible. k > 0: one of each per
    /// embodiment, for k embodiments indexed by `ObsWindow::embodiment`, as Pi0 and GR00T give
    /// each robot its own projections; the variant the standardizer is compared against.
    /// Configs written before it existed read as 0.
    #[serde(default)]
    pub embodiment_projectors: usize,
    pub sampler: DdimConfig,
    /// Width of the sinusoidal features of the diffusion timestep.
    pub timestep_freq_dim: usize,
    pub norm_eps: f64,
    /// Seeds the initial weights and the diffusion noise.
    pub seed: u64,
}

fn one() -> usize {
    1
}

fn one_f64() -> f64 {
    1.0
}

impl TenmaConfig {
    /// The paper's sizes: d = 384, 6 heads, h = 2, n = 16, DINOv2-S image tokens, T5-small prompt
    /// embeddings, canonical state/action slots, 1000 training steps, 7 DDIM steps. The paper
    /// gives no layer counts; 8 encoder + 8 decoder blocks make 51.4M trainable parameters, which
    /// with the frozen DINOv2-S (22M) and T5-small encoder (35M) matches its ~110M total.
    pub fn paper() -> Self {
        Self {
            dim: 384,
            num_heads: 6,
            encoder_layers: 8,
            decoder_layers: 8,
            mlp_ratio: 4,
            obs_horizon: 2,
            action_horizon: 16,
            proprio_dim: NUM_SLOTS,
            action_dim: NUM_SLOTS,
            vision: VisionInput::Tokens {
                dim: 384,
                per_camera: None,
                encoder: FrozenEncoder::Dinov2Small,
            },
            language: LanguageInput::Embeddings { dim: 512 },
            encoder_attention: EncoderAttention::Factorized,
            obs_alignment: ObsAlignment::Chunked,
            train_timesteps: 1000,
            noise_samples: 1,
            timestep_power: 1.0,
            pooled_condition: false,
            embodiment_projectors: 0,
            sampler: DdimConfig::diffusers(7, Prediction::Epsilon, Spacing::Leading),
            timestep_freq_dim: 256,
            norm_eps: 1e-6,
            seed: 0,
        }
    }
}
