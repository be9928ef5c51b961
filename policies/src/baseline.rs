//! Pieces the baselines share: how they read the harness's observations and prompt, seeded
//! dropout, the masked diffusion loss, and PyTorch's initialisers where their authors rely on them.

use std::sync::Mutex;

use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{Embedding, Init, VarBuilder, embedding};
use rand::Rng;
use rand::rngs::SmallRng;
use serde::{Deserialize, Serialize};

use crate::diffusion::{
    Ddim, Ddpm, DiffusionRecipe, NoiseSchedule, Prediction, denoising_loss, timestep_tensor,
};
use crate::error::{Result, invalid};
use crate::inputs::{FrozenEncoder, LanguageInput, per_sample};
use crate::nn::{Linear, linear, matmul, scaled_masked_softmax};
use crate::policy::{Batch, Camera, ObsWindow, Prompt};

/// How a baseline sees its cameras.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BaselineVision {
    /// Its authors' trainable image encoder.
    #[default]
    Own,
    /// The controlled comparison: the frozen-encoder tokens every policy gets (`dim` wide, from
    /// `encoder`), pooled to `per_camera` tokens per frame ([`Camera::pooled_tokens`]).
    Tokens {
        dim: usize,
        per_camera: usize,
        // Left out for DINOv2-S, so configurations from before the choice read the same.
        #[serde(default, skip_serializing_if = "FrozenEncoder::is_dinov2")]
        encoder: FrozenEncoder,
    },
}

/// The RGB frames [B, h, 3, H, W] of a camera; the baselines train their own image encoders.
pub(crate) fn pixels(cam: &Camera) -> Result<&Tensor> {
    match cam {
        Camera::Pixels(px) => Ok(px),
        Camera::Tokens(_) => Err(invalid(
            "camera",
            "got precomputed tokens, this baseline is configured to encode pixels itself",
        )),
    }
}

/// Checks the window against the configured sizes; returns (B, h).
pub(crate) fn check_obs(
    obs: &ObsWindow,
    cameras: usize,
    horizon: usize,
    proprio_dim: usize,
) -> Result<(usize, usize)> {
    let (b, t, p) = obs.proprio.dims3()?;
    if t != horizon || p != proprio_dim {
        return Err(invalid(
            "proprio",
            format!("[{b}, {t}, {p}], expected [B, {horizon}, {proprio_dim}]"),
        ));
    }
    if obs.cameras.len() != cameras {
        return Err(invalid(
            "cameras",
            format!("{} given, the model has one encoder for each of {cameras}", obs.cameras.len()),
        ));
    }
    Ok((b, t))
}

/// Proprioception with inactive slots zeroed: [B, h, P].
pub(crate) fn masked_proprio(obs: &ObsWindow) -> Result<Tensor> {
    let (b, t, p) = obs.proprio.dims3()?;
    let mask = per_sample(&obs.proprio_mask, b, p, "proprio mask")?.unsqueeze(1)?;
    Ok(obs.proprio.broadcast_mul(&mask.broadcast_as((b, t, p))?)?)
}

/// The prompt as one vector: the mask-weighted mean of its token features, then a Linear.
/// Neither DiT-Policy nor Diffusion Policy is language-conditioned in its authors' code; this is
/// how our multi-task harness gives them the instruction.
#[derive(Debug, Clone)]
pub(crate) struct PooledPrompt {
    embedding: Option<Embedding>,
    proj: Linear,
    language: LanguageInput,
}

impl PooledPrompt {
    pub fn new(language: LanguageInput, dim: usize, vb: VarBuilder) -> Result<Self> {
        let (embedding, width) = match language {
            LanguageInput::Learned { vocab_size, dim } => {
                (Some(embedding(vocab_size, dim, vb.pp("embedding"))?), dim)
            }
            LanguageInput::Embeddings { dim } => (None, dim),
        };
        Ok(Self { embedding, proj: linear(width, dim, vb.pp("proj"))?, language })
    }

    /// [B, dim].
    pub fn forward(&self, prompt: &Prompt) -> Result<Tensor> {
        let feats = match (prompt, &self.embedding) {
            (Prompt::Tokens { ids, .. }, Some(e)) => e.forward(ids)?,
            (Prompt::Embeddings { embeddings, .. }, None) => embeddings.clone(),
            _ => {
                return Err(invalid(
                    "prompt",
                    format!("does not match the configured {:?}", self.language),
                ));
            }
        };
        let m = prompt.mask().to_dtype(DType::F32)?.unsqueeze(D::Minus1)?;
        let count = m.sum(1)?.clamp(1f32, f32::MAX)?;
        let pooled = feats.broadcast_mul(&m)?.sum(1)?.broadcast_div(&count)?;
        Ok(self.proj.forward(&pooled)?)
    }
}

/// Inverted dropout with a seeded generator; the identity when `rng` is `None` (acting) or p = 0.
pub(crate) fn dropout(x: &Tensor, p: f64, rng: Option<&mut SmallRng>) -> Result<Tensor> {
    let Some(rng) = rng.filter(|_| p > 0.0) else {
        return Ok(x.clone());
    };
    let keep = (1.0 / (1.0 - p)) as f32;
    let m: Vec<f32> =
        (0..x.elem_count()).map(|_| if rng.random::<f64>() < p { 0.0 } else { keep }).collect();
    Ok((x * Tensor::from_vec(m, x.shape(), x.device())?)?)
}

/// PyTorch's default `nn.Linear`: weight and bias U(-1/sqrt(fan_in), 1/sqrt(fan_in)), for
/// layers the authors leave at it.
pub(crate) fn torch_linear(i: usize, o: usize, vb: VarBuilder) -> Result<Linear> {
    let a = 1.0 / (i as f64).sqrt();
    let init = Init::Uniform { lo: -a, up: a };
    let w = vb.get_with_hints((o, i), "weight", init)?;
    let b = vb.get_with_hints(o, "bias", init)?;
    Ok(Linear::new(w, Some(b)))
}

/// PyTorch's `xavier_uniform_` for a [fan_out, fan_in] weight.
pub(crate) fn xavier(fan_in: usize, fan_out: usize) -> Init {
    let a = (6.0 / (fan_in + fan_out) as f64).sqrt();
    Init::Uniform { lo: -a, up: a }
}

/// A Linear with the given weight initialiser and a zero bias.
pub(crate) fn linear_init(i: usize, o: usize, init: Init, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get_with_hints((o, i), "weight", init)?;
    let b = vb.get_with_hints(o, "bias", candle_nn::init::ZERO)?;
    Ok(Linear::new(w, Some(b)))
}

/// Multi-head attention as PyTorch's `nn.MultiheadAttention` runs in the baselines: dropout on
/// the attention probabilities in training, an optional additive mask, and an optional position
/// term added to queries and keys but not values (DiT-Policy's encoder). Weights drawn by
/// `in_init` (queries, keys, values) and `out_init`, biases zero (as MHA's `_reset_parameters`).
#[derive(Debug, Clone)]
pub(crate) struct MhAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

impl MhAttention {
    pub fn new(
        d: usize,
        heads: usize,
        in_init: Init,
        out_init: Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        if heads == 0 || !d.is_multiple_of(heads) {
            return Err(invalid(
                "attention heads",
                format!("must divide the width {d}, got {heads}"),
            ));
        }
        let lin = |name: &str, init| linear_init(d, d, init, vb.pp(name));
        Ok(Self {
            q: lin("q", in_init)?,
            k: lin("k", in_init)?,
            v: lin("v", in_init)?,
            o: lin("o", out_init)?,
            heads,
        })
    }

    /// `x` [B, Nq, d] attends to `context` [B, Nk, d] (None: itself); `pos` broadcasts to both
    /// and is added to queries and keys only; `mask` is additive, broadcast to [B, heads, Nq, Nk];
    /// `p` is the probability dropout, applied when `rng` is given (training).
    pub fn forward(
        &self,
        x: &Tensor,
        context: Option<&Tensor>,
        pos: Option<&Tensor>,
        mask: Option<&Tensor>,
        p: f64,
        rng: Option<&mut SmallRng>,
    ) -> Result<Tensor> {
        let ctx = context.unwrap_or(x);
        let (b, nq, d) = x.dims3()?;
        let nk = ctx.dim(1)?;
        let hd = d / self.heads;
        let split = |t: Tensor, n: usize| -> Result<Tensor> {
            Ok(t.reshape((b, n, self.heads, hd))?.transpose(1, 2)?.contiguous()?)
        };
        let (q_in, k_in) = match pos {
            Some(pos) => (x.broadcast_add(pos)?, ctx.broadcast_add(pos)?),
            None => (x.clone(), ctx.clone()),
        };
        let q = split(self.q.forward(&q_in)?, nq)?;
        let k = split(self.k.forward(&k_in)?, nk)?;
        let v = split(self.v.forward(ctx)?, nk)?;
        let probs = scaled_masked_softmax(&matmul(&q, &k.t()?)?, 1.0 / (hd as f64).sqrt(), mask)?;
        let out = matmul(&dropout(&probs, p, rng)?, &v)?;
        Ok(self.o.forward(&out.transpose(1, 2)?.reshape((b, nq, d))?)?)
    }
}

#[derive(Debug, Clone, Copy)]
pub(crate) enum Gelu {
    /// PyTorch's `approximate="tanh"` (DiT-Policy).
    Tanh,
    /// The exact erf form, PyTorch's default (Diffusion Policy).
    Erf,
}

/// Linear -> GELU -> dropout -> Linear, weights drawn by `init(fan_in, fan_out)`.
#[derive(Debug, Clone)]
pub(crate) struct FeedForward {
    fc1: Linear,
    fc2: Linear,
    gelu: Gelu,
}

impl FeedForward {
    pub fn new(
        i: usize,
        hidden: usize,
        o: usize,
        gelu: Gelu,
        init: fn(usize, usize) -> Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            fc1: linear_init(i, hidden, init(i, hidden), vb.pp("fc1"))?,
            fc2: linear_init(hidden, o, init(hidden, o), vb.pp("fc2"))?,
            gelu,
        })
    }

    /// Both layers at PyTorch's default initialisation ([`torch_linear`]).
    pub fn torch_default(
        i: usize,
        hidden: usize,
        o: usize,
        gelu: Gelu,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            fc1: torch_linear(i, hidden, vb.pp("fc1"))?,
            fc2: torch_linear(hidden, o, vb.pp("fc2"))?,
            gelu,
        })
    }

    pub fn forward(&self, x: &Tensor, p: f64, rng: Option<&mut SmallRng>) -> Result<Tensor> {
        let h = self.fc1.forward(x)?;
        let h = match self.gelu {
            Gelu::Tanh => crate::nn::gelu_tanh(&h)?,
            Gelu::Erf => crate::nn::gelu_erf(&h)?,
        };
        Ok(self.fc2.forward(&dropout(&h, p, rng)?)?)
    }
}

/// What a baseline's loss draws and regresses on: its authors' settings (uniform timesteps, the
/// noise as target, one noisy copy per window) or the controlled comparison's shared recipe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LossDraws {
    pub timestep_power: f64,
    pub prediction: Prediction,
    pub copies: usize,
}

impl LossDraws {
    pub fn of(recipe: Option<DiffusionRecipe>) -> Self {
        match recipe {
            None => Self { timestep_power: 1.0, prediction: Prediction::Epsilon, copies: 1 },
            Some(r) => Self {
                timestep_power: r.timestep_power,
                prediction: r.sampler.prediction,
                copies: r.noise_samples,
            },
        }
    }
}

/// Each sample `copies` times in a row, [B, ...] -> [B * copies, ...]: the conditioning of a
/// window's noisy copies, repeated after the observation encoder so that it runs once per window
/// (the copies' gradients sum back into it).
pub(crate) fn repeat_samples(x: &Tensor, copies: usize) -> Result<Tensor> {
    if copies == 1 {
        return Ok(x.clone());
    }
    let dims = x.dims();
    let expanded = [&[dims[0], copies][..], &dims[1..]].concat();
    let mut repeated = dims.to_vec();
    repeated[0] *= copies;
    Ok(x.unsqueeze(1)?.broadcast_as(expanded)?.reshape(repeated)?)
}

/// The batch's chunk [B, n, A] and its loss weight [B, n, A]: 1 on real steps of active slots.
pub(crate) fn chunk_and_weight(
    batch: &Batch,
    horizon: usize,
    action_dim: usize,
) -> Result<(Tensor, Tensor)> {
    let (b, n, a) = batch.action.dims3()?;
    if n != horizon || a != action_dim {
        return Err(invalid(
            "action",
            format!("must be [B, {horizon}, {action_dim}], got [{b}, {n}, {a}]"),
        ));
    }
    let mut weight = batch.action_pad.to_dtype(DType::F32)?.reshape((b, n, 1))?;
    if let Some(m) = &batch.action_mask {
        weight = weight.broadcast_mul(&per_sample(m, b, a, "action mask")?.unsqueeze(1)?)?;
    }
    Ok((batch.action.clone(), weight.broadcast_as((b, n, a))?.contiguous()?))
}

/// The denoising loss of `predict(x_t, t, rng)` on `chunks` [B, G, n, A] (G chunks per window:
/// 1, or Octo's one per observation step), averaged over the entries where `weight` (same
/// shape) is non-zero. Each chunk is noised `draws.copies` times; `predict` gets the rows
/// [B * copies * G, n, A] in that order (window, copy, chunk), so its conditioning must be
/// repeated by [`repeat_samples`] the same way. Timesteps and noise come from `rng`.
pub(crate) fn diffusion_loss(
    chunks: &Tensor,
    weight: &Tensor,
    schedule: &NoiseSchedule,
    draws: LossDraws,
    rng: &mut SmallRng,
    predict: impl FnOnce(&Tensor, &Tensor, &mut SmallRng) -> Result<Tensor>,
) -> Result<Tensor> {
    let (b, g, n, a) = chunks.dims4()?;
    let rows = b * draws.copies * g;
    let x0 = repeat_samples(chunks, draws.copies)?.reshape((rows, n, a))?;
    let weight = repeat_samples(weight, draws.copies)?.reshape((rows, n, a))?;
    let dev = chunks.device();
    let ts = schedule.sample_timesteps(rng, rows, draws.timestep_power);
    let noise = crate::rng::randn(rng, (rows, n, a), dev)?;
    let x_t = schedule.add_noise(&x0, &noise, &ts)?;
    let t = Tensor::from_vec(ts.iter().map(|&k| k as f32).collect(), rows, dev)?;
    let pred = predict(&x_t, &t, rng)?;
    Ok(denoising_loss(&pred, draws.prediction.target(&x0, &noise), Some(&weight))?)
}

/// A baseline's inference chain: its authors' sampler, or the shared recipe's DDIM.
#[derive(Debug, Clone)]
pub(crate) enum SamplerChain {
    Ddpm(Ddpm),
    Ddim(Ddim),
}

impl SamplerChain {
    /// The shared recipe's noise schedule and DDIM chain.
    pub fn of_recipe(r: &DiffusionRecipe) -> Result<(NoiseSchedule, Self)> {
        let schedule = NoiseSchedule::squaredcos_cap_v2(r.train_timesteps);
        let chain = SamplerChain::Ddim(Ddim::new(&schedule, r.sampler)?);
        Ok((schedule, chain))
    }

    /// Runs the chain from pure noise [B, n, A] (`shape`) to a chunk; the noise, and DDPM's
    /// fresh noise at every step, come from `rng`, the policy's own generator. `predict(x_t, t)`
    /// gets the step's timestep as a [B] tensor.
    pub fn sample_chunk(
        &self,
        shape: (usize, usize, usize),
        rng: &Mutex<SmallRng>,
        dev: &Device,
        predict: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let mut rng = rng.lock().expect("rng poisoned");
        let x = crate::rng::randn(&mut *rng, shape, dev)?;
        let predict = |x: &Tensor, t: usize| -> Result<Tensor> {
            Ok(predict(x, &timestep_tensor(t, shape.0, dev)?)?.detach())
        };
        match self {
            SamplerChain::Ddpm(s) => s.sample(x, &mut *rng, predict),
            SamplerChain::Ddim(s) => s.sample(x, predict),
        }
    }

    #[cfg(test)]
    pub fn timesteps(&self) -> &[usize] {
        match self {
            SamplerChain::Ddpm(s) => s.timesteps(),
            SamplerChain::Ddim(s) => s.timesteps(),
        }
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Device;
    use candle_nn::VarMap;
    use rand::SeedableRng;

    use super::*;
    use crate::testing::max_diff;

    #[test]
    fn repeated_samples_follow_each_other() -> Result<()> {
        let x = Tensor::new(&[[1f32, 2.0], [3.0, 4.0]], &Device::Cpu)?;
        let r = repeat_samples(&x, 3)?.to_vec2::<f32>()?;
        assert_eq!(
            r,
            vec![
                vec![1.0, 2.0],
                vec![1.0, 2.0],
                vec![1.0, 2.0],
                vec![3.0, 4.0],
                vec![3.0, 4.0],
                vec![3.0, 4.0]
            ]
        );
        Ok(())
    }

    #[test]
    fn attention_drops_probabilities_only_in_training() -> Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = crate::nn::seeded_var_builder(&varmap, 0, DType::F32, &dev);
        let attn = MhAttention::new(8, 2, xavier(8, 24), xavier(8, 8), vb)?;
        let x = crate::rng::randn(&mut SmallRng::seed_from_u64(1), (2, 5, 8), &dev)?;
        let plain = attn.forward(&x, None, None, None, 0.0, None)?;
        assert_eq!(max_diff(&plain, &attn.forward(&x, None, None, None, 0.5, None)?), 0.0);
        let mut rng = SmallRng::seed_from_u64(2);
        let dropped = attn.forward(&x, None, None, None, 0.5, Some(&mut rng))?;
        assert!(max_diff(&plain, &dropped) > 1e-3, "dropout changed nothing");
        // A mask that hides every key but the first makes each query read that key's value.
        let allowed = Tensor::new(&[[1f32, 0.0, 0.0, 0.0, 0.0]], &dev)?;
        let masked =
            attn.forward(&x, None, None, Some(&crate::nn::additive_mask(&allowed)?), 0.0, None)?;
        let first = masked.narrow(1, 0, 1)?.broadcast_as(masked.shape())?;
        assert!(max_diff(&masked, &first) < 1e-5);
        Ok(())
    }
}
