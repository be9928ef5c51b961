//! Diffusion Policy (Chi et al. 2023), the transformer variant (TransformerForDiffusion with
//! observations as conditioning), as summarised in `shared/paper/baselines.md`.
//!
//! Observation encoder, one per camera: ResNet-18 trunk with GroupNorm (16 channels per group),
//! spatial softmax with 32 keypoints, Linear to 64; the per-step features of all cameras and the
//! raw (masked) proprioception are concatenated into one vector per observation step. Random
//! crops (76 of 84 pixels in the authors' setting: a 0.9 ratio) in training, the centre crop when
//! acting.
//!
//! Noise network: the noisy action chunk, one token per step (Linear + learned positions), is
//! the target of a pre-LN transformer decoder; its memory is [time token (sinusoidal, no MLP),
//! prompt token, one token per observation step] + learned positions through a per-token MLP
//! (the n_cond_layers = 0 encoder). Causal self-attention among action tokens; the memory mask
//! is the authors' under our window's alignment (below). Weights N(0, 0.02), biases 0.
//!
//! Language: the authors' model has none; our multi-task harness adds the pooled prompt as one
//! memory token beside the time token, visible to every action token.
//!
//! Alignment: the authors' chunk starts at the first observation step (chunk index 0 is
//! observation step 0) and its executed actions at index To - 1; their memory mask
//! (`transformer_for_diffusion.py`, `t >= s - 1` over [time, obs...]) lets chunk index c see
//! observation steps <= c. Our chunk starts at the latest observation (the harness's window), so
//! our action i is their chunk index i + To - 1 and sees observation steps <= i + To - 1: every
//! step of the window, as every executed action of theirs does.
//!
//! Dropout (`attn_dropout`, the authors' p_drop_attn) is applied, as PyTorch's decoder layer
//! does, to the attention probabilities, each sub-layer's output and inside the FFN.

use std::sync::Mutex;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};
use rand::Rng;
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};

use crate::baseline::BaselineVision;
use crate::baseline::{
    FeedForward, Gelu, LossDraws, MhAttention, PooledPrompt, SamplerChain, check_obs,
    chunk_and_weight, diffusion_loss, dropout, linear_init, masked_proprio, pixels, repeat_samples,
};
use crate::diffusion::{
    Ddim, DdimConfig, Ddpm, DdpmConfig, DiffusionRecipe, NoiseSchedule, Prediction, Spacing,
};
use crate::encoders::resnet::{GroupNormSpec, ResNet, ResNetConfig};
use crate::encoders::spatial_softmax::SpatialSoftmax;
use crate::error::{Result, invalid};
use crate::inputs::LanguageInput;
use crate::nn::{LayerNorm, Linear, additive_mask, linear, seeded_var_builder};
use crate::policy::{
    Batch, ObsWindow, Policy, Prompt, loadable_policy, policy_plumbing, sampling_rng,
};
use crate::standardizer::NUM_SLOTS;

/// The inference sampler: the authors' simulation configs use DDPM, the real-robot one DDIM.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Sampler {
    Ddpm(DdpmConfig),
    Ddim(DdimConfig),
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DiffusionPolicyConfig {
    pub n_emb: usize,
    pub num_heads: usize,
    pub n_layer: usize,
    /// Observation steps (the authors: 2).
    pub obs_horizon: usize,
    /// Predicted action steps (the authors' real-robot horizon: 16).
    pub action_horizon: usize,
    pub proprio_dim: usize,
    pub action_dim: usize,
    /// One encoder per camera, so the count is part of the model.
    pub num_cameras: usize,
    pub resnet: ResNetConfig,
    /// The authors' ResNet + spatial softmax per camera, or the controlled comparison's tokens.
    #[serde(default)]
    pub vision: BaselineVision,
    pub num_keypoints: usize,
    /// Width of each camera's feature after the spatial softmax.
    pub image_feature_dim: usize,
    /// Crop side / image side (76 / 84 in the authors' setting).
    pub crop_ratio: f64,
    pub language: LanguageInput,
    /// p_drop_attn: in every decoder sub-layer.
    pub attn_dropout: f64,
    /// p_drop_emb: on the summed input and memory embeddings.
    pub emb_dropout: f64,
    pub train_timesteps: usize,
    pub sampler: Sampler,
    /// None: the authors' diffusion (`train_timesteps`, uniform timesteps, the noise as target,
    /// `sampler`). Some: the controlled comparison's shared recipe replaces all of it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe: Option<DiffusionRecipe>,
    pub seed: u64,
}

impl DiffusionPolicyConfig {
    /// The authors' transformer defaults with their real-robot horizons and sampler: n_emb 256,
    /// 4 heads, 8 layers, attention dropout 0.3, To = 2, horizon 16, 4 cameras with ResNet-18
    /// GN + 32-keypoint spatial softmax + Linear 64, DDPM training over 100 steps and DDIM with
    /// 8 inference steps. Prompts as T5-small embeddings (512 wide), as Tenma's paper profile.
    pub fn paper() -> Self {
        Self {
            n_emb: 256,
            num_heads: 4,
            n_layer: 8,
            obs_horizon: 2,
            action_horizon: 16,
            proprio_dim: NUM_SLOTS,
            action_dim: NUM_SLOTS,
            num_cameras: 4,
            resnet: ResNetConfig::resnet18(GroupNormSpec::ChannelsPerGroup { channels: 16 }),
            vision: BaselineVision::Own,
            num_keypoints: 32,
            image_feature_dim: 64,
            crop_ratio: 76.0 / 84.0,
            language: LanguageInput::Embeddings { dim: 512 },
            attn_dropout: 0.3,
            emb_dropout: 0.0,
            train_timesteps: 100,
            sampler: Sampler::Ddim(DdimConfig::diffusers(8, Prediction::Epsilon, Spacing::Leading)),
            recipe: None,
            seed: 0,
        }
    }
}

/// The authors' `SinusoidalPosEmb`: [sin | cos] of t * exp(-ln(10000) i / (half - 1)).
fn time_embedding(t: &Tensor, dim: usize) -> Result<Tensor> {
    let half = dim / 2;
    let step = (10_000f64).ln() / (half.max(2) - 1) as f64;
    let freqs: Vec<f32> = (0..half).map(|i| (-step * i as f64).exp() as f32).collect();
    let freqs = Tensor::from_vec(freqs, (1, half), t.device())?;
    let args = t.to_dtype(DType::F32)?.unsqueeze(1)?.broadcast_mul(&freqs)?;
    Ok(Tensor::cat(&[args.sin()?, args.cos()?], 1)?)
}

/// x tanh(softplus x), with softplus written stably as relu(x) + ln(1 + e^-|x|).
fn mish(x: &Tensor) -> Result<Tensor> {
    let softplus = (x.relu()? + ((x.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
    Ok((x * softplus.tanh()?)?)
}

/// Pre-LN decoder layer: causal self-attention, masked cross-attention to the memory, FFN.
#[derive(Debug, Clone)]
struct DecoderLayer {
    norm1: LayerNorm,
    self_attn: MhAttention,
    norm2: LayerNorm,
    cross_attn: MhAttention,
    norm3: LayerNorm,
    ffn: FeedForward,
}

impl DecoderLayer {
    fn new(cfg: &DiffusionPolicyConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.n_emb;
        let init = |_: usize, _: usize| NOISE_NET_INIT;
        // The authors' `_init_weights`: N(0, 0.02) projections, zero biases.
        let attn = |name: &str| {
            MhAttention::new(d, cfg.num_heads, NOISE_NET_INIT, NOISE_NET_INIT, vb.pp(name))
        };
        Ok(Self {
            norm1: LayerNorm::new(d, 1e-5, vb.pp("norm1"))?,
            self_attn: attn("self_attn")?,
            norm2: LayerNorm::new(d, 1e-5, vb.pp("norm2"))?,
            cross_attn: attn("cross_attn")?,
            norm3: LayerNorm::new(d, 1e-5, vb.pp("norm3"))?,
            ffn: FeedForward::new(d, 4 * d, d, Gelu::Erf, init, vb.pp("ffn"))?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        masks: &Masks,
        p: f64,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let h = self.norm1.forward(x)?;
        let h =
            self.self_attn.forward(&h, None, None, Some(&masks.target), p, rng.as_deref_mut())?;
        let x = (x + dropout(&h, p, rng.as_deref_mut())?)?;
        let h = self.norm2.forward(&x)?;
        let mem = Some(&masks.memory);
        let h = self.cross_attn.forward(&h, Some(memory), None, mem, p, rng.as_deref_mut())?;
        let x = (&x + dropout(&h, p, rng.as_deref_mut())?)?;
        let h = self.ffn.forward(&self.norm3.forward(&x)?, p, rng.as_deref_mut())?;
        Ok((&x + dropout(&h, p, rng)?)?)
    }
}

const NOISE_NET_INIT: Init = Init::Randn { mean: 0.0, stdev: 0.02 };

/// Number of memory tokens before the observation steps: time and prompt.
const PREFIX: usize = 2;

/// Additive attention masks of the decoder.
pub struct Masks {
    /// [n, n]: action t sees actions <= t.
    pub target: Tensor,
    /// [n, 2 + To]: action i sees the time and prompt tokens and observation steps
    /// k <= i + To - 1 (the authors' rule at their chunk index i + To - 1): all of them.
    pub memory: Tensor,
}

impl Masks {
    pub fn new(n: usize, obs_steps: usize, dev: &Device) -> Result<Self> {
        let s = PREFIX + obs_steps;
        let target: Vec<f32> = (0..n * n).map(|k| (k % n <= k / n) as u8 as f32).collect();
        // Our action i is the authors' chunk index i + To - 1: it sees steps <= i + To - 1.
        let memory: Vec<f32> = (0..n * s)
            .map(|k| {
                let (i, j) = (k / s, k % s);
                (j < PREFIX || j - PREFIX < i + obs_steps) as u8 as f32
            })
            .collect();
        Ok(Self {
            target: additive_mask(&Tensor::from_vec(target, (n, n), dev)?)?,
            memory: additive_mask(&Tensor::from_vec(memory, (n, s), dev)?)?,
        })
    }
}

/// One camera's encoder: ResNet trunk -> spatial softmax -> Linear.
/// One camera's feature vector per observation step.
#[derive(Debug, Clone)]
enum CameraEncoder {
    /// The authors': ResNet trunk, spatial softmax keypoints, Linear.
    ResNet { trunk: ResNet, pool: SpatialSoftmax, proj: Linear },
    /// The controlled comparison: a Linear over the camera's k pooled tokens, concatenated.
    Tokens { proj: Linear, per_camera: usize },
}

/// Encoded observations, reused by every denoising step.
pub struct DpContext {
    /// [B, 1 + To, n_emb]: the prompt token and the observation tokens, without positions.
    cond: Tensor,
}

pub struct DiffusionPolicy {
    cfg: DiffusionPolicyConfig,
    varmap: VarMap,
    device: Device,
    cameras: Vec<CameraEncoder>,
    prompt: PooledPrompt,
    cond_obs_emb: Linear,
    cond_pos_emb: Tensor,
    cond_encoder: (Linear, Linear),
    input_emb: Linear,
    pos_emb: Tensor,
    decoder: Vec<DecoderLayer>,
    ln_f: LayerNorm,
    head: Linear,
    masks: Masks,
    schedule: NoiseSchedule,
    sampler: SamplerChain,
    rng: Mutex<SmallRng>,
}

impl DiffusionPolicy {
    fn build(cfg: DiffusionPolicyConfig, dev: &Device) -> Result<Self> {
        match (cfg.recipe, cfg.sampler) {
            (Some(r), _) => r.validate()?,
            (None, Sampler::Ddim(c)) if c.prediction != Prediction::Epsilon => {
                return Err(invalid(
                    "Diffusion Policy sampler.prediction",
                    format!(
                        "must be epsilon, the authors' target (a recipe sets another), got {:?}",
                        c.prediction
                    ),
                ));
            }
            (None, _) => {}
        }
        if !cfg.n_emb.is_multiple_of(cfg.num_heads) || !(0.0..=1.0).contains(&cfg.crop_ratio) {
            return Err(invalid(
                "Diffusion Policy config",
                "n_emb must divide into the heads and crop_ratio lie in [0, 1]",
            ));
        }
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, cfg.seed, DType::F32, dev);
        let d = cfg.n_emb;
        let cameras = (0..cfg.num_cameras)
            .map(|i| {
                let vb = vb.pp(format!("obs_encoder.{i}"));
                Ok(match cfg.vision {
                    BaselineVision::Own => {
                        let trunk = ResNet::new(&cfg.resnet, vb.pp("backbone"))?;
                        let pool = SpatialSoftmax::new(
                            cfg.resnet.out_channels(),
                            cfg.num_keypoints,
                            vb.pp("pool"),
                        )?;
                        let proj = linear(pool.out_dim(), cfg.image_feature_dim, vb.pp("proj"))?;
                        CameraEncoder::ResNet { trunk, pool, proj }
                    }
                    BaselineVision::Tokens { dim, per_camera, .. } => CameraEncoder::Tokens {
                        proj: linear(per_camera * dim, cfg.image_feature_dim, vb.pp("proj"))?,
                        per_camera,
                    },
                })
            })
            .collect::<Result<_>>()?;
        let cond_dim = cfg.num_cameras * cfg.image_feature_dim + cfg.proprio_dim;
        let nn = vb.pp("noise_net");
        let lin = |i: usize, o: usize, name: &str| linear_init(i, o, NOISE_NET_INIT, nn.pp(name));
        let n = cfg.action_horizon;
        let (schedule, sampler) = match cfg.recipe {
            Some(r) => SamplerChain::of_recipe(&r)?,
            None => {
                let schedule = NoiseSchedule::squaredcos_cap_v2(cfg.train_timesteps);
                let sampler = match cfg.sampler {
                    Sampler::Ddpm(c) => SamplerChain::Ddpm(Ddpm::new(&schedule, c)?),
                    Sampler::Ddim(c) => SamplerChain::Ddim(Ddim::new(&schedule, c)?),
                };
                (schedule, sampler)
            }
        };
        Ok(Self {
            cameras,
            prompt: PooledPrompt::new(cfg.language, d, nn.pp("prompt"))?,
            cond_obs_emb: lin(cond_dim, d, "cond_obs_emb")?,
            cond_pos_emb: nn.get_with_hints(
                (PREFIX + cfg.obs_horizon, d),
                "cond_pos_emb",
                NOISE_NET_INIT,
            )?,
            cond_encoder: (lin(d, 4 * d, "encoder.0")?, lin(4 * d, d, "encoder.2")?),
            input_emb: lin(cfg.action_dim, d, "input_emb")?,
            pos_emb: nn.get_with_hints((n, d), "pos_emb", NOISE_NET_INIT)?,
            decoder: (0..cfg.n_layer)
                .map(|i| DecoderLayer::new(&cfg, nn.pp(format!("decoder.{i}"))))
                .collect::<Result<_>>()?,
            ln_f: LayerNorm::new(d, 1e-5, nn.pp("ln_f"))?,
            head: lin(d, cfg.action_dim, "head")?,
            masks: Masks::new(n, cfg.obs_horizon, dev)?,
            schedule,
            sampler,
            rng: sampling_rng(cfg.seed),
            device: dev.clone(),
            varmap,
            cfg,
        })
    }

    /// Crops every frame [N, 3, H, W] to the configured ratio: at a random offset per frame when
    /// `rng` is given (training), else centred.
    fn crop(&self, frames: &Tensor, rng: Option<&mut SmallRng>) -> Result<Tensor> {
        let (_, _, h, w) = frames.dims4()?;
        let (ch, cw) = (
            ((h as f64 * self.cfg.crop_ratio).round() as usize).max(1),
            ((w as f64 * self.cfg.crop_ratio).round() as usize).max(1),
        );
        match rng {
            None => Ok(frames.narrow(2, (h - ch) / 2, ch)?.narrow(3, (w - cw) / 2, cw)?),
            Some(rng) => {
                let crops = (0..frames.dim(0)?)
                    .map(|i| {
                        let (y, x) = (rng.random_range(0..=h - ch), rng.random_range(0..=w - cw));
                        frames.narrow(0, i, 1)?.narrow(2, y, ch)?.narrow(3, x, cw)
                    })
                    .collect::<candle_core::Result<Vec<_>>>()?;
                Ok(Tensor::cat(&crops, 0)?)
            }
        }
    }

    /// Per observation step: the concatenated camera features and masked proprio [B, To, C].
    pub fn obs_features(&self, obs: &ObsWindow, mut rng: Option<&mut SmallRng>) -> Result<Tensor> {
        let cfg = &self.cfg;
        let (b, t) = check_obs(obs, cfg.num_cameras, cfg.obs_horizon, cfg.proprio_dim)?;
        let mut parts = Vec::with_capacity(cfg.num_cameras + 1);
        for (cam, enc) in obs.cameras.iter().zip(&self.cameras) {
            let f = match enc {
                CameraEncoder::ResNet { trunk, pool, proj } => {
                    let px = pixels(cam)?;
                    let (_, _, c, h, w) = px.dims5()?;
                    // The authors' image normaliser maps [0, 1] to [-1, 1].
                    let frames = px.reshape((b * t, c, h, w))?.affine(2.0, -1.0)?;
                    let frames = self.crop(&frames, rng.as_deref_mut())?;
                    proj.forward(&pool.forward(&trunk.forward(&frames)?)?)?
                }
                CameraEncoder::Tokens { proj, per_camera } => {
                    proj.forward(&cam.pooled_tokens(*per_camera)?.reshape((b, t, ()))?)?
                }
            };
            parts.push(f.reshape((b, t, cfg.image_feature_dim))?);
        }
        parts.push(masked_proprio(obs)?);
        Ok(Tensor::cat(&parts, 2)?)
    }

    pub fn encode(
        &self,
        obs: &ObsWindow,
        prompt: &Prompt,
        rng: Option<&mut SmallRng>,
    ) -> Result<DpContext> {
        let obs_tokens = self.cond_obs_emb.forward(&self.obs_features(obs, rng)?)?;
        let prompt = self.prompt.forward(prompt)?.unsqueeze(1)?;
        Ok(DpContext { cond: Tensor::cat(&[prompt, obs_tokens], 1)? })
    }

    /// The decoder's memory [B, 2 + To, n_emb] at diffusion timesteps `t` [B].
    fn memory(&self, ctx: &DpContext, t: &Tensor, rng: Option<&mut SmallRng>) -> Result<Tensor> {
        let time = time_embedding(t, self.cfg.n_emb)?.unsqueeze(1)?;
        let x = Tensor::cat(&[time, ctx.cond.clone()], 1)?.broadcast_add(&self.cond_pos_emb)?;
        let x = dropout(&x, self.cfg.emb_dropout, rng)?;
        let (fc1, fc2) = &self.cond_encoder;
        Ok(fc2.forward(&mish(&fc1.forward(&x)?)?)?)
    }

    /// eps(x_t, t | observations): `x_t` [B, n, A], `t` [B] -> [B, n, A].
    pub fn predict_noise(
        &self,
        ctx: &DpContext,
        x_t: &Tensor,
        t: &Tensor,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let memory = self.memory(ctx, t, rng.as_deref_mut())?;
        let x = self.input_emb.forward(x_t)?.broadcast_add(&self.pos_emb)?;
        let mut x = dropout(&x, self.cfg.emb_dropout, rng.as_deref_mut())?;
        for layer in &self.decoder {
            x = layer.forward(
                &x,
                &memory,
                &self.masks,
                self.cfg.attn_dropout,
                rng.as_deref_mut(),
            )?;
        }
        Ok(self.head.forward(&self.ln_f.forward(&x)?)?)
    }
}

impl Policy for DiffusionPolicy {
    policy_plumbing!();

    fn loss(&self, batch: &Batch, rng: &mut SmallRng) -> Result<Tensor> {
        let draws = LossDraws::of(self.cfg.recipe);
        let (chunk, weight) =
            chunk_and_weight(batch, self.cfg.action_horizon, self.cfg.action_dim)?;
        let ctx = self.encode(&batch.obs, &batch.prompt, Some(&mut *rng))?;
        let ctx = DpContext { cond: repeat_samples(&ctx.cond, draws.copies)? };
        let (chunk, weight) = (chunk.unsqueeze(1)?, weight.unsqueeze(1)?);
        diffusion_loss(&chunk, &weight, &self.schedule, draws, rng, |x_t, t, rng| {
            self.predict_noise(&ctx, x_t, t, Some(rng))
        })
    }

    fn act(&self, obs: &ObsWindow, prompt: &Prompt) -> Result<Tensor> {
        let ctx = self.encode(obs, prompt, None)?;
        let shape = (ctx.cond.dim(0)?, self.cfg.action_horizon, self.cfg.action_dim);
        self.sampler.sample_chunk(shape, &self.rng, &self.device, |x, t| {
            self.predict_noise(&ctx, x, t, None)
        })
    }
}

loadable_policy!(DiffusionPolicy, DiffusionPolicyConfig, "diffusion_policy");

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::policy::LoadablePolicy;
    use crate::testing::{self, Sizes, max_diff};

    const SIZES: Sizes = Sizes {
        cameras: 2,
        image: 36,
        obs_horizon: 2,
        action_horizon: 4,
        proprio_dim: 5,
        action_dim: 3,
        vocab: 9,
    };

    fn tiny() -> DiffusionPolicyConfig {
        DiffusionPolicyConfig {
            n_emb: 16,
            num_heads: 2,
            n_layer: 2,
            obs_horizon: 2,
            action_horizon: 4,
            proprio_dim: 5,
            action_dim: 3,
            num_cameras: 2,
            // 34 px crops: the smallest that leave layer4 a 2x2 map (a spatial softmax over one
            // pixel is constant); 2 groups keep GroupNorm non-degenerate on the small maps.
            resnet: ResNetConfig {
                base_width: 4,
                ..ResNetConfig::resnet18(GroupNormSpec::Groups { groups: 2 })
            },
            num_keypoints: 4,
            image_feature_dim: 8,
            crop_ratio: 34.0 / 36.0,
            language: LanguageInput::Learned { vocab_size: 9, dim: 8 },
            attn_dropout: 0.0,
            ..DiffusionPolicyConfig::paper()
        }
    }

    #[test]
    fn diffusion_policy_paper_size() -> Result<()> {
        let model = DiffusionPolicy::new(DiffusionPolicyConfig::paper(), &Device::Cpu)?;
        let total = model.num_params();
        let vars = model.varmap().data().lock().unwrap();
        let count = |prefix: &str| -> usize {
            vars.iter().filter(|(k, _)| k.starts_with(prefix)).map(|(_, v)| v.elem_count()).sum()
        };
        let (encoder, noise) = (count("obs_encoder."), count("noise_net."));
        println!(
            "Diffusion Policy paper: {} parameters, {encoder} in 4 camera encoders, {noise} noise net",
            encoder + noise
        );
        // Per camera: ResNet-18 trunk + 1x1 conv to 32 keypoints + Linear(64, 64).
        assert_eq!(encoder, 4 * (11_176_512 + 512 * 32 + 32 + 64 * 64 + 64));
        assert_eq!(encoder + noise, total);
        // Attention weights follow the authors' N(0, 0.02), biases zero.
        let w = vars["noise_net.decoder.3.cross_attn.k.weight"].as_tensor().flatten_all()?;
        let std = w.sqr()?.mean_all()?.to_scalar::<f32>()?.sqrt();
        assert!((std - 0.02).abs() < 1e-3, "{std}");
        let bias = vars["noise_net.decoder.0.self_attn.q.bias"].as_tensor();
        assert_eq!(bias.abs()?.sum_all()?.to_scalar::<f32>()?, 0.0);
        Ok(())
    }

    #[test]
    fn diffusion_policy_masks_are_causal_and_by_observation_step() -> Result<()> {
        let m = Masks::new(4, 2, &Device::Cpu)?;
        let allowed = |t: &Tensor| -> Vec<Vec<u8>> {
            t.to_vec2::<f32>()
                .unwrap()
                .iter()
                .map(|r| r.iter().map(|&v| (v == 0.0) as u8).collect())
                .collect()
        };
        assert_eq!(
            allowed(&m.target),
            vec![vec![1, 0, 0, 0], vec![1, 1, 0, 0], vec![1, 1, 1, 0], vec![1, 1, 1, 1]]
        );
        // Memory: [time, prompt, obs 0, obs 1]. The authors' mask over [time, obs 0, obs 1] for
        // their chunk indices 0..5 (`t >= s - 1`) is [1 1 0], [1 1 1], ...; our actions are their
        // indices 1..5, so each sees both observation steps.
        assert_eq!(allowed(&m.memory), vec![vec![1, 1, 1, 1]; 4]);
        // One observation step: the same, for any chunk length.
        assert_eq!(allowed(&Masks::new(3, 1, &Device::Cpu)?.memory), vec![vec![1, 1, 1]; 3]);
        // And the model obeys them: a later action never moves an earlier output; the current
        // (last) observation step and the prompt reach every action.
        let cfg = DiffusionPolicyConfig { n_layer: 3, ..tiny() };
        let model = DiffusionPolicy::new(cfg, &Device::Cpu)?;
        let b = testing::batch(&SIZES, 2, 1, 3)?;
        let ctx = model.encode(&b.obs, &b.prompt, None)?;
        let t = Tensor::new(&[40f32, 7.0], &Device::Cpu)?;
        let base = model.predict_noise(&ctx, &b.action, &t, None)?;
        let per_action = |other: &Tensor| -> Vec<f32> {
            (0..4)
                .map(|j| max_diff(&base.narrow(1, j, 1).unwrap(), &other.narrow(1, j, 1).unwrap()))
                .collect()
        };
        let mut x = b.action.clone();
        x = x.slice_assign(&[0..2, 2..3, 0..3], &Tensor::full(0.7f32, (2, 1, 3), &Device::Cpu)?)?;
        let d = per_action(&model.predict_noise(&ctx, &x, &t, None)?);
        assert!(d[0] == 0.0 && d[1] == 0.0 && d[2] > 1e-5 && d[3] > 1e-5, "actions: {d:?}");
        let replace = |k: usize| -> Result<DpContext> {
            let noise = Tensor::full(1.5f32, (2, 1, 16), &Device::Cpu)?;
            Ok(DpContext { cond: ctx.cond.slice_assign(&[0..2, k..k + 1, 0..16], &noise)? })
        };
        let d = per_action(&model.predict_noise(&replace(2)?, &b.action, &t, None)?);
        assert!(d.iter().all(|&v| v > 1e-5), "obs step 1: {d:?}");
        let d = per_action(&model.predict_noise(&replace(0)?, &b.action, &t, None)?);
        assert!(d.iter().all(|&v| v > 1e-5), "prompt: {d:?}");
        Ok(())
    }

    #[test]
    fn diffusion_policy_masks_and_time_embedding_match_the_authors_code() -> Result<()> {
        // Values from the authors' TransformerForDiffusion and SinusoidalPosEmb
        // (policies/tests/fixtures/README.md). Their horizon is To - 1 + n with our action i at
        // their index i + To - 1; their memory is [time, obs...], ours [time, prompt, obs...].
        let fixtures: serde_json::Value =
            serde_json::from_str(include_str!("../tests/fixtures/reference_fixtures.json"))
                .unwrap();
        let floats = |r: &serde_json::Value| -> Vec<f32> {
            r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
        };
        let rows = |v: &serde_json::Value| -> Vec<Vec<f32>> {
            v.as_array().unwrap().iter().map(floats).collect()
        };
        let allowed = |t: &Tensor| -> Vec<Vec<f32>> {
            let rows = t.to_vec2::<f32>().unwrap();
            rows.iter().map(|r| r.iter().map(|&v| (v == 0.0) as u8 as f32).collect()).collect()
        };
        let cases = fixtures["diffusion_policy_masks"].as_array().unwrap();
        assert_eq!(cases.len(), 3);
        for case in cases {
            let to = case["n_obs_steps"].as_u64().unwrap() as usize;
            let n = case["horizon"].as_u64().unwrap() as usize + 1 - to;
            let (target, memory) = (rows(&case["target_allowed"]), rows(&case["memory_allowed"]));
            let ours = Masks::new(n, to, &Device::Cpu)?;
            let (our_target, our_memory) = (allowed(&ours.target), allowed(&ours.memory));
            for i in 0..n {
                let theirs = &memory[i + to - 1];
                let want: Vec<f32> = [&[theirs[0], 1.0][..], &theirs[1..]].concat();
                assert_eq!(our_memory[i], want, "To {to}, action {i}");
                assert_eq!(our_target[i], target[i + to - 1][to - 1..], "To {to}, action {i}");
            }
        }
        let reference = &fixtures["diffusion_policy_sinusoidal_pos_emb"];
        let t = Tensor::new(floats(&reference["t"]), &Device::Cpu)?;
        let got = time_embedding(&t, 8)?.to_vec2::<f32>()?;
        for (row, want) in got.iter().zip(rows(&reference["emb"])) {
            for (g, w) in row.iter().zip(want) {
                assert!((g - w).abs() < 1e-5, "{g} vs the authors' {w}");
            }
        }
        Ok(())
    }

    #[test]
    fn diffusion_policy_first_action_sees_the_current_frame() -> Result<()> {
        // The first executed action must depend on the latest frame's pixels, not only on the
        // frame before it.
        let model = DiffusionPolicy::new(tiny(), &Device::Cpu)?;
        let b = testing::batch(&SIZES, 2, 1, 3)?;
        let t = Tensor::new(&[40f32, 7.0], &Device::Cpu)?;
        let first_action = |obs: &ObsWindow| -> Result<Tensor> {
            let ctx = model.encode(obs, &b.prompt, None)?;
            Ok(model.predict_noise(&ctx, &b.action, &t, None)?.narrow(1, 0, 1)?)
        };
        let other = testing::batch(&SIZES, 2, 1, 4)?;
        let mut obs = b.obs.clone();
        let last = SIZES.obs_horizon - 1;
        for (cam, new) in obs.cameras.iter_mut().zip(&other.obs.cameras) {
            let (crate::policy::Camera::Pixels(px), crate::policy::Camera::Pixels(new)) =
                (&*cam, new)
            else {
                unreachable!("pixels")
            };
            let frames = Tensor::cat(&[px.narrow(1, 0, last)?, new.narrow(1, last, 1)?], 1)?;
            *cam = crate::policy::Camera::Pixels(frames);
        }
        // A masked memory token contributes exactly nothing (its weight underflows to 0), so any
        // change at all shows the frame is seen; at initialisation the change is small.
        let d = max_diff(&first_action(&b.obs)?, &first_action(&obs)?);
        assert!(d > 1e-7, "action 0 ignores the current frame: {d}");
        Ok(())
    }

    #[test]
    fn diffusion_policy_every_variable_learns() -> Result<()> {
        let model = DiffusionPolicy::new(
            DiffusionPolicyConfig { attn_dropout: 0.3, ..tiny() },
            &Device::Cpu,
        )?;
        testing::every_variable_learns(&model, &testing::batch(&SIZES, 3, 1, 7)?)
    }

    #[test]
    fn diffusion_policy_overfits_a_tiny_dataset() -> Result<()> {
        // One camera of width 2 and one observation step: the ResNet's convolutions dominate
        // the step on this CPU.
        let cfg = DiffusionPolicyConfig {
            num_cameras: 1,
            obs_horizon: 1,
            n_emb: 32,
            resnet: ResNetConfig { base_width: 2, ..tiny().resnet },
            ..tiny()
        };
        let model = DiffusionPolicy::new(cfg, &Device::Cpu)?;
        let sizes = Sizes { cameras: 1, obs_horizon: 1, ..SIZES };
        testing::overfits(&model, &sizes, 600, 5e-3, 4.0, true)
    }

    #[test]
    fn diffusion_policy_noise_copies_equal_repeated_windows() -> Result<()> {
        // Frozen-encoder tokens: the random crops of the pixel path draw from the loss's
        // generator once per frame, so a repeated batch would draw more of them.
        let dev = Device::Cpu;
        let vision = BaselineVision::Tokens { dim: 6, per_camera: 4, encoder: Default::default() };
        let cfg = |k| DiffusionPolicyConfig { vision, recipe: Some(testing::recipe(k)), ..tiny() };
        let b = testing::with_tokens(&testing::batch(&SIZES, 2, 1, 3)?, 4, 6, 4)?;
        let (copies, plain) =
            (DiffusionPolicy::new(cfg(3), &dev)?, DiffusionPolicy::new(cfg(1), &dev)?);
        testing::noise_copies_equal_repeated_windows(&copies, &plain, &b, 3)
    }

    #[test]
    fn diffusion_policy_save_load_round_trip_with_either_sampler() -> Result<()> {
        let dev = Device::Cpu;
        let ddpm = Sampler::Ddpm(DdpmConfig {
            num_inference_steps: 100,
            variance: crate::diffusion::DdpmVariance::FixedSmall,
            clip_sample: true,
            clip_sample_range: 1.0,
            clip_x: None,
        });
        for sampler in [tiny().sampler, ddpm] {
            let cfg = DiffusionPolicyConfig { sampler, ..tiny() };
            let model = DiffusionPolicy::new(cfg, &dev)?;
            testing::save_load_round_trip(&model, &DiffusionPolicy::new(cfg, &dev)?, &SIZES)?;
        }
        Ok(())
    }

    #[test]
    fn diffusion_policy_crops_randomly_in_training_and_centred_when_acting() -> Result<()> {
        let model = DiffusionPolicy::new(tiny(), &Device::Cpu)?;
        let frames =
            Tensor::arange(0f32, 2.0 * 3.0 * 36.0 * 36.0, &Device::Cpu)?.reshape((2, 3, 36, 36))?;
        let centre = model.crop(&frames, None)?;
        assert_eq!(centre.dims(), &[2, 3, 34, 34]);
        assert_eq!(centre.flatten_all()?.get(0)?.to_scalar::<f32>()?, 37.0); // row 1, column 1
        let mut rng = SmallRng::seed_from_u64(0);
        let offsets: std::collections::HashSet<u32> = (0..20)
            .map(|_| {
                model
                    .crop(&frames, Some(&mut rng))
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .get(0)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap() as u32
            })
            .collect();
        assert!(
            offsets.len() > 3
                && offsets.iter().all(|o| [0, 1, 2, 36, 37, 38, 72, 73, 74].contains(o)),
            "{offsets:?}"
        );
        Ok(())
    }
}
