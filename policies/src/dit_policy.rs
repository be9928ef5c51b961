//! DiT-Policy (Dasari et al. 2024), as summarised in `shared/paper/baselines.md`.
//!
//! Observation tokens per timestep: one per camera (its own ResNet-18 with GroupNorm, global
//! average pooled) and one proprioception token (Dropout 0.2 -> Linear); dropout 0.1 on all of
//! them. A post-LN transformer encoder runs over them with fixed sinusoidal positions added to
//! queries and keys, keeping every layer's output. The decoder is a stack of AdaLN blocks over
//! the action tokens, without cross-attention: block i is conditioned on the mean over tokens of
//! encoder layer i plus the timestep embedding. DDIM for training and sampling (100 / 8 steps,
//! "leading" spacing: timesteps 84, 72, ..., 0).
//!
//! Language: the authors' ALOHA model has none. Our harness trains one multi-task model, so the
//! prompt enters as one more encoder token (the mask-weighted mean of its token features through
//! a Linear), placed first; it then reaches the decoder through the encoder means like every
//! other observation token.

use std::sync::Mutex;

use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};

use crate::baseline::BaselineVision;
use crate::baseline::{
    FeedForward, Gelu, LossDraws, MhAttention, PooledPrompt, check_obs, chunk_and_weight,
    diffusion_loss, dropout, linear_init, masked_proprio, pixels, repeat_samples, torch_linear,
    xavier,
};
use crate::diffusion::{
    Ddim, DdimConfig, DiffusionRecipe, NoiseSchedule, Prediction, Spacing, timestep_tensor,
};
use crate::encoders::resnet::{GroupNormSpec, ResNet, ResNetConfig, imagenet_normalize};
use crate::error::{Result, invalid};
use crate::inputs::LanguageInput;
use crate::nn::{LayerNorm, Linear, linear, seeded_var_builder, silu, sinusoidal_range};
use crate::policy::{
    Batch, ObsWindow, Policy, Prompt, loadable_policy, policy_plumbing, sampling_rng,
};
use crate::standardizer::NUM_SLOTS;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DitPolicyConfig {
    pub dim: usize,
    pub num_heads: usize,
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    pub ffn_dim: usize,
    /// h, observation timesteps (the authors: 1).
    pub obs_horizon: usize,
    /// n, predicted action steps.
    pub action_horizon: usize,
    pub proprio_dim: usize,
    pub action_dim: usize,
    /// One ResNet per camera, so the count is part of the model.
    pub num_cameras: usize,
    pub resnet: ResNetConfig,
    /// The authors' ResNet per camera (one token each), or the controlled comparison's tokens.
    #[serde(default)]
    pub vision: BaselineVision,
    pub language: LanguageInput,
    /// In the transformer layers and on the observation tokens.
    pub dropout: f64,
    /// Before the proprioception Linear.
    pub proprio_dropout: f64,
    pub train_timesteps: usize,
    pub sampler: DdimConfig,
    /// None: the authors' diffusion (`train_timesteps`, uniform timesteps, the noise as target,
    /// `sampler`). Some: the controlled comparison's shared recipe replaces all of it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe: Option<DiffusionRecipe>,
    pub timestep_freq_dim: usize,
    pub seed: u64,
}

impl DitPolicyConfig {
    /// The authors' sizes: d = 512, 8 heads, 6 + 6 blocks, FFN 2048, ResNet-18 GN(16) per camera
    /// (4 cameras as ALOHA and our robot), obs horizon 1, DDIM 100 / 8. The action chunk is our
    /// harness's n = 16 at 10 Hz (1.6 s), not ALOHA's 100 steps at 50 Hz (2 s): our episodes are
    /// 5-20 s long. Prompts as T5-small embeddings (512 wide), as Tenma's paper profile.
    pub fn paper() -> Self {
        Self {
            dim: 512,
            num_heads: 8,
            encoder_layers: 6,
            decoder_layers: 6,
            ffn_dim: 2048,
            obs_horizon: 1,
            action_horizon: 16,
            proprio_dim: NUM_SLOTS,
            action_dim: NUM_SLOTS,
            num_cameras: 4,
            resnet: ResNetConfig::resnet18(GroupNormSpec::Groups { groups: 16 }),
            vision: BaselineVision::Own,
            language: LanguageInput::Embeddings { dim: 512 },
            dropout: 0.1,
            proprio_dropout: 0.2,
            train_timesteps: 100,
            sampler: DdimConfig::diffusers(8, Prediction::Epsilon, Spacing::Leading),
            recipe: None,
            timestep_freq_dim: 256,
            seed: 0,
        }
    }
}

/// The authors' `_TimeNetwork`: [cos | sin] of t w_i with w_i = 10000^(-i / (half - 1)), then
/// Linear -> SiLU -> Linear at PyTorch's default initialisation.
#[derive(Debug, Clone)]
struct TimeNet {
    freqs: Tensor,
    fc1: Linear,
    fc2: Linear,
}

impl TimeNet {
    fn new(time_dim: usize, d: usize, dev: &Device, vb: VarBuilder) -> Result<Self> {
        if time_dim < 4 || !time_dim.is_multiple_of(2) {
            return Err(invalid(
                "DiT-Policy timestep_freq_dim",
                format!("must be even and at least 4, got {time_dim}"),
            ));
        }
        Ok(Self {
            freqs: Tensor::from_vec(time_frequencies(time_dim), (1, time_dim / 2), dev)?,
            fc1: torch_linear(time_dim, d, vb.pp("fc1"))?,
            fc2: torch_linear(d, d, vb.pp("fc2"))?,
        })
    }

    /// `t` [B] -> [B, time_dim]: the features the MLP reads.
    fn features(&self, t: &Tensor) -> Result<Tensor> {
        let args = t.to_dtype(DType::F32)?.unsqueeze(1)?.broadcast_mul(&self.freqs)?;
        Ok(Tensor::cat(&[args.cos()?, args.sin()?], 1)?)
    }

    /// `t` [B] -> [B, d].
    fn forward(&self, t: &Tensor) -> Result<Tensor> {
        Ok(self.fc2.forward(&silu(&self.fc1.forward(&self.features(t)?)?)?)?)
    }
}

/// The time network's frequencies exp(-ln(10000) i / (half - 1)), i < half.
fn time_frequencies(time_dim: usize) -> Vec<f32> {
    let half = time_dim / 2;
    let step = 10_000f64.ln() / (half - 1) as f64;
    (0..half).map(|i| (-step * i as f64).exp() as f32).collect()
}

/// Post-LN encoder layer: x = LN(x + attn(x)); x = LN(x + FFN(x)).
#[derive(Debug, Clone)]
struct EncoderLayer {
    attn: MhAttention,
    norm1: LayerNorm,
    ffn: FeedForward,
    norm2: LayerNorm,
}

impl EncoderLayer {
    fn forward(
        &self,
        x: &Tensor,
        pos: &Tensor,
        p: f64,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let a = self.attn.forward(x, None, Some(pos), None, p, rng.as_deref_mut())?;
        let a = dropout(&a, p, rng.as_deref_mut())?;
        let x = self.norm1.forward(&(x + a)?)?;
        let f = self.ffn.forward(&x, p, rng.as_deref_mut())?;
        let f = dropout(&f, p, rng)?;
        Ok(self.norm2.forward(&(x + f)?)?)
    }
}

/// x * W_s(SiLU c) + W_b(SiLU c): the authors' raw scale (no 1 +), Xavier-initialised.
#[derive(Debug, Clone)]
struct ShiftScale {
    scale: Linear,
    shift: Linear,
}

impl ShiftScale {
    fn new(d: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            scale: linear_init(d, d, xavier(d, d), vb.pp("scale"))?,
            shift: linear_init(d, d, xavier(d, d), vb.pp("shift"))?,
        })
    }

    fn forward(&self, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        let c = silu(c)?;
        let s = self.scale.forward(&c)?.unsqueeze(1)?;
        let b = self.shift.forward(&c)?.unsqueeze(1)?;
        Ok(x.broadcast_mul(&s)?.broadcast_add(&b)?)
    }
}

/// x * Z(SiLU c) with Z zero-initialised: each residual branch starts closed.
#[derive(Debug, Clone)]
struct ZeroGate(Linear);

impl ZeroGate {
    fn new(d: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self(linear_init(d, d, candle_nn::init::ZERO, vb.pp("scale"))?))
    }

    fn forward(&self, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_mul(&self.0.forward(&silu(c)?)?.unsqueeze(1)?)?)
    }
}

/// The authors' `nn.MultiheadAttention` after their `reset_parameters`: Xavier over the packed
/// [3d, d] input projection and over the output projection, biases zero.
fn attention(d: usize, heads: usize, vb: VarBuilder) -> Result<MhAttention> {
    MhAttention::new(d, heads, xavier(d, 3 * d), xavier(d, d), vb)
}

#[derive(Debug, Clone)]
struct DecoderBlock {
    norm1: LayerNorm,
    mod1: ShiftScale,
    attn: MhAttention,
    gate1: ZeroGate,
    norm2: LayerNorm,
    mod2: ShiftScale,
    ffn: FeedForward,
    gate2: ZeroGate,
}

impl DecoderBlock {
    fn new(cfg: &DitPolicyConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.dim;
        Ok(Self {
            norm1: LayerNorm::new(d, 1e-5, vb.pp("norm1"))?,
            mod1: ShiftScale::new(d, vb.pp("mod1"))?,
            attn: attention(d, cfg.num_heads, vb.pp("attn"))?,
            gate1: ZeroGate::new(d, vb.pp("gate1"))?,
            norm2: LayerNorm::new(d, 1e-5, vb.pp("norm2"))?,
            mod2: ShiftScale::new(d, vb.pp("mod2"))?,
            ffn: FeedForward::new(d, cfg.ffn_dim, d, Gelu::Tanh, xavier, vb.pp("ffn"))?,
            gate2: ZeroGate::new(d, vb.pp("gate2"))?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        c: &Tensor,
        p: f64,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let h = self.mod1.forward(&self.norm1.forward(x)?, c)?;
        let a = self.attn.forward(&h, None, None, None, p, rng.as_deref_mut())?;
        let a = dropout(&a, p, rng.as_deref_mut())?;
        let x = (x + self.gate1.forward(&a, c)?)?;
        let h = self.mod2.forward(&self.norm2.forward(&x)?, c)?;
        let f = self.ffn.forward(&h, p, rng.as_deref_mut())?;
        let f = dropout(&f, p, rng)?;
        Ok((&x + self.gate2.forward(&f, c)?)?)
    }
}

/// Encoded observations: the per-layer conditioning means [B, d], one per encoder layer.
/// The authors' ResNet per camera, pooled to one token, or a Linear per camera over the
/// controlled comparison's frozen-encoder tokens.
enum CameraEncoders {
    ResNets {
        nets: Vec<ResNet>,
        /// Only when the ResNet's width differs from d (smaller profiles); the authors' 512 = 512.
        proj: Option<Linear>,
    },
    Tokens {
        proj: Vec<Linear>,
        per_camera: usize,
    },
}

pub struct DitContext {
    means: Vec<Tensor>,
}

pub struct DitPolicy {
    cfg: DitPolicyConfig,
    varmap: VarMap,
    device: Device,
    cameras: CameraEncoders,
    proprio: Linear,
    prompt: PooledPrompt,
    encoder: Vec<EncoderLayer>,
    action_proj: FeedForward,
    action_pos: Tensor,
    time: TimeNet,
    decoder: Vec<DecoderBlock>,
    final_mod: ShiftScale,
    head: Linear,
    schedule: NoiseSchedule,
    sampler: Ddim,
    rng: Mutex<SmallRng>,
}

impl DitPolicy {
    fn build(cfg: DitPolicyConfig, dev: &Device) -> Result<Self> {
        match cfg.recipe {
            Some(r) => r.validate()?,
            None if cfg.sampler.prediction != Prediction::Epsilon => {
                return Err(invalid(
                    "DiT-Policy sampler.prediction",
                    format!(
                        "must be epsilon, the authors' target (a recipe sets another), got {:?}",
                        cfg.sampler.prediction
                    ),
                ));
            }
            None => {}
        }
        if cfg.encoder_layers != cfg.decoder_layers || cfg.encoder_layers == 0 {
            return Err(invalid(
                "DiT-Policy config",
                "decoder block i is conditioned on encoder layer i: need equal, non-zero depths",
            ));
        }
        if !cfg.dim.is_multiple_of(cfg.num_heads) {
            return Err(invalid("DiT-Policy config", "dim must divide into the heads"));
        }
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, cfg.seed, DType::F32, dev);
        let d = cfg.dim;
        let cameras = match cfg.vision {
            BaselineVision::Own => {
                let nets = (0..cfg.num_cameras)
                    .map(|i| ResNet::new(&cfg.resnet, vb.pp(format!("cameras.{i}"))))
                    .collect::<candle_core::Result<_>>()?;
                let feat = cfg.resnet.out_channels();
                let proj =
                    (feat != d).then(|| linear(feat, d, vb.pp("vision_proj"))).transpose()?;
                CameraEncoders::ResNets { nets, proj }
            }
            BaselineVision::Tokens { dim, per_camera, .. } => CameraEncoders::Tokens {
                proj: (0..cfg.num_cameras)
                    .map(|i| linear(dim, d, vb.pp(format!("cameras.{i}.proj"))))
                    .collect::<candle_core::Result<_>>()?,
                per_camera,
            },
        };
        let layer = |i: usize| -> Result<EncoderLayer> {
            let vb = vb.pp(format!("encoder.{i}"));
            Ok(EncoderLayer {
                attn: attention(d, cfg.num_heads, vb.pp("attn"))?,
                norm1: LayerNorm::new(d, 1e-5, vb.pp("norm1"))?,
                ffn: FeedForward::new(d, cfg.ffn_dim, d, Gelu::Tanh, xavier, vb.pp("ffn"))?,
                norm2: LayerNorm::new(d, 1e-5, vb.pp("norm2"))?,
            })
        };
        let n = cfg.action_horizon;
        let (train_timesteps, sampler) = match cfg.recipe {
            Some(r) => (r.train_timesteps, r.sampler),
            None => (cfg.train_timesteps, cfg.sampler),
        };
        let schedule = NoiseSchedule::squaredcos_cap_v2(train_timesteps);
        Ok(Self {
            cameras,
            proprio: linear(cfg.proprio_dim, d, vb.pp("proprio"))?,
            prompt: PooledPrompt::new(cfg.language, d, vb.pp("prompt"))?,
            encoder: (0..cfg.encoder_layers).map(layer).collect::<Result<_>>()?,
            // Linear(A, A) -> GELU -> Linear(A, d), left at PyTorch's default initialisation.
            action_proj: FeedForward::torch_default(
                cfg.action_dim,
                cfg.action_dim,
                d,
                Gelu::Tanh,
                vb.pp("action_proj"),
            )?,
            // xavier_uniform_ of the authors' [n, 1, d] table: fan_in d, fan_out n d.
            action_pos: vb.get_with_hints((n, d), "action_pos", xavier(d, n * d))?,
            time: TimeNet::new(cfg.timestep_freq_dim, d, dev, vb.pp("time"))?,
            decoder: (0..cfg.decoder_layers)
                .map(|i| DecoderBlock::new(&cfg, vb.pp(format!("decoder.{i}"))))
                .collect::<Result<_>>()?,
            final_mod: ShiftScale::new(d, vb.pp("final_mod"))?,
            head: linear_init(d, cfg.action_dim, candle_nn::init::ZERO, vb.pp("head"))?,
            sampler: Ddim::new(&schedule, sampler)?,
            schedule,
            rng: sampling_rng(cfg.seed),
            device: dev.clone(),
            varmap,
            cfg,
        })
    }

    /// Observation tokens [B, 1 + h (k cameras + 1), d]: prompt, then per timestep each camera's
    /// k tokens (1 from a ResNet) and the proprioception.
    pub fn tokens(
        &self,
        obs: &ObsWindow,
        prompt: &Prompt,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let cfg = &self.cfg;
        let (b, t) = check_obs(obs, cfg.num_cameras, cfg.obs_horizon, cfg.proprio_dim)?;
        let mut per_step = Vec::with_capacity(cfg.num_cameras + 1);
        for (i, cam) in obs.cameras.iter().enumerate() {
            per_step.push(match &self.cameras {
                CameraEncoders::ResNets { nets, proj } => {
                    let px = pixels(cam)?;
                    let (_, _, c, h, w) = px.dims5()?;
                    let img = imagenet_normalize(&px.reshape((b * t, c, h, w))?)?;
                    let mut f = nets[i].forward(&img)?.flatten_from(2)?.mean(D::Minus1)?;
                    if let Some(p) = proj {
                        f = p.forward(&f)?;
                    }
                    f.reshape((b, t, 1, cfg.dim))?
                }
                CameraEncoders::Tokens { proj, per_camera } => {
                    proj[i].forward(&cam.pooled_tokens(*per_camera)?)?
                }
            });
        }
        let prop = dropout(&masked_proprio(obs)?, cfg.proprio_dropout, rng.as_deref_mut())?;
        per_step.push(self.proprio.forward(&prop)?.unsqueeze(2)?);
        let obs_tokens = Tensor::cat(&per_step, 2)?.reshape((b, (), cfg.dim))?;
        let x = Tensor::cat(&[self.prompt.forward(prompt)?.unsqueeze(1)?, obs_tokens], 1)?;
        dropout(&x, cfg.dropout, rng)
    }

    /// Runs the encoder once; its per-layer means condition every denoising step.
    pub fn encode(
        &self,
        obs: &ObsWindow,
        prompt: &Prompt,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<DitContext> {
        let mut x = self.tokens(obs, prompt, rng.as_deref_mut())?;
        let pos = sinusoidal_range(x.dim(1)?, self.cfg.dim, &self.device)?;
        let mut means = Vec::with_capacity(self.encoder.len());
        for layer in &self.encoder {
            x = layer.forward(&x, &pos, self.cfg.dropout, rng.as_deref_mut())?;
            means.push(x.mean(1)?);
        }
        Ok(DitContext { means })
    }

    /// eps(x_t, t | observations): `x_t` [B, n, A], `t` [B] -> [B, n, A]; dropout when `rng`
    /// is given (training).
    pub fn predict_noise(
        &self,
        ctx: &DitContext,
        x_t: &Tensor,
        t: &Tensor,
        mut rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let time = self.time.forward(t)?;
        let mut x = self.action_proj.forward(x_t, 0.0, None)?.broadcast_add(&self.action_pos)?;
        for (blk, mean) in self.decoder.iter().zip(&ctx.means) {
            x = blk.forward(&x, &(mean + &time)?, self.cfg.dropout, rng.as_deref_mut())?;
        }
        let last = ctx.means.last().expect("at least one encoder layer");
        let x = self.final_mod.forward(&x, &(last + &time)?)?;
        Ok(self.head.forward(&x)?)
    }
}

impl Policy for DitPolicy {
    policy_plumbing!();

    fn loss(&self, batch: &Batch, rng: &mut SmallRng) -> Result<Tensor> {
        let draws = LossDraws::of(self.cfg.recipe);
        let (chunk, weight) =
            chunk_and_weight(batch, self.cfg.action_horizon, self.cfg.action_dim)?;
        let ctx = self.encode(&batch.obs, &batch.prompt, Some(&mut *rng))?;
        let ctx = DitContext {
            means: ctx
                .means
                .iter()
                .map(|m| repeat_samples(m, draws.copies))
                .collect::<Result<_>>()?,
        };
        let (chunk, weight) = (chunk.unsqueeze(1)?, weight.unsqueeze(1)?);
        diffusion_loss(&chunk, &weight, &self.schedule, draws, rng, |x_t, t, rng| {
            self.predict_noise(&ctx, x_t, t, Some(rng))
        })
    }

    fn act(&self, obs: &ObsWindow, prompt: &Prompt) -> Result<Tensor> {
        let ctx = self.encode(obs, prompt, None)?;
        let b = ctx.means[0].dim(0)?;
        let shape = (b, self.cfg.action_horizon, self.cfg.action_dim);
        let x =
            crate::rng::randn(&mut *self.rng.lock().expect("rng poisoned"), shape, &self.device)?;
        self.sampler.sample(x, |x, t| {
            Ok(self.predict_noise(&ctx, x, &timestep_tensor(t, b, &self.device)?, None)?.detach())
        })
    }
}

loadable_policy!(DitPolicy, DitPolicyConfig, "dit_policy");

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::LoadablePolicy;
    use crate::testing::{self, Sizes, max_diff};

    const SIZES: Sizes = Sizes {
        cameras: 2,
        image: 16,
        obs_horizon: 1,
        action_horizon: 4,
        proprio_dim: 5,
        action_dim: 3,
        vocab: 9,
    };

    fn tiny() -> DitPolicyConfig {
        DitPolicyConfig {
            dim: 16,
            num_heads: 2,
            encoder_layers: 2,
            decoder_layers: 2,
            ffn_dim: 32,
            obs_horizon: 1,
            action_horizon: 4,
            proprio_dim: 5,
            action_dim: 3,
            num_cameras: 2,
            // 16 px images leave 1x1 maps in layers 3-4: one channel per group would normalise
            // single values to a constant.
            resnet: ResNetConfig {
                base_width: 4,
                ..ResNetConfig::resnet18(GroupNormSpec::Groups { groups: 2 })
            },
            language: LanguageInput::Learned { vocab_size: 9, dim: 8 },
            dropout: 0.0,
            proprio_dropout: 0.0,
            ..DitPolicyConfig::paper()
        }
    }

    #[test]
    fn dit_policy_paper_size_and_sampler() -> Result<()> {
        let cfg = DitPolicyConfig::paper();
        let model = DitPolicy::new(cfg, &Device::Cpu)?;
        let resnet: usize = model
            .varmap()
            .data()
            .lock()
            .unwrap()
            .iter()
            .filter(|(k, _)| k.starts_with("cameras."))
            .map(|(_, v)| v.elem_count())
            .sum();
        let total = model.num_params();
        println!(
            "DiT-Policy paper: {total} parameters, {resnet} in 4 ResNet-18, {} noise net and tokenizers",
            total - resnet
        );
        assert_eq!(resnet, 4 * 11_176_512);
        // baselines.md: the noise net is ~48M.
        assert!((45_000_000..52_000_000).contains(&(total - resnet)), "{}", total - resnet);
        assert_eq!(model.sampler.timesteps(), &[84, 72, 60, 48, 36, 24, 12, 0]);
        Ok(())
    }

    #[test]
    fn dit_policy_time_features_and_action_projection_follow_the_authors() -> Result<()> {
        // `_TimeNetwork`: w_i = exp(-ln(10000) i / (half - 1)); with half = 4, 10000^(-i/3).
        let want = [1.0, 10_000f64.powf(-1.0 / 3.0), 10_000f64.powf(-2.0 / 3.0), 1e-4];
        for (got, want) in time_frequencies(8).iter().zip(want) {
            assert!((*got as f64 - want).abs() <= 1e-6 * want, "{got} vs {want}");
        }
        // And the authors' own module's output (policies/tests/fixtures/README.md).
        let fixtures: serde_json::Value =
            serde_json::from_str(include_str!("../tests/fixtures/reference_fixtures.json"))
                .unwrap();
        let reference = &fixtures["dit_policy_time_features"];
        let floats = |v: &serde_json::Value| -> Vec<f32> {
            v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
        };
        let net = TimeNet::new(8, 4, &Device::Cpu, VarBuilder::zeros(DType::F32, &Device::Cpu))?;
        let t = Tensor::new(floats(&reference["t"]), &Device::Cpu)?;
        let got = net.features(&t)?.to_vec2::<f32>()?;
        for (row, want) in got.iter().zip(reference["features"].as_array().unwrap()) {
            for (g, w) in row.iter().zip(floats(want)) {
                assert!((g - w).abs() < 1e-5, "{g} vs the authors' {w}");
            }
        }
        // `ac_proj`: Linear(A, A) -> GELU -> Linear(A, d).
        let model = DitPolicy::new(tiny(), &Device::Cpu)?;
        let vars = model.varmap().data().lock().unwrap();
        assert_eq!(vars["action_proj.fc1.weight"].dims(), &[3, 3]);
        assert_eq!(vars["action_proj.fc2.weight"].dims(), &[16, 3]);
        let err = DitPolicy::new(DitPolicyConfig { timestep_freq_dim: 2, ..tiny() }, &Device::Cpu);
        let msg = err.err().unwrap().to_string();
        assert!(msg.contains("timestep_freq_dim") && msg.contains("got 2"), "{msg}");
        Ok(())
    }

    #[test]
    fn dit_policy_every_variable_learns() -> Result<()> {
        let model = DitPolicy::new(
            DitPolicyConfig { dropout: 0.1, proprio_dropout: 0.2, ..tiny() },
            &Device::Cpu,
        )?;
        testing::every_variable_learns(&model, &testing::batch(&SIZES, 3, 1, 7)?)
    }

    #[test]
    fn dit_policy_overfits_a_tiny_dataset() -> Result<()> {
        // One camera: the ResNet's convolutions dominate the step on this CPU.
        let cfg = DitPolicyConfig { num_cameras: 1, dim: 32, ..tiny() };
        let model = DitPolicy::new(cfg, &Device::Cpu)?;
        let sizes = Sizes { cameras: 1, ..SIZES };
        testing::overfits(&model, &sizes, 250, 5e-3, 5.0, true)
    }

    #[test]
    fn dit_policy_trains_with_a_shared_recipe() -> Result<()> {
        // x0 target, timesteps favouring the noisy end, two noisy copies per window.
        let cfg =
            DitPolicyConfig { num_cameras: 1, dim: 32, recipe: Some(testing::recipe(2)), ..tiny() };
        let model = DitPolicy::new(cfg, &Device::Cpu)?;
        assert_eq!(model.sampler.timesteps(), &[84, 72, 60, 48, 36, 24, 12, 0]);
        let sizes = Sizes { cameras: 1, ..SIZES };
        testing::overfits(&model, &sizes, 250, 5e-3, 4.0, true)
    }

    #[test]
    fn dit_policy_noise_copies_equal_repeated_windows() -> Result<()> {
        let dev = Device::Cpu;
        let cfg = |k| DitPolicyConfig { recipe: Some(testing::recipe(k)), ..tiny() };
        let b = testing::batch(&SIZES, 2, 1, 3)?;
        let (copies, plain) = (DitPolicy::new(cfg(3), &dev)?, DitPolicy::new(cfg(1), &dev)?);
        testing::noise_copies_equal_repeated_windows(&copies, &plain, &b, 3)
    }

    #[test]
    fn dit_policy_save_load_round_trip() -> Result<()> {
        let dev = Device::Cpu;
        let model = DitPolicy::new(tiny(), &dev)?;
        testing::save_load_round_trip(&model, &DitPolicy::new(tiny(), &dev)?, &SIZES)
    }

    #[test]
    fn dit_policy_conditions_on_cameras_prompt_and_active_proprio_only() -> Result<()> {
        let model = DitPolicy::new(tiny(), &Device::Cpu)?;
        let b = testing::batch(&SIZES, 2, 1, 5)?;
        let base = model.tokens(&b.obs, &b.prompt, None)?;
        assert_eq!(base.dims(), &[2, 1 + 2 + 1, 16]);
        // The inactive last proprio slot has no influence; an active one does.
        let mut obs = b.obs.clone();
        let bump = |col: usize| -> Result<Tensor> {
            let mut m = vec![0f32; 5];
            m[col] = 3.0;
            Ok(b.obs.proprio.broadcast_add(&Tensor::from_vec(m, 5, &Device::Cpu)?)?)
        };
        obs.proprio = bump(4)?;
        assert_eq!(max_diff(&base, &model.tokens(&obs, &b.prompt, None)?), 0.0);
        obs.proprio = bump(0)?;
        assert!(max_diff(&base, &model.tokens(&obs, &b.prompt, None)?) > 1e-4);
        // Another prompt changes the prompt token only.
        let other = testing::batch(&SIZES, 2, 1, 6)?;
        let changed = model.tokens(&b.obs, &other.prompt, None)?;
        assert!(max_diff(&base.narrow(1, 0, 1)?, &changed.narrow(1, 0, 1)?) > 1e-4);
        assert_eq!(max_diff(&base.narrow(1, 1, 3)?, &changed.narrow(1, 1, 3)?), 0.0);
        // Camera 1's image reaches its token only.
        let mut obs = b.obs.clone();
        obs.cameras[1] = other.obs.cameras[1].clone();
        let changed = model.tokens(&obs, &b.prompt, None)?;
        assert!(max_diff(&base.narrow(1, 2, 1)?, &changed.narrow(1, 2, 1)?) > 1e-4);
        assert_eq!(max_diff(&base.narrow(1, 1, 1)?, &changed.narrow(1, 1, 1)?), 0.0);
        // Wrong camera counts are refused.
        obs.cameras.pop();
        let msg = model.act(&obs, &b.prompt).err().unwrap().to_string();
        assert!(msg.contains("cameras"), "{msg}");
        Ok(())
    }
}
