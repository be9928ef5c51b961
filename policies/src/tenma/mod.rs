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

mod config;
mod decoder;
mod encoder;
mod layers;
mod masks;
#[cfg(test)]
mod tests;

use std::sync::Mutex;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Embedding, VarMap, embedding};
use rand::rngs::SmallRng;

pub use self::config::{EncoderAttention, ObsAlignment, TenmaConfig, VisionInput};
use self::decoder::DecoderBlock;
use self::encoder::Encoder;
use self::masks::alignment_mask;
use crate::diffusion::{Ddim, NoiseSchedule, denoising_loss, timestep_tensor};
use crate::encoders::patch_stem::PatchStem;
use crate::error::{Result, invalid};
use crate::inputs::{LanguageInput, per_sample};
use crate::nn::{
    AdaLnZero, KeyValue, Mlp, RmsNorm, TimestepEmbedder, Tokenizer, modulate, seeded_var_builder,
    sinusoidal_grid, sinusoidal_range,
};
use crate::policy::{
    Camera, ObsWindow, Policy, Prompt, loadable_policy, policy_plumbing, sampling_rng,
};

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
        let encoder = Encoder::new(&cfg, &vb)?;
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
            rng: sampling_rng(cfg.seed),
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
        let x = x.broadcast_add(&spatial)?.broadcast_add(&temporal)?;

        let lang = self.language_tokens(prompt)?;
        let x = self.encoder.forward(x, &lang, prompt.mask())?;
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
    policy_plumbing!();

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

loadable_policy!(Tenma, TenmaConfig, "tenma");
