//! An Octo-style policy (Octo Model Team 2024), as summarised in `shared/paper/baselines.md`:
//! SmallStem16 image tokenizers, a block-causal transformer with one readout token per
//! observation step, and an MLP-ResNet diffusion head on the readout embedding.
//!
//! Sequence: [prompt tokens; for each observation step t: every camera's tokens, one
//! proprioception token, a copy of the prompt tokens (`repeat_task_tokens`), the readout token].
//! Prompt tokens see (valid) prompt tokens; observation tokens, the copies among them, see the
//! prompt and observation tokens of steps <= t; readout t sees the prompt, observation tokens of
//! steps <= t and the readouts of steps <= t; nothing else attends to a readout (`octo_module.py`
//! and `block_transformer.py`; [`block_causal`]). The head denoises a whole
//! flattened chunk from one step's readout: in training every step's, each against the chunk
//! starting at its own observation frame (`action_heads.py`, `DiffusionActionHead.loss`), when
//! acting the last step's. 20 steps of the cosine schedule, DDPM ancestral sampling with x
//! clipped to +-5 after every step.
//!
//! Proprioception: Octo's released models take none; the harness gives every policy the same
//! observations, so it enters as one Dense token per step (Octo's fine-tuning recipe adds a
//! proprio tokenizer the same way).

use std::sync::Mutex;

use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{Embedding, GroupNorm, VarBuilder, VarMap, embedding, group_norm};
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};

use crate::baseline::{
    BaselineVision, FeedForward, Gelu, LossDraws, SamplerChain, check_obs, chunk_and_weight,
    diffusion_loss, dropout, masked_proprio, pixels, repeat_samples, xavier,
};
use crate::diffusion::{Ddpm, DdpmConfig, DdpmVariance, DiffusionRecipe, NoiseSchedule};
use crate::error::{Result, invalid};
use crate::inputs::{LanguageInput, per_sample};
use crate::nn::{
    Attention, AttentionConfig, LayerNorm, Linear, additive_mask, linear, seeded_var_builder, silu,
};
use crate::policy::{
    ActionHistory, Batch, ObsWindow, Policy, Prompt, loadable_policy, policy_plumbing, sampling_rng,
};
use crate::standardizer::NUM_SLOTS;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OctoConfig {
    pub dim: usize,
    pub num_heads: usize,
    pub layers: usize,
    pub mlp_dim: usize,
    pub obs_horizon: usize,
    pub action_horizon: usize,
    pub proprio_dim: usize,
    pub action_dim: usize,
    /// One tokenizer per camera, so the count is part of the model.
    pub num_cameras: usize,
    /// Side of the (square) camera images: the learned position table has (side / 16)² entries.
    pub image_size: usize,
    /// SmallStem16's conv widths (Octo: 32, 96, 192, 384) and the 1x1 conv's output width.
    pub stem_widths: [usize; 4],
    pub stem_features: usize,
    /// Octo's SmallStem16 per camera, or the controlled comparison's tokens.
    #[serde(default)]
    pub vision: BaselineVision,
    pub language: LanguageInput,
    /// Prompt tokens the learned position table covers (Octo: 16).
    pub max_prompt_tokens: usize,
    /// A copy of the prompt tokens among every step's observation tokens, which that step's
    /// observations and readout attend to (Octo's `repeat_task_tokens`, set by its pretraining
    /// config). On in [`OctoConfig::paper`]; configs written before it existed read as off.
    #[serde(default)]
    pub repeat_task_tokens: bool,
    pub dropout: f64,
    /// The diffusion head: MLP-ResNet width, blocks, and the time features' width.
    pub head_dim: usize,
    pub head_blocks: usize,
    pub time_dim: usize,
    pub diffusion_steps: usize,
    /// None: the authors' diffusion (`diffusion_steps` of the cosine schedule, uniform
    /// timesteps, the noise as target, DDPM with x clipped to +-5). Some: the controlled
    /// comparison's shared recipe replaces all of it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe: Option<DiffusionRecipe>,
    pub seed: u64,
}

impl OctoConfig {
    /// Octo-Base: d = 768, 12 layers, 12 heads, MLP 3072; SmallStem16 per camera on 128 px
    /// images would give 64 tokens, on our 96 px ones 36; frozen T5-base prompt embeddings (768
    /// wide, 16 tokens), repeated at every step as Octo's pretraining config does; head 256
    /// wide, 3 blocks, 32 time features; 20 diffusion steps.
    pub fn paper() -> Self {
        Self {
            dim: 768,
            num_heads: 12,
            layers: 12,
            mlp_dim: 3072,
            obs_horizon: 2,
            action_horizon: 16,
            proprio_dim: NUM_SLOTS,
            action_dim: NUM_SLOTS,
            num_cameras: 4,
            image_size: 96,
            stem_widths: [32, 96, 192, 384],
            stem_features: 512,
            vision: BaselineVision::Own,
            language: LanguageInput::Embeddings { dim: 768 },
            max_prompt_tokens: 16,
            repeat_task_tokens: true,
            dropout: 0.0,
            head_dim: 256,
            head_blocks: 3,
            time_dim: 32,
            diffusion_steps: 20,
            recipe: None,
            seed: 0,
        }
    }

    fn image_tokens(&self) -> usize {
        match self.vision {
            BaselineVision::Own => (self.image_size / 16).pow(2),
            BaselineVision::Tokens { per_camera, .. } => per_camera,
        }
    }

    /// Tokens per observation step for a prompt of `prompt_len` tokens: every camera's,
    /// proprio, the prompt's copy if repeated, readout.
    pub fn tokens_per_step(&self, prompt_len: usize) -> usize {
        let copy = if self.repeat_task_tokens { prompt_len } else { 0 };
        self.num_cameras * self.image_tokens() + 2 + copy
    }
}

/// A 3x3 stride-2 convolution with weight standardisation (per output channel, zero mean and
/// unit variance over its inputs; Qiao et al. 2019), as Octo's `StdConv`.
#[derive(Debug, Clone)]
struct StdConv {
    weight: Tensor,
    bias: Tensor,
}

impl StdConv {
    fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(
            (cout, cin, 3, 3),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bias = vb.get_with_hints(cout, "bias", candle_nn::init::ZERO)?;
        Ok(Self { weight, bias })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let cout = self.weight.dim(0)?;
        let flat = self.weight.reshape((cout, ()))?;
        let centred = flat.broadcast_sub(&flat.mean_keepdim(1)?)?;
        let std = (centred.sqr()?.mean_keepdim(1)? + 1e-5)?.sqrt()?;
        let w = centred.broadcast_div(&std)?.reshape(self.weight.shape())?;
        let y = x.conv2d(&w, 1, 2, 1, 1)?;
        Ok(y.broadcast_add(&self.bias.reshape((1, cout, 1, 1))?)?)
    }
}

/// SmallStem16: 4 x [StdConv 3x3/2 -> GroupNorm -> ReLU], then a 1x1 conv: 16x downsampling.
#[derive(Debug, Clone)]
struct SmallStem {
    convs: Vec<(StdConv, GroupNorm)>,
    out: candle_nn::Conv2d,
}

impl SmallStem {
    fn new(cfg: &OctoConfig, vb: VarBuilder) -> Result<Self> {
        let mut cin = 3;
        let mut convs = Vec::with_capacity(4);
        for (i, &w) in cfg.stem_widths.iter().enumerate() {
            // flax's GroupNorm default: 32 groups (fewer where the layer is narrower).
            let groups = (1..=32.min(w)).rev().find(|g| w % g == 0).unwrap_or(1);
            convs.push((
                StdConv::new(cin, w, vb.pp(format!("conv.{i}")))?,
                group_norm(groups, w, 1e-6, vb.pp(format!("norm.{i}")))?,
            ));
            cin = w;
        }
        let out =
            candle_nn::conv2d(cin, cfg.stem_features, 1, Default::default(), vb.pp("embedding"))?;
        Ok(Self { convs, out })
    }

    /// [N, 3, H, W] in [0, 1] -> [N, (H/16)(W/16), features].
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.affine(2.0, -1.0)?;
        for (conv, norm) in &self.convs {
            x = norm.forward(&conv.forward(&x)?)?.relu()?;
        }
        let x = self.out.forward(&x)?;
        Ok(x.flatten_from(2)?.transpose(1, 2)?)
    }
}

/// Pre-LN transformer block.
#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: FeedForward,
}

impl Block {
    fn forward(
        &self,
        x: &Tensor,
        mask: &Tensor,
        p: f64,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let h = self.attn.forward(&self.norm1.forward(x)?, None, Some(mask))?;
        let x = (x + dropout(&h, p, rng.as_deref_mut())?)?;
        let h = self.mlp.forward(&self.norm2.forward(&x)?, p, rng.as_deref_mut())?;
        Ok((&x + dropout(&h, p, rng)?)?)
    }
}

/// The structural block-causal mask, [N, N] with N = L + h S (S tokens per step, the readout
/// last): who may attend to whom, by Octo's rules (`octo_module.py`, `AttentionRule.CAUSAL`
/// being "other.timestep <= self.timestep"). Task (prompt) tokens see task tokens. Observation
/// tokens, the per-step task copies among them, see task tokens and observation tokens of steps
/// <= t. Readout t sees task tokens, observation tokens of steps <= t, and its own group's
/// readouts of steps <= t. Nothing but a readout attends to a readout.
pub fn block_causal(prompt_len: usize, steps: usize, per_step: usize) -> Vec<Vec<bool>> {
    let n = prompt_len + steps * per_step;
    // (step, is_readout) of token i; None for prompt tokens.
    let group = |i: usize| {
        (i >= prompt_len)
            .then(|| ((i - prompt_len) / per_step, (i - prompt_len) % per_step == per_step - 1))
    };
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| match (group(i), group(j)) {
                    (_, None) => true,
                    (None, Some(_)) => false,
                    (Some((_, false)), Some((_, true))) => false,
                    (Some((ti, _)), Some((tj, _))) => tj <= ti,
                })
                .collect()
        })
        .collect()
}

pub struct Octo {
    cfg: OctoConfig,
    varmap: VarMap,
    device: Device,
    stems: Vec<SmallStem>,
    image_proj: Vec<Linear>,
    image_pos: Vec<Tensor>,
    proprio: Linear,
    readout: Tensor,
    step_pos: Tensor,
    language_embedding: Option<Embedding>,
    prompt_proj: Linear,
    prompt_pos: Tensor,
    blocks: Vec<Block>,
    final_norm: LayerNorm,
    fourier: Tensor,
    time_mlp: (Linear, Linear),
    head_in: Linear,
    head_blocks: Vec<(LayerNorm, Linear, Linear)>,
    head_out: Linear,
    schedule: NoiseSchedule,
    sampler: SamplerChain,
    rng: Mutex<SmallRng>,
}

const POS_INIT: candle_nn::Init = candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 };

impl Octo {
    fn build(cfg: OctoConfig, dev: &Device) -> Result<Self> {
        if !cfg.dim.is_multiple_of(cfg.num_heads) || cfg.image_size < 16 {
            return Err(invalid(
                "Octo config",
                "dim must divide into the heads; images need >= 16 px",
            ));
        }
        if let Some(r) = cfg.recipe {
            r.validate()?;
        }
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, cfg.seed, DType::F32, dev);
        let d = cfg.dim;
        let (h, n_img) = (cfg.obs_horizon, cfg.image_tokens());
        let mut stems = Vec::new();
        let mut image_proj = Vec::new();
        let mut image_pos = Vec::new();
        for i in 0..cfg.num_cameras {
            let vb = vb.pp(format!("cameras.{i}"));
            let width = match cfg.vision {
                BaselineVision::Own => {
                    stems.push(SmallStem::new(&cfg, vb.pp("stem"))?);
                    cfg.stem_features
                }
                BaselineVision::Tokens { dim, .. } => dim,
            };
            image_proj.push(linear(width, d, vb.pp("proj"))?);
            image_pos.push(vb.get_with_hints((h, n_img, d), "pos", POS_INIT)?);
        }
        let (language_embedding, width) = match cfg.language {
            LanguageInput::Learned { vocab_size, dim } => {
                (Some(embedding(vocab_size, dim, vb.pp("language_embedding"))?), dim)
            }
            LanguageInput::Embeddings { dim } => (None, dim),
        };
        let blocks = (0..cfg.layers)
            .map(|i| {
                let vb = vb.pp(format!("blocks.{i}"));
                let attn = AttentionConfig {
                    dim: d,
                    num_heads: cfg.num_heads,
                    qk_norm: false,
                    norm_eps: 1e-6,
                };
                Ok(Block {
                    norm1: LayerNorm::new(d, 1e-6, vb.pp("norm1"))?,
                    attn: Attention::new(&attn, vb.pp("attn"))?,
                    norm2: LayerNorm::new(d, 1e-6, vb.pp("norm2"))?,
                    mlp: FeedForward::new(d, cfg.mlp_dim, d, Gelu::Tanh, xavier, vb.pp("mlp"))?,
                })
            })
            .collect::<Result<_>>()?;
        let hd = cfg.head_dim;
        let flat = cfg.action_horizon * cfg.action_dim;
        let head = vb.pp("head");
        let (schedule, sampler) = match cfg.recipe {
            Some(r) => SamplerChain::of_recipe(&r)?,
            None => {
                let schedule = NoiseSchedule::squaredcos_cap_v2(cfg.diffusion_steps);
                let ddpm = DdpmConfig {
                    num_inference_steps: cfg.diffusion_steps,
                    variance: DdpmVariance::FixedLarge,
                    clip_sample: false,
                    clip_sample_range: 1.0,
                    clip_x: Some(5.0),
                };
                let sampler = SamplerChain::Ddpm(Ddpm::new(&schedule, ddpm)?);
                (schedule, sampler)
            }
        };
        Ok(Self {
            stems,
            image_proj,
            image_pos,
            proprio: linear(cfg.proprio_dim, d, vb.pp("proprio"))?,
            readout: vb.get_with_hints(d, "readout", POS_INIT)?,
            step_pos: vb.get_with_hints((h, 2, d), "step_pos", POS_INIT)?,
            language_embedding,
            prompt_proj: linear(width, d, vb.pp("prompt_proj"))?,
            prompt_pos: vb.get_with_hints((cfg.max_prompt_tokens, d), "prompt_pos", POS_INIT)?,
            blocks,
            final_norm: LayerNorm::new(d, 1e-6, vb.pp("final_norm"))?,
            // Octo's learnable FourierFeatures: kernel [time_dim / 2, 1] ~ N(0, 0.2).
            fourier: head.get_with_hints(
                (cfg.time_dim / 2, 1),
                "fourier",
                candle_nn::Init::Randn { mean: 0.0, stdev: 0.2 },
            )?,
            time_mlp: (
                linear(cfg.time_dim, 2 * cfg.time_dim, head.pp("time.0"))?,
                linear(2 * cfg.time_dim, cfg.time_dim, head.pp("time.1"))?,
            ),
            head_in: linear(cfg.time_dim + d + flat, hd, head.pp("in"))?,
            head_blocks: (0..cfg.head_blocks)
                .map(|i| {
                    let vb = head.pp(format!("blocks.{i}"));
                    Ok((
                        LayerNorm::new(hd, 1e-6, vb.pp("norm"))?,
                        linear(hd, 4 * hd, vb.pp("fc1"))?,
                        linear(4 * hd, hd, vb.pp("fc2"))?,
                    ))
                })
                .collect::<Result<_>>()?,
            head_out: linear(hd, flat, head.pp("out"))?,
            schedule,
            sampler,
            rng: sampling_rng(cfg.seed),
            device: dev.clone(),
            varmap,
            cfg,
        })
    }

    /// The transformer's input [B, L + h S, d] and the additive mask [B, 1, N, N].
    fn sequence(&self, obs: &ObsWindow, prompt: &Prompt) -> Result<(Tensor, Tensor)> {
        let cfg = &self.cfg;
        let (b, h) = check_obs(obs, cfg.num_cameras, cfg.obs_horizon, cfg.proprio_dim)?;
        let d = cfg.dim;
        let feats = match (prompt, &self.language_embedding) {
            (Prompt::Tokens { ids, .. }, Some(e)) => e.forward(ids)?,
            (Prompt::Embeddings { embeddings, .. }, None) => embeddings.clone(),
            _ => {
                return Err(invalid(
                    "prompt",
                    format!("does not match the configured {:?}", cfg.language),
                ));
            }
        };
        let l = feats.dim(1)?;
        if l > cfg.max_prompt_tokens {
            return Err(invalid(
                "prompt",
                format!("must have at most {} tokens, got {l}", cfg.max_prompt_tokens),
            ));
        }
        let lang =
            self.prompt_proj.forward(&feats)?.broadcast_add(&self.prompt_pos.narrow(0, 0, l)?)?;
        let prompt_mask = prompt.mask().to_dtype(DType::F32)?;
        let dev = &self.device;

        let mut per_step = Vec::new();
        // Which of each step's tokens are real (1) or padding, as `per_step` is built.
        let mut step_keys = Vec::new();
        for (i, cam) in obs.cameras.iter().enumerate() {
            let features = match cfg.vision {
                BaselineVision::Own => {
                    let px = pixels(cam)?;
                    let (_, _, c, ih, iw) = px.dims5()?;
                    if ih != cfg.image_size || iw != cfg.image_size {
                        return Err(invalid(
                            "camera",
                            format!(
                                "{ih}x{iw} images, the model is built for {0}x{0}",
                                cfg.image_size
                            ),
                        ));
                    }
                    self.stems[i].forward(&px.reshape((b * h, c, ih, iw))?)?
                }
                BaselineVision::Tokens { per_camera, .. } => cam.pooled_tokens(per_camera)?,
            };
            let tok = self.image_proj[i].forward(&features)?.reshape((b, h, (), d))?;
            step_keys.push(Tensor::ones((b, tok.dim(2)?), DType::F32, dev)?);
            per_step.push(tok.broadcast_add(&self.image_pos[i].unsqueeze(0)?)?);
        }
        let prop = self.proprio.forward(&masked_proprio(obs)?)?.unsqueeze(2)?;
        let readout = self.readout.reshape((1, 1, 1, d))?.broadcast_as((b, h, 1, d))?;
        let tail = Tensor::cat(&[prop, readout.contiguous()?], 2)?
            .broadcast_add(&self.step_pos.unsqueeze(0)?)?;
        per_step.push(tail.narrow(2, 0, 1)?);
        step_keys.push(Tensor::ones((b, 1), DType::F32, dev)?);
        if cfg.repeat_task_tokens {
            // Octo's repeated task tokens: the projected prompt tokens as they enter the prefix,
            // one copy per step among that step's observation tokens, padded like the prompt.
            per_step.push(lang.unsqueeze(1)?.broadcast_as((b, h, l, d))?.contiguous()?);
            step_keys.push(prompt_mask.clone());
        }
        per_step.push(tail.narrow(2, 1, 1)?);
        step_keys.push(Tensor::ones((b, 1), DType::F32, dev)?);
        let obs_tokens = Tensor::cat(&per_step, 2)?;
        let s = obs_tokens.dim(2)?;
        let x = Tensor::cat(&[lang, obs_tokens.reshape((b, h * s, d))?], 1)?;

        let n = l + h * s;
        let structural: Vec<f32> =
            block_causal(l, h, s).into_iter().flatten().map(|a| a as u8 as f32).collect();
        let structural = Tensor::from_vec(structural, (1, 1, n, n), dev)?;
        let step_keys = Tensor::cat(&step_keys, 1)?;
        let keys = Tensor::cat(&[prompt_mask, Tensor::cat(&vec![step_keys; h], 1)?], 1)?;
        let mask = additive_mask(&structural.broadcast_mul(&keys.reshape((b, 1, 1, n))?)?)?;
        Ok((x, mask))
    }

    /// The transformer's output [B, N, d].
    pub fn transformer(
        &self,
        obs: &ObsWindow,
        prompt: &Prompt,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let (mut x, mask) = self.sequence(obs, prompt)?;
        for blk in &self.blocks {
            x = blk.forward(&x, &mask, self.cfg.dropout, rng.as_deref_mut())?;
        }
        Ok(self.final_norm.forward(&x)?)
    }

    /// Every step's readout embedding [B, h, d] (the last token of each step's block).
    pub fn readout_embeddings(
        &self,
        obs: &ObsWindow,
        prompt: &Prompt,
        rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let x = self.transformer(obs, prompt, rng)?;
        let (b, n, d) = x.dims3()?;
        let (l, h) = (prompt.mask().dim(1)?, self.cfg.obs_horizon);
        let s = (n - l) / h;
        Ok(x.narrow(1, l, h * s)?.reshape((b, h, s, d))?.narrow(2, s - 1, 1)?.squeeze(2)?)
    }

    /// The last step's readout embedding [B, d], which the actions are sampled from.
    pub fn readout_embedding(
        &self,
        obs: &ObsWindow,
        prompt: &Prompt,
        rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let emb = self.readout_embeddings(obs, prompt, rng)?;
        Ok(emb.narrow(1, self.cfg.obs_horizon - 1, 1)?.squeeze(1)?)
    }

    /// Each window step's chunk and loss weight, [B, h, n, A]: step i's chunk starts at its own
    /// observation frame, so it is the history from frame i on, then the batch's chunk up to n
    /// actions. Its weight is 1 on real actions of active slots, and 0 for the whole chunk where
    /// step i's observation is before the episode start (Octo's `timestep_pad_mask`).
    fn step_chunks(&self, batch: &Batch, history: &ActionHistory) -> Result<(Tensor, Tensor)> {
        let (b, n, a) = batch.action.dims3()?;
        let h = self.cfg.obs_horizon;
        let (hist, pad) = (&history.action, &history.pad);
        if hist.dims() != [b, h - 1, a] || pad.dims() != [b, h - 1] {
            return Err(invalid(
                "action_history",
                format!(
                    "must be actions [{b}, {}, {a}] with pad [{b}, {}], got {:?} and {:?}",
                    h - 1,
                    h - 1,
                    hist.dims(),
                    pad.dims()
                ),
            ));
        }
        let dev = &self.device;
        let slots = match &batch.action_mask {
            Some(m) => per_sample(m, b, a, "action mask")?.unsqueeze(1)?,
            None => Tensor::ones((b, 1, a), DType::F32, dev)?,
        };
        let actions = Tensor::cat(&[hist, &batch.action], 1)?;
        let pad = pad.to_dtype(DType::F32)?;
        let real = Tensor::cat(&[&pad, &batch.action_pad.to_dtype(DType::F32)?], 1)?;
        let weight = real.unsqueeze(2)?.broadcast_mul(&slots)?;
        let observed = Tensor::cat(&[pad, Tensor::ones((b, 1), DType::F32, dev)?], 1)?;
        let chunks =
            (0..h).map(|i| actions.narrow(1, i, n)).collect::<candle_core::Result<Vec<_>>>()?;
        let weights =
            (0..h).map(|i| weight.narrow(1, i, n)).collect::<candle_core::Result<Vec<_>>>()?;
        let weights =
            Tensor::stack(&weights, 1)?.broadcast_mul(&observed.reshape((b, h, 1, 1))?)?;
        Ok((Tensor::stack(&chunks, 1)?, weights))
    }

    /// eps(x_t, t | readout): `x_t` [B, n, A], `t` [B] -> [B, n, A].
    pub fn predict_noise(
        &self,
        emb: &Tensor,
        x_t: &Tensor,
        t: &Tensor,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let (b, n, a) = x_t.dims3()?;
        let f = (t.to_dtype(DType::F32)?.unsqueeze(1)?.matmul(&self.fourier.t()?)?
            * (2.0 * std::f64::consts::PI))?;
        let time = Tensor::cat(&[f.cos()?, f.sin()?], D::Minus1)?;
        let time = self.time_mlp.1.forward(&silu(&self.time_mlp.0.forward(&time)?)?)?;
        let mut x = self
            .head_in
            .forward(&Tensor::cat(&[time, emb.clone(), x_t.reshape((b, n * a))?], 1)?)?;
        for (norm, fc1, fc2) in &self.head_blocks {
            let h = dropout(&x, self.cfg.dropout, rng.as_deref_mut())?;
            x = (&x + fc2.forward(&silu(&fc1.forward(&norm.forward(&h)?)?)?)?)?;
        }
        Ok(self.head_out.forward(&silu(&x)?)?.reshape((b, n, a))?)
    }
}

impl Policy for Octo {
    policy_plumbing!();

    /// The diffusion loss at every window step against its own chunk, averaged over the real
    /// actions of steps whose observation is in the episode; without a history (one step, or a
    /// caller that has none) at the last step alone.
    fn loss(&self, batch: &Batch, rng: &mut SmallRng) -> Result<Tensor> {
        let (h, draws) = (self.cfg.obs_horizon, LossDraws::of(self.cfg.recipe));
        let (chunk, weight) =
            chunk_and_weight(batch, self.cfg.action_horizon, self.cfg.action_dim)?;
        let emb = self.readout_embeddings(&batch.obs, &batch.prompt, Some(&mut *rng))?;
        let (chunks, weights, emb) = match &batch.action_history {
            Some(history) if h > 1 => {
                let (chunks, weights) = self.step_chunks(batch, history)?;
                (chunks, weights, emb)
            }
            _ => (chunk.unsqueeze(1)?, weight.unsqueeze(1)?, emb.narrow(1, h - 1, 1)?),
        };
        let (b, g, d) = emb.dims3()?;
        let emb = repeat_samples(&emb, draws.copies)?.reshape((b * draws.copies * g, d))?;
        diffusion_loss(&chunks, &weights, &self.schedule, draws, rng, |x_t, t, rng| {
            self.predict_noise(&emb, x_t, t, Some(rng))
        })
    }

    fn act(&self, obs: &ObsWindow, prompt: &Prompt) -> Result<Tensor> {
        let emb = self.readout_embedding(obs, prompt, None)?;
        let shape = (emb.dim(0)?, self.cfg.action_horizon, self.cfg.action_dim);
        self.sampler.sample_chunk(shape, &self.rng, &self.device, |x, t| {
            self.predict_noise(&emb, x, t, None)
        })
    }
}

loadable_policy!(Octo, OctoConfig, "octo");

#[cfg(test)]
mod tests;
