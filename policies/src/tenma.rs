//! Tenma (paper, "Tenma Model"): modality tokenizers, a Joint State-Time encoder and a DiT
//! decoder that denoises an action chunk with DDPM training and DDIM sampling.
//!
//! Token layout per observation timestep (S tokens): for each camera its image tokens followed
//! by the shared learnable modality token, then one proprioception token. Sinusoidal spatial
//! embeddings index the position within the timestep, sinusoidal temporal embeddings the
//! timestep, so camera counts and resolutions vary without padding.
//!
//! Decoder alignment ("cross-attention to observation tokens is applied within corresponding
//! timesteps"): with h observation steps and n action steps, `ObsAlignment::Chunked` (default)
//! splits the chunk into h equal contiguous segments in time order, and action step j attends
//! only to the encoder tokens of observation step floor(j h / n): a_t..a_{t+n/2-1} to o_{t-1}, the
//! rest to o_t for h = 2. Because the encoder is causal in time, o_t's tokens already summarise
//! the whole window, and bidirectional self-attention among action tokens passes it on to the
//! first segment. `ObsAlignment::Latest` lets every action step attend to the last observation
//! step only.

use std::sync::Mutex;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Embedding, VarBuilder, VarMap, embedding};
use rand::SeedableRng;
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};

use crate::diffusion::{
    Ddim, DdimConfig, NoiseSchedule, Prediction, Spacing, denoising_loss, timestep_tensor,
};
use crate::encoders::patch_stem::PatchStem;
use crate::error::{Result, invalid};
use crate::nn::{
    AdaLnZero, Attention, AttentionConfig, KeyValue, Mlp, RmsNorm, TimestepEmbedder, Tokenizer,
    additive_mask, modulate, seeded_var_builder, sinusoidal_grid, sinusoidal_range,
};
use crate::policy::{Camera, LoadablePolicy, ObsWindow, Policy, Prompt};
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

/// Which frozen image encoder makes the tokens of [`VisionInput::Tokens`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrozenEncoder {
    /// The paper's DINOv2-S (384 wide, one token per 14x14 pixels).
    #[default]
    Dinov2Small,
    /// ImageNet EfficientNet-Lite0's stride-16 features (112 wide,
    /// [`crate::encoders::efficientnet`]), whose weights a package registry carries.
    EfficientnetLite0,
}

impl FrozenEncoder {
    pub(crate) fn is_dinov2(&self) -> bool {
        *self == FrozenEncoder::Dinov2Small
    }

    /// The width of its tokens.
    pub fn token_dim(self) -> usize {
        match self {
            FrozenEncoder::Dinov2Small => {
                crate::encoders::dinov2::Dinov2Config::small().hidden_size
            }
            FrozenEncoder::EfficientnetLite0 => crate::encoders::efficientnet::TOKEN_DIM,
        }
    }
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_false(b: &bool) -> bool {
    !*b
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

/// Where the prompt features come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LanguageInput {
    /// Weight-free: learned token embeddings.
    Learned { vocab_size: usize, dim: usize },
    /// Precomputed embeddings of a frozen encoder (T5-small: 512 wide).
    Embeddings { dim: usize },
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
            sampler: DdimConfig {
                prediction: Prediction::Epsilon,
                num_inference_steps: 7,
                spacing: Spacing::Leading,
                steps_offset: 0,
                clip_sample: true,
                clip_sample_range: 1.0,
                set_alpha_to_one: true,
            },
            timestep_freq_dim: 256,
            norm_eps: 1e-6,
            seed: 0,
        }
    }
}

/// One layer named plainly (`k` = 0), or one per embodiment named `.0`, `.1`, ... The callers
/// make each kind where the shared one always was, so a shared model draws its initial weights
/// as it did before the variant existed.
fn per_embodiment<T>(
    k: usize,
    make: impl Fn(String) -> candle_core::Result<T>,
) -> candle_core::Result<Vec<T>> {
    match k {
        0 => Ok(vec![make(String::new())?]),
        k => (0..k).map(|e| make(format!(".{e}"))).collect(),
    }
}

fn attn_cfg(cfg: &TenmaConfig) -> AttentionConfig {
    AttentionConfig {
        dim: cfg.dim,
        num_heads: cfg.num_heads,
        qk_norm: true,
        norm_eps: cfg.norm_eps,
    }
}

/// Residual pre-norm attention sub-layer.
#[derive(Debug, Clone)]
struct AttnLayer {
    norm: RmsNorm,
    attn: Attention,
}

impl AttnLayer {
    fn new(cfg: &TenmaConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: RmsNorm::new(cfg.dim, cfg.norm_eps, vb.pp("norm"))?,
            attn: Attention::new(&attn_cfg(cfg), vb.pp("attn"))?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        context: Option<&Tensor>,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        Ok((x + self.attn.forward(&self.norm.forward(x)?, context, mask)?)?)
    }

    fn forward_kv(&self, x: &Tensor, kv: &KeyValue, mask: &Tensor) -> Result<Tensor> {
        Ok((x + self.attn.forward_kv(&self.norm.forward(x)?, kv, Some(mask))?)?)
    }
}

#[derive(Debug, Clone)]
struct MlpLayer {
    norm: RmsNorm,
    mlp: Mlp,
}

impl MlpLayer {
    fn new(cfg: &TenmaConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: RmsNorm::new(cfg.dim, cfg.norm_eps, vb.pp("norm"))?,
            mlp: Mlp::new(cfg.dim, cfg.mlp_ratio * cfg.dim, cfg.dim, vb.pp("mlp"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok((x + self.mlp.forward(&self.norm.forward(x)?)?)?)
    }
}

/// One Joint State-Time block.
#[derive(Debug, Clone)]
struct FactorizedBlock {
    temporal: AttnLayer,
    state: AttnLayer,
    language: AttnLayer,
    mlp: MlpLayer,
}

impl FactorizedBlock {
    /// `x`: [B, T, S, d]; `lang`: [B, L, d]; `lang_mask`: additive [B, 1, 1, L]; `causal`: [T, T].
    fn forward(
        &self,
        x: &Tensor,
        lang: &Tensor,
        lang_mask: &Tensor,
        causal: &Tensor,
    ) -> Result<Tensor> {
        let (b, t, s, d) = x.dims4()?;
        // Temporal: each spatial position attends to itself at the same or earlier timesteps.
        let xt = x.transpose(1, 2)?.contiguous()?.reshape((b * s, t, d))?;
        let xt = self.temporal.forward(&xt, None, Some(causal))?;
        // State: all tokens of one timestep, bidirectional.
        let xs = xt.reshape((b, s, t, d))?.transpose(1, 2)?.contiguous()?.reshape((b * t, s, d))?;
        let xs = self.state.forward(&xs, None, None)?;
        // Language: every observation token attends to the prompt.
        let xf = self.language.forward(&xs.reshape((b, t * s, d))?, Some(lang), Some(lang_mask))?;
        self.mlp.forward(&xf)?.reshape((b, t, s, d)).map_err(Into::into)
    }
}

/// One full-attention block over [language; observation tokens].
#[derive(Debug, Clone)]
struct FullBlock {
    attn: AttnLayer,
    mlp: MlpLayer,
}

#[derive(Debug, Clone)]
enum Encoder {
    Factorized(Vec<FactorizedBlock>),
    Full(Vec<FullBlock>),
}

/// Block-causal mask of the full-attention encoder, [B, 1, N, N] with N = L + T S: prompt tokens
/// see (valid) prompt tokens; observation tokens see valid prompt tokens and observation tokens
/// of the same or earlier timesteps.
fn full_attention_mask(lang_mask: &Tensor, t: usize, s: usize) -> Result<Tensor> {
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

/// A slot mask given as [dim] (one embodiment) or [B, dim] (mixed embodiments) -> [B, dim] f32.
pub(crate) fn per_sample(
    mask: &Tensor,
    b: usize,
    dim: usize,
    what: &'static str,
) -> Result<Tensor> {
    let m = mask.to_dtype(DType::F32)?;
    match m.dims() {
        [n] if *n == dim => Ok(m.unsqueeze(0)?.broadcast_as((b, dim))?),
        [bb, n] if *bb == b && *n == dim => Ok(m),
        other => Err(invalid(what, format!("shape {other:?}, expected [{dim}] or [{b}, {dim}]"))),
    }
}

/// Causal mask over T timesteps, additive [T, T].
fn causal_mask(t: usize, dev: &Device) -> Result<Tensor> {
    let allowed: Vec<f32> = (0..t * t).map(|k| (k % t <= k / t) as u8 as f32).collect();
    Ok(additive_mask(&Tensor::from_vec(allowed, (t, t), dev)?)?)
}

/// The observation timestep each action step cross-attends to.
pub fn action_obs_timestep(alignment: ObsAlignment, j: usize, n: usize, h: usize) -> usize {
    match alignment {
        ObsAlignment::Chunked => j * h / n,
        ObsAlignment::Latest => h - 1,
    }
}

/// Decoder cross-attention mask, additive [n, T S].
fn alignment_mask(cfg: &TenmaConfig, s: usize, dev: &Device) -> Result<Tensor> {
    let (n, t) = (cfg.action_horizon, cfg.obs_horizon);
    let mut allowed = vec![0f32; n * t * s];
    for j in 0..n {
        let tau = action_obs_timestep(cfg.obs_alignment, j, n, t);
        allowed[j * t * s + tau * s..j * t * s + (tau + 1) * s].fill(1.0);
    }
    Ok(additive_mask(&Tensor::from_vec(allowed, (n, t * s), dev)?)?)
}

/// DiT block with cross-attention: AdaLN-zero modulates and gates self-attention and the MLP;
/// cross-attention to the aligned observation tokens is a plain pre-norm residual.
#[derive(Debug, Clone)]
struct DecoderBlock {
    ada: AdaLnZero,
    norm1: RmsNorm,
    self_attn: Attention,
    cross: AttnLayer,
    norm2: RmsNorm,
    mlp: Mlp,
}

impl DecoderBlock {
    fn new(cfg: &TenmaConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.dim;
        Ok(Self {
            ada: AdaLnZero::new(d, d, 6, vb.pp("ada"))?,
            norm1: RmsNorm::new(d, cfg.norm_eps, vb.pp("norm1"))?,
            self_attn: Attention::new(&attn_cfg(cfg), vb.pp("self_attn"))?,
            cross: AttnLayer::new(cfg, vb.pp("cross"))?,
            norm2: RmsNorm::new(d, cfg.norm_eps, vb.pp("norm2"))?,
            mlp: Mlp::new(d, cfg.mlp_ratio * d, d, vb.pp("mlp"))?,
        })
    }

    /// `x`: [B, n, d]; `c`: [B, d]; `kv`: this block's keys/values of the observation tokens;
    /// `mask`: [n, T S].
    fn forward(&self, x: &Tensor, c: &Tensor, kv: &KeyValue, mask: &Tensor) -> Result<Tensor> {
        let m = self.ada.forward(c)?;
        let h = self.self_attn.forward(
            &modulate(&self.norm1.forward(x)?, &m[0], &m[1])?,
            None,
            None,
        )?;
        let x = (x + h.broadcast_mul(&m[2])?)?;
        let x = self.cross.forward_kv(&x, kv, mask)?;
        let h = self.mlp.forward(&modulate(&self.norm2.forward(&x)?, &m[3], &m[4])?)?;
        Ok((x + h.broadcast_mul(&m[5])?)?)
    }
}

/// Encoded observations, ready for any number of denoising steps.
pub struct ObsContext {
    kv: Vec<KeyValue>,
    /// [B, d], added to the timestep embedding (`TenmaConfig::pooled_condition`).
    pooled: Option<Tensor>,
    mask: Tensor,
    batch: usize,
    /// Which of the embodiment-specific layers (`Tenma::heads` and the others) the observations'
    /// embodiment goes through.
    projectors: usize,
}

pub struct Tenma {
    cfg: TenmaConfig,
    varmap: VarMap,
    device: Device,
    /// The patch stem of `VisionInput::Stem`, ahead of the vision tokenizer.
    vision_stem: Option<PatchStem>,
    vision_tokenizer: Tokenizer,
    /// The stem's keypoint coordinates of one camera frame -> one token.
    keypoint_tokenizer: Option<Tokenizer>,
    modality_token: Tensor,
    /// [proprio * mask, mask] -> one token. This and the next two are the layers that meet an
    /// embodiment's own vectors: one each, or one per embodiment (`embodiment_projectors`),
    /// indexed alike.
    proprio_tokenizers: Vec<Tokenizer>,
    language_embedding: Option<Embedding>,
    language_tokenizer: Tokenizer,
    encoder: Encoder,
    encoder_norm: RmsNorm,
    /// Noisy actions enter through Linear -> GELU -> Linear without a norm (as DiT-Policy's
    /// action projection): an RMSNorm would discard the magnitude of x_t.
    action_embedders: Vec<Mlp>,
    timestep_embedder: TimestepEmbedder,
    /// The mean encoder token of the current frame -> part of the AdaLN conditioning.
    pooled_condition: Option<Mlp>,
    decoder: Vec<DecoderBlock>,
    final_ada: AdaLnZero,
    final_norm: RmsNorm,
    heads: Vec<Mlp>,
    schedule: NoiseSchedule,
    sampler: Ddim,
    rng: Mutex<SmallRng>,
}

impl Tenma {
    fn build(cfg: TenmaConfig, dev: &Device) -> Result<Self> {
        if cfg.obs_horizon == 0 || cfg.action_horizon < cfg.obs_horizon {
            return Err(invalid(
                "Tenma config",
                format!(
                    "need 1 <= h <= n, got h = {}, n = {}",
                    cfg.obs_horizon, cfg.action_horizon
                ),
            ));
        }
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, cfg.seed, DType::F32, dev);
        let (d, eps) = (cfg.dim, cfg.norm_eps);
        let k = cfg.embodiment_projectors;
        let (vision_stem, vision_in) = match cfg.vision {
            VisionInput::Patch { patch_size } => (None, 3 * patch_size * patch_size),
            VisionInput::Stem { patch_size, width, keypoints, .. } => {
                let stem = PatchStem::new(patch_size, width, keypoints, eps, vb.pp("vision_stem"))?;
                let c = stem.out_channels();
                (Some(stem), c)
            }
            VisionInput::Tokens { dim, .. } => (None, dim),
        };
        let (language_embedding, language_in) = match cfg.language {
            LanguageInput::Learned { vocab_size, dim } => {
                (Some(embedding(vocab_size, dim, vb.pp("language_embedding"))?), dim)
            }
            LanguageInput::Embeddings { dim } => (None, dim),
        };
        let encoder = match cfg.encoder_attention {
            EncoderAttention::Factorized => Encoder::Factorized(
                (0..cfg.encoder_layers)
                    .map(|i| {
                        let vb = vb.pp(format!("encoder.{i}"));
                        Ok(FactorizedBlock {
                            temporal: AttnLayer::new(&cfg, vb.pp("temporal"))?,
                            state: AttnLayer::new(&cfg, vb.pp("state"))?,
                            language: AttnLayer::new(&cfg, vb.pp("language"))?,
                            mlp: MlpLayer::new(&cfg, vb.pp("mlp"))?,
                        })
                    })
                    .collect::<Result<_>>()?,
            ),
            EncoderAttention::Full => Encoder::Full(
                (0..cfg.encoder_layers)
                    .map(|i| {
                        let vb = vb.pp(format!("encoder.{i}"));
                        Ok(FullBlock {
                            attn: AttnLayer::new(&cfg, vb.pp("attn"))?,
                            mlp: MlpLayer::new(&cfg, vb.pp("mlp"))?,
                        })
                    })
                    .collect::<Result<_>>()?,
            ),
        };
        if cfg.noise_samples == 0 {
            return Err(invalid("noise_samples", "must be at least 1".to_string()));
        }
        let schedule = NoiseSchedule::squaredcos_cap_v2(cfg.train_timesteps);
        let sampler = Ddim::new(&schedule, cfg.sampler)?;
        let modality_token = vb.get_with_hints(
            d,
            "modality_token",
            candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 },
        )?;
        let keypoint_tokenizer = match vision_stem.as_ref().map(PatchStem::keypoint_features) {
            Some(k) if k > 0 => Some(Tokenizer::new(k, d, eps, vb.pp("keypoint_tokenizer"))?),
            _ => None,
        };
        Ok(Self {
            vision_stem,
            vision_tokenizer: Tokenizer::new(vision_in, d, eps, vb.pp("vision_tokenizer"))?,
            keypoint_tokenizer,
            modality_token,
            proprio_tokenizers: per_embodiment(k, |name| {
                Tokenizer::new(
                    2 * cfg.proprio_dim,
                    d,
                    eps,
                    vb.pp(format!("proprio_tokenizer{name}")),
                )
            })?,
            language_embedding,
            language_tokenizer: Tokenizer::new(language_in, d, eps, vb.pp("language_tokenizer"))?,
            encoder,
            encoder_norm: RmsNorm::new(d, eps, vb.pp("encoder_norm"))?,
            action_embedders: per_embodiment(k, |name| {
                Mlp::new(cfg.action_dim, d, d, vb.pp(format!("action_embedder{name}")))
            })?,
            timestep_embedder: TimestepEmbedder::new(
                cfg.timestep_freq_dim,
                d,
                vb.pp("timestep_embedder"),
            )?,
            pooled_condition: cfg
                .pooled_condition
                .then(|| Mlp::new(d, d, d, vb.pp("pooled_condition")))
                .transpose()?,
            decoder: (0..cfg.decoder_layers)
                .map(|i| DecoderBlock::new(&cfg, vb.pp(format!("decoder.{i}"))))
                .collect::<Result<_>>()?,
            final_ada: AdaLnZero::new(d, d, 2, vb.pp("final_ada"))?,
            final_norm: RmsNorm::new(d, eps, vb.pp("final_norm"))?,
            heads: per_embodiment(k, |name| {
                Mlp::new(d, d, cfg.action_dim, vb.pp(format!("head{name}")))
            })?,
            schedule,
            sampler,
            rng: Mutex::new(SmallRng::seed_from_u64(cfg.seed.wrapping_add(1))),
            device: dev.clone(),
            varmap,
            cfg,
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Observation tokens per timestep for the given cameras' token counts.
    pub fn tokens_per_timestep(camera_tokens: &[usize]) -> usize {
        camera_tokens.iter().map(|n| n + 1).sum::<usize>() + 1
    }

    /// One camera's tokens [B, T, N, d] as they enter the encoder (tokenized, with their grid
    /// positions; before the spatial and temporal embeddings).
    pub fn camera_tokens(&self, cam: &Camera) -> Result<Tensor> {
        match (cam, self.cfg.vision) {
            (
                Camera::Pixels(px),
                VisionInput::Patch { patch_size } | VisionInput::Stem { patch_size, .. },
            ) => {
                let (b, t, c, h, w) = px.dims5()?;
                let p = patch_size;
                if c != 3 || h % p != 0 || w % p != 0 {
                    return Err(invalid(
                        "camera",
                        format!("[{b}, {t}, {c}, {h}, {w}] is not RGB in {p}-pixel patches"),
                    ));
                }
                // Pixels centred to [-1, 1]; features [B, T, (H/p)(W/p), F] in row-major patch order.
                let px = px.affine(2.0, -1.0)?;
                let n = (h / p) * (w / p);
                let Some(stem) = &self.vision_stem else {
                    let patches = px
                        .reshape((b * t, c, h / p, p, w / p, p))?
                        .permute((0, 2, 4, 1, 3, 5))?
                        .reshape((b, t, n, c * p * p))?;
                    return Ok(self.vision_tokenizer.forward(&patches)?);
                };
                let out = stem.forward(&px.reshape((b * t, c, h, w))?)?;
                let mut tokens = self.vision_tokenizer.forward(&out.tokens.reshape((
                    b,
                    t,
                    n,
                    stem.out_channels(),
                ))?)?;
                if let VisionInput::Stem { grid_positions: true, .. } = self.cfg.vision {
                    let grid = sinusoidal_grid(h / p, w / p, self.cfg.dim, &self.device)?;
                    tokens = tokens.broadcast_add(&grid.reshape((1, 1, n, self.cfg.dim))?)?;
                }
                match (out.keypoints, &self.keypoint_tokenizer) {
                    (Some(kp), Some(tokenizer)) => {
                        let kp = tokenizer.forward(&kp.reshape((
                            b,
                            t,
                            1,
                            stem.keypoint_features(),
                        ))?)?;
                        Ok(Tensor::cat(&[tokens, kp], 2)?)
                    }
                    _ => Ok(tokens),
                }
            }
            (Camera::Tokens(tok), VisionInput::Tokens { per_camera, .. }) => {
                let tok = match per_camera {
                    Some(k) => cam.pooled_tokens(k)?,
                    None => tok.clone(),
                };
                Ok(self.vision_tokenizer.forward(&tok)?)
            }
            (cam, vision) => {
                let got = if matches!(cam, Camera::Pixels(_)) { "pixels" } else { "tokens" };
                Err(invalid("camera", format!("got {got}, the model is configured for {vision:?}")))
            }
        }
    }

    fn language_tokens(&self, prompt: &Prompt) -> Result<Tensor> {
        let feats = match (prompt, &self.language_embedding) {
            (Prompt::Tokens { ids, .. }, Some(emb)) => emb.forward(ids)?,
            (Prompt::Embeddings { embeddings, .. }, None) => embeddings.clone(),
            _ => {
                return Err(invalid(
                    "prompt",
                    format!("does not match the configured {:?}", self.cfg.language),
                ));
            }
        };
        let x = self.language_tokenizer.forward(&feats)?;
        let l = x.dim(1)?;
        Ok(x.broadcast_add(&sinusoidal_range(l, self.cfg.dim, &self.device)?)?)
    }

    /// Encoder output [B, T, S, d].
    pub fn encode(&self, obs: &ObsWindow, prompt: &Prompt) -> Result<Tensor> {
        let (b, t, p) = obs.proprio.dims3()?;
        if t != self.cfg.obs_horizon || p != self.cfg.proprio_dim {
            return Err(invalid(
                "proprio",
                format!(
                    "[{b}, {t}, {p}], expected [B, {}, {}]",
                    self.cfg.obs_horizon, self.cfg.proprio_dim
                ),
            ));
        }
        let d = self.cfg.dim;
        let modality = self.modality_token.reshape((1, 1, 1, d))?.broadcast_as((b, t, 1, d))?;
        let mut parts = Vec::with_capacity(2 * obs.cameras.len() + 1);
        for cam in &obs.cameras {
            parts.push(self.camera_tokens(cam)?);
            parts.push(modality.clone());
        }
        let mask = per_sample(&obs.proprio_mask, b, p, "proprio mask")?
            .unsqueeze(1)?
            .broadcast_as((b, t, p))?;
        let proprio = Tensor::cat(&[obs.proprio.broadcast_mul(&mask)?, mask.contiguous()?], 2)?;
        let e = self.projectors_index(obs.embodiment)?;
        parts.push(self.proprio_tokenizers[e].forward(&proprio)?.unsqueeze(2)?);
        let x = Tensor::cat(&parts, 2)?;
        let s = x.dim(2)?;
        let spatial = sinusoidal_range(s, d, &self.device)?.reshape((1, 1, s, d))?;
        let temporal = sinusoidal_range(t, d, &self.device)?.reshape((1, t, 1, d))?;
        let mut x = x.broadcast_add(&spatial)?.broadcast_add(&temporal)?;

        let lang = self.language_tokens(prompt)?;
        let lang_mask = prompt.mask();
        match &self.encoder {
            Encoder::Factorized(blocks) => {
                let l = lang.dim(1)?;
                let lmask = additive_mask(&lang_mask.reshape((b, 1, 1, l))?)?;
                let causal = causal_mask(t, &self.device)?;
                for blk in blocks {
                    x = blk.forward(&x, &lang, &lmask, &causal)?;
                }
            }
            Encoder::Full(blocks) => {
                let l = lang.dim(1)?;
                let mask = full_attention_mask(lang_mask, t, s)?;
                let mut seq = Tensor::cat(&[lang, x.reshape((b, t * s, d))?], 1)?;
                for blk in blocks {
                    seq = blk.mlp.forward(&blk.attn.forward(&seq, None, Some(&mask))?)?;
                }
                x = seq.narrow(1, l, t * s)?.reshape((b, t, s, d))?;
            }
        }
        Ok(self.encoder_norm.forward(&x)?)
    }

    /// Trainable parameters of one set of embodiment-specific layers (all sets are the same size).
    pub fn projectors_params(&self) -> usize {
        let data = self.varmap.data().lock().expect("varmap poisoned");
        let own = |n: &str| {
            ["proprio_tokenizer.", "action_embedder.", "head."].iter().any(|p| n.starts_with(p))
        };
        data.iter().filter(|(n, _)| own(n)).map(|(_, v)| v.elem_count()).sum::<usize>()
            / self.heads.len()
    }

    /// Which of the embodiment-specific layers observations of `embodiment` go through.
    fn projectors_index(&self, embodiment: Option<usize>) -> Result<usize> {
        match (self.cfg.embodiment_projectors, embodiment) {
            (0, _) => Ok(0),
            (k, Some(e)) if e < k => Ok(e),
            (k, e) => Err(invalid(
                "embodiment",
                format!("{e:?}, this model has a projector for each of embodiments 0..{k}"),
            )),
        }
    }

    /// Prepares encoder output [B, T, S, d] of observations of `embodiment`
    /// (`ObsWindow::embodiment`) for the decoder: each block's cross-attention keys and values,
    /// computed once per observation and reused by every denoising step.
    pub fn context(&self, encoded: &Tensor, embodiment: Option<usize>) -> Result<ObsContext> {
        let (b, t, s, d) = encoded.dims4()?;
        let pooled = self
            .pooled_condition
            .as_ref()
            .map(|mlp| mlp.forward(&encoded.narrow(1, t - 1, 1)?.mean((1, 2))?))
            .transpose()?;
        let ctx = encoded.reshape((b, t * s, d))?;
        let kv = self
            .decoder
            .iter()
            .map(|blk| blk.cross.attn.key_value(&ctx))
            .collect::<candle_core::Result<_>>()?;
        Ok(ObsContext {
            kv,
            pooled,
            mask: alignment_mask(&self.cfg, s, &self.device)?,
            batch: b,
            projectors: self.projectors_index(embodiment)?,
        })
    }

    /// The network output, eps or x0 as `sampler.prediction` says, for `x_t` [B, n, A] at
    /// timesteps `t` [B], given the observations: [B, n, A].
    pub fn denoise(&self, ctx: &ObsContext, x_t: &Tensor, t: &Tensor) -> Result<Tensor> {
        let (b, n, _) = x_t.dims3()?;
        if b != ctx.batch {
            return Err(invalid(
                "noisy actions",
                format!("batch {b} for a context of batch {}", ctx.batch),
            ));
        }
        let d = self.cfg.dim;
        let mut x = self.action_embedders[ctx.projectors]
            .forward(x_t)?
            .broadcast_add(&sinusoidal_range(n, d, &self.device)?)?;
        let mut c = self.timestep_embedder.forward(t)?;
        if let Some(pooled) = &ctx.pooled {
            c = (c + pooled)?;
        }
        for (blk, kv) in self.decoder.iter().zip(&ctx.kv) {
            x = blk.forward(&x, &c, kv, &ctx.mask)?;
        }
        let m = self.final_ada.forward(&c)?;
        Ok(self.heads[ctx.projectors].forward(&modulate(
            &self.final_norm.forward(&x)?,
            &m[0],
            &m[1],
        )?)?)
    }

    fn check_actions(&self, action: &Tensor) -> Result<(usize, usize, usize)> {
        let (b, n, a) = action.dims3()?;
        if n != self.cfg.action_horizon || a != self.cfg.action_dim {
            return Err(invalid(
                "action",
                format!(
                    "[{b}, {n}, {a}], expected [B, {}, {}]",
                    self.cfg.action_horizon, self.cfg.action_dim
                ),
            ));
        }
        Ok((b, n, a))
    }
}

impl Policy for Tenma {
    fn kind(&self) -> &'static str {
        Self::KIND
    }

    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(self.cfg).expect("TenmaConfig serialises")
    }

    fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    fn reseed(&self, seed: u64) {
        *self.rng.lock().expect("rng poisoned") = SmallRng::seed_from_u64(seed);
    }

    /// DDPM loss (eps or x0 target, as `sampler.prediction` says) at timesteps drawn as
    /// `timestep_power` says,
    /// over real (unpadded) steps and active action slots; each window's chunk is noised
    /// `noise_samples` times.
    fn loss(&self, batch: &crate::policy::Batch, rng: &mut SmallRng) -> Result<Tensor> {
        let (b, n, a) = self.check_actions(&batch.action)?;
        let copies = self.cfg.noise_samples;
        let mut ctx =
            self.context(&self.encode(&batch.obs, &batch.prompt)?, batch.obs.embodiment)?;
        let mut weight = batch.action_pad.to_dtype(DType::F32)?.reshape((b, n, 1))?;
        if let Some(m) = &batch.action_mask {
            weight = weight.broadcast_mul(&per_sample(m, b, a, "action mask")?.unsqueeze(1)?)?;
        }
        let mut action = batch.action.clone();
        if copies > 1 {
            ctx.kv = ctx
                .kv
                .iter()
                .map(|kv| kv.repeat_batch(copies))
                .collect::<candle_core::Result<_>>()?;
            ctx.batch = b * copies;
            ctx.pooled = ctx
                .pooled
                .map(|p| {
                    p.unsqueeze(1)?.broadcast_as((b, copies, p.dim(1)?))?.reshape((b * copies, ()))
                })
                .transpose()?;
            let repeat = |t: &Tensor| -> candle_core::Result<Tensor> {
                let (_, n, a) = t.dims3()?;
                t.unsqueeze(1)?.broadcast_as((b, copies, n, a))?.reshape((b * copies, n, a))
            };
            action = repeat(&action)?;
            weight = repeat(&weight)?;
        }
        let bk = b * copies;
        let ts = self.schedule.sample_timesteps(rng, bk, self.cfg.timestep_power);
        let noise = crate::rng::randn(rng, (bk, n, a), &self.device)?;
        let x_t = self.schedule.add_noise(&action, &noise, &ts)?;
        let t = Tensor::from_vec(ts.iter().map(|&k| k as f32).collect(), bk, &self.device)?;
        let pred = self.denoise(&ctx, &x_t, &t)?;
        Ok(denoising_loss(
            &pred,
            self.cfg.sampler.prediction.target(&action, &noise),
            Some(&weight),
        )?)
    }

    /// Encodes once, then runs the DDIM chain from Gaussian noise.
    fn act(&self, obs: &ObsWindow, prompt: &Prompt) -> Result<Tensor> {
        let ctx = self.context(&self.encode(obs, prompt)?, obs.embodiment)?;
        let b = ctx.batch;
        let x = {
            let mut rng = self.rng.lock().expect("rng poisoned");
            crate::rng::randn(
                &mut *rng,
                (b, self.cfg.action_horizon, self.cfg.action_dim),
                &self.device,
            )?
        };
        self.sampler.sample(x, |x, t| {
            Ok(self.denoise(&ctx, x, &timestep_tensor(t, b, &self.device)?)?.detach())
        })
    }
}

impl LoadablePolicy for Tenma {
    type Config = TenmaConfig;
    const KIND: &'static str = "tenma";

    fn new(cfg: TenmaConfig, dev: &Device) -> Result<Self> {
        Self::build(cfg, dev)
    }

    fn config(&self) -> &TenmaConfig {
        &self.cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{Batch, full_action_pad};
    use crate::rng::randn;
    use crate::train::{OptimConfig, Trainer};

    fn tiny(attention: EncoderAttention) -> TenmaConfig {
        TenmaConfig {
            dim: 16,
            num_heads: 2,
            encoder_layers: 1,
            decoder_layers: 1,
            mlp_ratio: 2,
            obs_horizon: 2,
            action_horizon: 4,
            proprio_dim: 6,
            action_dim: 3,
            vision: VisionInput::Patch { patch_size: 4 },
            language: LanguageInput::Learned { vocab_size: 11, dim: 8 },
            encoder_attention: attention,
            obs_alignment: ObsAlignment::Chunked,
            train_timesteps: 1000,
            noise_samples: 1,
            timestep_power: 1.0,
            pooled_condition: false,
            embodiment_projectors: 0,
            sampler: TenmaConfig::paper().sampler,
            timestep_freq_dim: 16,
            norm_eps: 1e-6,
            seed: 0,
        }
    }

    /// Random observations for `b` samples with cameras of the given (H, W).
    fn inputs(
        cfg: &TenmaConfig,
        b: usize,
        cams: &[(usize, usize)],
        seed: u64,
    ) -> Result<(ObsWindow, Prompt)> {
        let dev = Device::Cpu;
        let mut rng = SmallRng::seed_from_u64(seed);
        let t = cfg.obs_horizon;
        let cameras = cams
            .iter()
            .map(|&(h, w)| {
                Ok(Camera::Pixels(
                    randn(&mut rng, (b, t, 3, h, w), &dev)?.affine(0.25, 0.5)?.clamp(0f32, 1f32)?,
                ))
            })
            .collect::<Result<_>>()?;
        let proprio = (randn(&mut rng, (b, t, cfg.proprio_dim), &dev)? * 0.5)?;
        let mut mask = vec![1f32; cfg.proprio_dim];
        mask[cfg.proprio_dim - 1] = 0.0;
        let proprio_mask = Tensor::from_vec(mask, cfg.proprio_dim, &dev)?;
        let ids: Vec<u32> = (0..b * 3).map(|i| ((i as u64 * 7 + seed) % 11) as u32).collect();
        let mut pmask = vec![1f32; b * 3];
        pmask[2] = 0.0; // sample 0 has a padded prompt
        let prompt = Prompt::Tokens {
            ids: Tensor::from_vec(ids, (b, 3), &dev)?,
            mask: Tensor::from_vec(pmask, (b, 3), &dev)?,
        };
        Ok((ObsWindow { cameras, proprio, proprio_mask, embodiment: None }, prompt))
    }

    fn batch(cfg: &TenmaConfig, b: usize, cams: &[(usize, usize)], seed: u64) -> Result<Batch> {
        let (obs, prompt) = inputs(cfg, b, cams, seed)?;
        let mut rng = SmallRng::seed_from_u64(seed + 100);
        let action =
            (randn(&mut rng, (b, cfg.action_horizon, cfg.action_dim), &Device::Cpu)? * 0.3)?;
        let action_pad = full_action_pad(b, cfg.action_horizon, &Device::Cpu)?;
        Ok(Batch { obs, prompt, action, action_pad, action_mask: None, action_history: None })
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    /// Replaces timestep 1 of every camera and of the proprioception with other values.
    fn change_timestep_1(obs: &ObsWindow, other: &ObsWindow) -> Result<ObsWindow> {
        let mix = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
            Ok(Tensor::cat(&[a.narrow(1, 0, 1)?, b.narrow(1, 1, 1)?], 1)?)
        };
        let cameras = obs
            .cameras
            .iter()
            .zip(&other.cameras)
            .map(|(a, b)| match (a, b) {
                (Camera::Pixels(a), Camera::Pixels(b)) => Ok(Camera::Pixels(mix(a, b)?)),
                _ => unreachable!("tests use pixels"),
            })
            .collect::<Result<_>>()?;
        Ok(ObsWindow {
            cameras,
            proprio: mix(&obs.proprio, &other.proprio)?,
            proprio_mask: obs.proprio_mask.clone(),
            embodiment: obs.embodiment,
        })
    }

    #[test]
    fn noise_samples_equal_training_on_repeated_windows() -> Result<()> {
        // K noisy copies per window must be exactly the K = 1 loss on a batch where every window
        // appears K times in a row (same weights, same noise stream), and give the same gradients;
        // with the pooled conditioning too, which is repeated per copy like the keys and values.
        for pooled_condition in [false, true] {
            let cfg = TenmaConfig {
                noise_samples: 3,
                pooled_condition,
                ..tiny(EncoderAttention::Factorized)
            };
            let copies = Tenma::new(cfg, &Device::Cpu)?;
            let plain = Tenma::new(TenmaConfig { noise_samples: 1, ..cfg }, &Device::Cpu)?;
            let b = batch(&cfg, 2, &[(8, 8), (8, 8)], 3)?;
            let rep = Tensor::new(&[0u32, 0, 0, 1, 1, 1], &Device::Cpu)?;
            let r = |t: &Tensor| t.index_select(&rep, 0);
            let Prompt::Tokens { ids, mask } = &b.prompt else { unreachable!("tokens") };
            let repeated = Batch {
                obs: ObsWindow {
                    cameras: b
                        .obs
                        .cameras
                        .iter()
                        .map(|c| match c {
                            Camera::Pixels(p) => Ok(Camera::Pixels(r(p)?)),
                            _ => unreachable!("pixels"),
                        })
                        .collect::<Result<_>>()?,
                    proprio: r(&b.obs.proprio)?,
                    proprio_mask: b.obs.proprio_mask.clone(),
                    embodiment: b.obs.embodiment,
                },
                prompt: Prompt::Tokens { ids: r(ids)?, mask: r(mask)? },
                action: r(&b.action)?,
                action_pad: r(&b.action_pad)?,
                action_mask: None,
                action_history: None,
            };
            let noise = || SmallRng::seed_from_u64(5);
            let (lk, l1) = (copies.loss(&b, &mut noise())?, plain.loss(&repeated, &mut noise())?);
            let (vk, v1) = (lk.to_scalar::<f32>()?, l1.to_scalar::<f32>()?);
            assert!((vk - v1).abs() <= 1e-5 * v1.abs(), "pooled {pooled_condition}: {vk} vs {v1}");
            let (gk, g1) = (lk.backward()?, l1.backward()?);
            for (name, var) in copies.varmap.data().lock().unwrap().iter() {
                let other = &plain.varmap.data().lock().unwrap()[name];
                let (a, b) = (
                    gk.get(var.as_tensor()).expect("grad"),
                    g1.get(other.as_tensor()).expect("grad"),
                );
                let scale = b.abs()?.max_all()?.to_scalar::<f32>()?.max(1e-6);
                assert!(
                    max_diff(a, b) <= 1e-4 * scale,
                    "pooled {pooled_condition}: {name}: gradients differ"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn a_stem_without_keypoints_serialises_as_before_keypoints_existed() {
        let plain =
            VisionInput::Stem { patch_size: 16, width: 16, keypoints: 0, grid_positions: false };
        let json = serde_json::to_value(plain).unwrap();
        assert_eq!(json, serde_json::json!({ "kind": "stem", "patch_size": 16, "width": 16 }));
        assert_eq!(serde_json::from_value::<VisionInput>(json).unwrap(), plain);
        let with =
            VisionInput::Stem { patch_size: 16, width: 16, keypoints: 8, grid_positions: false };
        assert_eq!(
            serde_json::from_value::<VisionInput>(serde_json::to_value(with).unwrap()).unwrap(),
            with
        );
    }

    /// The per-embodiment variant: each embodiment's windows go through its own proprio
    /// tokenizer, action embedder and head (named `.k`), so the same window as another
    /// embodiment's gives another chunk; each embodiment adds exactly one set's parameters, and
    /// a window that names no embodiment, or one past the count, is refused.
    #[test]
    fn per_embodiment_projectors_route_each_embodiment_through_its_own_layers() -> Result<()> {
        let shared = Tenma::new(tiny(EncoderAttention::Factorized), &Device::Cpu)?;
        let per = |k| {
            Tenma::new(
                TenmaConfig { embodiment_projectors: k, ..tiny(EncoderAttention::Factorized) },
                &Device::Cpu,
            )
        };
        let (one, three) = (per(1)?, per(3)?);
        let set = shared.projectors_params();
        assert_eq!(one.num_params(), shared.num_params());
        assert_eq!(three.num_params(), shared.num_params() + 2 * set);
        let names: Vec<String> = three.varmap().data().lock().unwrap().keys().cloned().collect();
        assert!(
            names.iter().any(|n| n.starts_with("head.2."))
                && !names.iter().any(|n| n.starts_with("head.3")),
            "{names:?}"
        );
        let mut b = batch(&tiny(EncoderAttention::Factorized), 2, &[(8, 8)], 1)?;
        let chunk = |m: &Tenma, obs: &ObsWindow| -> Result<Vec<f32>> {
            m.reseed(5);
            Ok(m.act(obs, &b.prompt)?.flatten_all()?.to_vec1()?)
        };
        b.obs.embodiment = Some(0);
        let first = chunk(&three, &b.obs)?;
        let mut other = b.obs.clone();
        other.embodiment = Some(2);
        assert_ne!(first, chunk(&three, &other)?, "embodiments 0 and 2 share their layers");
        assert_eq!(first, chunk(&three, &b.obs)?);
        for bad in [None, Some(3)] {
            let obs = ObsWindow { embodiment: bad, ..b.obs.clone() };
            let err = three.act(&obs, &b.prompt).unwrap_err().to_string();
            assert!(err.contains("embodiment"), "{err}");
        }
        // The shared model ignores which embodiment a window names.
        let plain = ObsWindow { embodiment: None, ..b.obs.clone() };
        assert_eq!(chunk(&shared, &b.obs)?, chunk(&shared, &plain)?);
        Ok(())
    }

    #[test]
    fn shapes_for_1_2_and_4_cameras() -> Result<()> {
        let stem = |keypoints| TenmaConfig {
            vision: VisionInput::Stem { patch_size: 4, width: 4, keypoints, grid_positions: false },
            ..tiny(EncoderAttention::Factorized)
        };
        for cfg in
            [tiny(EncoderAttention::Factorized), tiny(EncoderAttention::Full), stem(0), stem(3)]
        {
            let attention = cfg.encoder_attention;
            let model = Tenma::new(cfg, &Device::Cpu)?;
            let extra = cfg.vision.keypoint_tokens();
            for cams in [vec![(8, 8)], vec![(8, 8), (8, 12)], vec![(8, 8); 4]] {
                let b = batch(&cfg, 2, &cams, 1)?;
                let tokens: Vec<usize> =
                    cams.iter().map(|(h, w)| (h / 4) * (w / 4) + extra).collect();
                let enc = model.encode(&b.obs, &b.prompt)?;
                assert_eq!(enc.dims(), &[2, 2, Tenma::tokens_per_timestep(&tokens), 16]);
                let act = model.act(&b.obs, &b.prompt)?;
                assert_eq!(act.dims(), &[2, 4, 3]);
                let loss = model.loss(&b, &mut SmallRng::seed_from_u64(0))?.to_scalar::<f32>()?;
                assert!(
                    loss.is_finite() && loss > 0.0,
                    "{attention:?} {} cameras: loss {loss}",
                    cams.len()
                );
            }
        }
        Ok(())
    }

    #[test]
    fn precomputed_tokens_embeddings_and_per_sample_masks() -> Result<()> {
        let cfg = TenmaConfig {
            vision: VisionInput::Tokens {
                dim: 12,
                per_camera: None,
                encoder: FrozenEncoder::Dinov2Small,
            },
            language: LanguageInput::Embeddings { dim: 6 },
            ..tiny(EncoderAttention::Factorized)
        };
        let model = Tenma::new(cfg, &Device::Cpu)?;
        let dev = Device::Cpu;
        let mut rng = SmallRng::seed_from_u64(8);
        let cameras = vec![
            Camera::Tokens(randn(&mut rng, (2, 2, 5, 12), &dev)?),
            Camera::Tokens(randn(&mut rng, (2, 2, 3, 12), &dev)?),
        ];
        let masks = Tensor::new(&[[1f32, 1., 1., 0., 0., 0.], [1., 1., 1., 1., 1., 1.]], &dev)?;
        let obs = ObsWindow {
            cameras,
            proprio: randn(&mut rng, (2, 2, 6), &dev)?,
            proprio_mask: masks,
            embodiment: None,
        };
        let prompt = Prompt::Embeddings {
            embeddings: randn(&mut rng, (2, 4, 6), &dev)?,
            mask: Tensor::ones((2, 4), DType::F32, &dev)?,
        };
        assert_eq!(
            model.encode(&obs, &prompt)?.dims(),
            &[2, 2, Tenma::tokens_per_timestep(&[5, 3]), 16]
        );
        assert_eq!(model.act(&obs, &prompt)?.dims(), &[2, 4, 3]);
        let action_mask = Some(Tensor::new(&[[1f32, 0., 1.], [1., 1., 1.]], &dev)?);
        let action = randn(&mut rng, (2, 4, 3), &dev)?;
        let batch = Batch {
            obs: obs.clone(),
            prompt: prompt.clone(),
            action,
            action_pad: full_action_pad(2, 4, &dev)?,
            action_mask,
            action_history: None,
        };
        assert!(
            model.loss(&batch, &mut SmallRng::seed_from_u64(0))?.to_scalar::<f32>()?.is_finite()
        );
        // Inputs that do not match the configuration are refused with a reason.
        let (pixels, _) = inputs(&tiny(EncoderAttention::Factorized), 2, &[(8, 8)], 0)?;
        let m = model
            .encode(&ObsWindow { cameras: pixels.cameras, ..obs.clone() }, &prompt)
            .err()
            .unwrap()
            .to_string();
        assert!(m.contains("pixels") && m.contains("Tokens"), "{m}");
        let bad =
            ObsWindow { proprio_mask: Tensor::ones(5, DType::F32, &dev)?, embodiment: None, ..obs };
        assert!(model.encode(&bad, &prompt).err().unwrap().to_string().contains("proprio mask"));
        Ok(())
    }

    #[test]
    fn encoder_is_causal_in_time() -> Result<()> {
        for attention in [EncoderAttention::Factorized, EncoderAttention::Full] {
            let cfg = TenmaConfig { encoder_layers: 2, ..tiny(attention) };
            let model = Tenma::new(cfg, &Device::Cpu)?;
            let cams = [(8, 8), (4, 8)];
            let (obs, prompt) = inputs(&cfg, 2, &cams, 3)?;
            let (other, _) = inputs(&cfg, 2, &cams, 4)?;
            let changed = change_timestep_1(&obs, &other)?;
            let (a, b) = (model.encode(&obs, &prompt)?, model.encode(&changed, &prompt)?);
            let past = max_diff(&a.narrow(1, 0, 1)?, &b.narrow(1, 0, 1)?);
            let present = max_diff(&a.narrow(1, 1, 1)?, &b.narrow(1, 1, 1)?);
            assert!(
                past < 1e-6,
                "{attention:?}: a later timestep changed an earlier output by {past}"
            );
            assert!(
                present > 1e-3,
                "{attention:?}: the changed timestep did not change ({present})"
            );
        }
        Ok(())
    }

    #[test]
    fn decoder_cross_attention_sees_only_its_timestep() -> Result<()> {
        assert_eq!(
            (0..16).map(|j| action_obs_timestep(ObsAlignment::Chunked, j, 16, 2)).sum::<usize>(),
            8
        );
        assert_eq!(action_obs_timestep(ObsAlignment::Chunked, 7, 16, 2), 0);
        assert_eq!(action_obs_timestep(ObsAlignment::Chunked, 8, 16, 2), 1);
        for (alignment, sees) in
            [(ObsAlignment::Chunked, [0, 0, 1, 1]), (ObsAlignment::Latest, [1, 1, 1, 1])]
        {
            let cfg =
                TenmaConfig { obs_alignment: alignment, ..tiny(EncoderAttention::Factorized) };
            let model = Tenma::new(cfg, &Device::Cpu)?;
            let s = 3;
            let mut rng = SmallRng::seed_from_u64(5);
            let dev = Device::Cpu;
            let x = randn(&mut rng, (1, 4, 16), &dev)?;
            let ctx = randn(&mut rng, (1, 2 * s, 16), &dev)?;
            let mask = alignment_mask(&cfg, s, &dev)?;
            let cross = &model.decoder[0].cross;
            let base = cross.forward(&x, Some(&ctx), Some(&mask))?;
            for changed_t in 0..2 {
                let noise = randn(&mut rng, (1, s, 16), &dev)?;
                let parts = (0..2).map(|t| {
                    if t == changed_t { Ok(noise.clone()) } else { ctx.narrow(1, t * s, s) }
                });
                let ctx2 = Tensor::cat(&parts.collect::<candle_core::Result<Vec<_>>>()?, 1)?;
                let out = cross.forward(&x, Some(&ctx2), Some(&mask))?;
                for (j, &tau) in sees.iter().enumerate() {
                    let d = max_diff(&base.narrow(1, j, 1)?, &out.narrow(1, j, 1)?);
                    if tau == changed_t {
                        assert!(d > 1e-4, "{alignment:?}: action {j} ignores its timestep {tau}");
                    } else {
                        assert!(
                            d < 1e-6,
                            "{alignment:?}: action {j} saw timestep {changed_t} ({d})"
                        );
                    }
                }
            }
        }
        Ok(())
    }

    #[test]
    fn every_variable_receives_a_gradient() -> Result<()> {
        let stem =
            VisionInput::Stem { patch_size: 4, width: 4, keypoints: 3, grid_positions: false };
        for (attention, vision, pooled_condition) in [
            (EncoderAttention::Factorized, tiny(EncoderAttention::Factorized).vision, false),
            (EncoderAttention::Full, tiny(EncoderAttention::Full).vision, false),
            (EncoderAttention::Factorized, stem, true),
        ] {
            let cfg = TenmaConfig {
                encoder_layers: 2,
                decoder_layers: 2,
                vision,
                pooled_condition,
                ..tiny(attention)
            };
            let model = Tenma::new(cfg, &Device::Cpu)?;
            let b = batch(&cfg, 3, &[(8, 8), (4, 4)], 7)?;
            // AdaLN-zero gates are zero at init, which zeroes the gradients of the branches they
            // gate; one update opens them, after which every variable must learn.
            let opt =
                OptimConfig { lr: 1e-2, warmup_steps: 0, ema_decay: None, ..OptimConfig::paper() };
            let mut trainer = Trainer::new(model.varmap(), opt)?;
            let rng = &mut SmallRng::seed_from_u64(0);
            trainer.step(&model.loss(&b, rng)?)?;
            let grads = model.loss(&b, rng)?.backward()?;
            let vars = model.varmap().data().lock().unwrap();
            let mut dead: Vec<&String> = vars
                .iter()
                .filter(|(_, v)| {
                    grads.get(v.as_tensor()).is_none_or(|g| {
                        g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() == 0.0
                    })
                })
                .map(|(k, _)| k)
                .collect();
            dead.sort();
            assert!(vars.len() > 50, "{} variables", vars.len());
            let stem_vars = vars.keys().filter(|k| k.starts_with("vision_stem.")).count();
            // Two merge steps (linear weight and bias, norm weight) and the keypoint logits.
            assert_eq!(stem_vars, if vision == stem { 8 } else { 0 }, "{vision:?}: stem variables");
            let keypoint_vars =
                vars.keys().filter(|k| k.starts_with("keypoint_tokenizer.")).count();
            assert_eq!(
                keypoint_vars > 0,
                vision == stem,
                "{vision:?}: keypoint tokenizer variables"
            );
            let pooled_vars = vars.keys().filter(|k| k.starts_with("pooled_condition.")).count();
            assert_eq!(
                pooled_vars,
                if pooled_condition { 4 } else { 0 },
                "pooled condition variables"
            );
            assert!(
                dead.is_empty(),
                "{attention:?}: {} of {} variables got no gradient: {dead:?}",
                dead.len(),
                vars.len()
            );
        }
        Ok(())
    }

    #[test]
    fn gradients_match_finite_differences() -> Result<()> {
        let cfg = tiny(EncoderAttention::Factorized);
        let model = Tenma::new(cfg, &Device::Cpu)?;
        let b = batch(&cfg, 2, &[(8, 8)], 4)?;
        let opt =
            OptimConfig { lr: 1e-2, warmup_steps: 0, ema_decay: None, ..OptimConfig::paper() };
        Trainer::new(model.varmap(), opt)?
            .step(&model.loss(&b, &mut SmallRng::seed_from_u64(0))?)?; // open the AdaLN-zero gates
        let noise = || SmallRng::seed_from_u64(1); // the same timesteps and noise every time
        let loss =
            |m: &Tenma| -> Result<f64> { Ok(m.loss(&b, &mut noise())?.to_scalar::<f32>()? as f64) };
        let grads = model.loss(&b, &mut noise())?.backward()?;
        let vars = model.varmap().data().lock().unwrap().clone();
        for name in [
            "encoder.0.temporal.attn.q.weight",
            "encoder.0.state.attn.k_norm.weight",
            "encoder.0.language.attn.v.weight",
            "decoder.0.ada.weight",
            "decoder.0.cross.attn.k.weight",
            "modality_token",
            "vision_tokenizer.norm.weight",
            "language_embedding.weight",
            "timestep_embedder.fc1.weight",
            "head.fc2.bias",
        ] {
            let var = &vars[name];
            let g = grads.get(var.as_tensor()).unwrap().flatten_all()?.to_vec1::<f32>()?;
            let i = (0..g.len()).max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs())).unwrap();
            let orig = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let h = 1e-2f32;
            let at = |delta: f32| -> Result<f64> {
                let mut v = orig.clone();
                v[i] += delta;
                var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu)?)?;
                loss(&model)
            };
            let fd = (at(h)? - at(-h)?) / (2.0 * h as f64);
            at(0.0)?;
            let an = g[i] as f64;
            assert!(
                (fd - an).abs() <= 0.01 * an.abs() + 1e-4,
                "{name}[{i}]: backward {an}, finite difference {fd}"
            );
        }
        Ok(())
    }

    fn temp_dir(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("tenma-test-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn save_and_load_give_identical_outputs() -> Result<()> {
        let cfg = tiny(EncoderAttention::Factorized);
        let dev = Device::Cpu;
        let model = Tenma::new(cfg, &dev)?;
        // Move the weights away from the seeded init so a silently fresh model would differ.
        let b = batch(&cfg, 2, &[(8, 8)], 2)?;
        let mut trainer = Trainer::new(
            model.varmap(),
            OptimConfig { lr: 1e-2, warmup_steps: 0, ..OptimConfig::paper() },
        )?;
        let rng = &mut SmallRng::seed_from_u64(0);
        for _ in 0..3 {
            trainer.step(&model.loss(&b, rng)?)?;
        }
        let dir = temp_dir("roundtrip");
        model.save(&dir)?;
        let loaded = Tenma::load(&dir, &dev)?;
        // The harness holds policies as trait objects.
        let boxed: Box<dyn Policy> = Box::new(Tenma::load(&dir, &dev)?);
        assert_eq!(boxed.kind(), "tenma");
        assert_eq!(boxed.config_json(), model.config_json());
        assert_eq!(loaded.config(), model.config());
        assert_eq!(loaded.num_params(), model.num_params());
        let fresh = Tenma::new(cfg, &dev)?;
        let t = Tensor::new(&[500f32, 3.0], &dev)?;
        let x = (b.action.clone() * 2.0)?;
        let out = |m: &Tenma| {
            m.denoise(
                &m.context(&m.encode(&b.obs, &b.prompt).unwrap(), b.obs.embodiment).unwrap(),
                &x,
                &t,
            )
            .unwrap()
        };
        assert_eq!(max_diff(&out(&model), &out(&loaded)), 0.0);
        assert!(max_diff(&out(&model), &out(&fresh)) > 1e-4, "training did not change the weights");
        model.reseed(9);
        loaded.reseed(9);
        assert_eq!(max_diff(&model.act(&b.obs, &b.prompt)?, &loaded.act(&b.obs, &b.prompt)?), 0.0);
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    #[test]
    fn mismatched_checkpoints_are_refused() -> Result<()> {
        let cfg = tiny(EncoderAttention::Factorized);
        let dev = Device::Cpu;
        let dir = temp_dir("mismatch");
        Tenma::new(cfg, &dev)?.save(&dir)?;
        let write_cfg = |c: &TenmaConfig| {
            let doc = serde_json::json!({ "policy": "tenma", "config": c });
            std::fs::write(dir.join("config.json"), doc.to_string()).unwrap();
        };
        let msg = |r: Result<Tenma>| r.err().expect("load must fail").to_string();

        let other = TenmaConfig { decoder_layers: 2, ..cfg };
        let m = msg(Tenma::load_expecting(&dir, &dev, &other));
        assert!(m.contains("config.json") && m.contains("differs"), "{m}");

        write_cfg(&TenmaConfig { dim: 32, num_heads: 2, ..cfg });
        let m = msg(Tenma::load(&dir, &dev));
        assert!(
            m.contains("model.safetensors") && m.contains("shape") && m.contains("expects [32"),
            "{m}"
        );

        write_cfg(&other);
        let m = msg(Tenma::load(&dir, &dev));
        assert!(
            m.contains("model.safetensors") && m.contains("decoder.1.") && m.contains("missing"),
            "{m}"
        );

        write_cfg(&TenmaConfig { decoder_layers: 0, ..cfg });
        let m = msg(Tenma::load(&dir, &dev));
        assert!(m.contains("decoder.0.") && m.contains("not part of the model"), "{m}");

        std::fs::write(dir.join("config.json"), r#"{"policy": "dit", "config": {}}"#).unwrap();
        assert!(msg(Tenma::load(&dir, &dev)).contains("\"dit\""));

        write_cfg(&cfg);
        std::fs::remove_file(dir.join("model.safetensors")).unwrap();
        let m = msg(Tenma::load(&dir, &dev));
        assert!(m.contains("model.safetensors") && m.contains("not found"), "{m}");
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }
}
