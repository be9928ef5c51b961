//! Multi-head attention with QK-norm (RMSNorm over each head's queries and keys, Dehghani et al.
//! 2023), used for self-attention (`context = None`) and cross-attention.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::{Linear, RmsNorm, linear, matmul, scaled_masked_softmax};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AttentionConfig {
    pub dim: usize,
    pub num_heads: usize,
    pub qk_norm: bool,
    pub norm_eps: f64,
}

#[derive(Debug, Clone)]
pub struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    qk_norm: Option<(RmsNorm, RmsNorm)>,
    num_heads: usize,
    head_dim: usize,
}

impl Attention {
    pub fn new(cfg: &AttentionConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.num_heads == 0 || !cfg.dim.is_multiple_of(cfg.num_heads) {
            candle_core::bail!(
                "attention: dim {} is not divisible by {} heads",
                cfg.dim,
                cfg.num_heads
            );
        }
        let head_dim = cfg.dim / cfg.num_heads;
        let qk_norm = if cfg.qk_norm {
            Some((
                RmsNorm::new(head_dim, cfg.norm_eps, vb.pp("q_norm"))?,
                RmsNorm::new(head_dim, cfg.norm_eps, vb.pp("k_norm"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            q: linear(cfg.dim, cfg.dim, vb.pp("q"))?,
            k: linear(cfg.dim, cfg.dim, vb.pp("k"))?,
            v: linear(cfg.dim, cfg.dim, vb.pp("v"))?,
            o: linear(cfg.dim, cfg.dim, vb.pp("o"))?,
            qk_norm,
            num_heads: cfg.num_heads,
            head_dim,
        })
    }

    /// `x`: [B, Nq, D]; `context`: [B, Nk, D] (None: self-attention); `mask`: additive, any shape
    /// that broadcasts to [B, heads, Nq, Nk] (see [`additive_mask`]).
    pub fn forward(
        &self,
        x: &Tensor,
        context: Option<&Tensor>,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.forward_kv(x, &self.key_value(context.unwrap_or(x))?, mask)
    }

    /// Keys and values of a context, reusable across queries (e.g. every denoising step).
    pub fn key_value(&self, context: &Tensor) -> Result<KeyValue> {
        let (b, nk, _) = context.dims3()?;
        let mut k = self.heads(self.k.forward(context)?, b, nk)?;
        if let Some((_, kn)) = &self.qk_norm {
            k = kn.forward(&k)?;
        }
        let v = self.heads(self.v.forward(context)?, b, nk)?;
        Ok(KeyValue { k: k.transpose(1, 2)?.contiguous()?, v: v.transpose(1, 2)?.contiguous()? })
    }

    /// Attention of `x` to precomputed keys and values.
    pub fn forward_kv(&self, x: &Tensor, kv: &KeyValue, mask: Option<&Tensor>) -> Result<Tensor> {
        let (b, nq, d) = x.dims3()?;
        let mut q = self.heads(self.q.forward(x)?, b, nq)?;
        if let Some((qn, _)) = &self.qk_norm {
            q = qn.forward(&q)?;
        }
        let q = q.transpose(1, 2)?.contiguous()?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let p = scaled_masked_softmax(&matmul(&q, &kv.k.t()?)?, scale, mask)?;
        let out = matmul(&p, &kv.v)?;
        self.o.forward(&out.transpose(1, 2)?.reshape((b, nq, d))?)
    }

    fn heads(&self, t: Tensor, b: usize, n: usize) -> Result<Tensor> {
        t.reshape((b, n, self.num_heads, self.head_dim))
    }
}

/// Per-head keys and values [B, heads, Nk, head_dim].
#[derive(Debug, Clone)]
pub struct KeyValue {
    k: Tensor,
    v: Tensor,
}

impl KeyValue {
    /// Each sample's keys and values `copies` times in a row: [B, ...] -> [B * copies, ...], so
    /// several queries per observation share one encoder pass (gradients sum back).
    pub fn repeat_batch(&self, copies: usize) -> Result<KeyValue> {
        let repeat = |t: &Tensor| -> Result<Tensor> {
            let (b, h, n, d) = t.dims4()?;
            t.unsqueeze(1)?.broadcast_as((b, copies, h, n, d))?.reshape((b * copies, h, n, d))
        };
        Ok(KeyValue { k: repeat(&self.k)?, v: repeat(&self.v)? })
    }
}

/// Converts a 0/1 "may attend" tensor (any dtype) into an additive mask: 0 where allowed, a large
/// negative number elsewhere (finite, so a fully masked row stays a valid distribution).
pub fn additive_mask(allowed: &Tensor) -> Result<Tensor> {
    (allowed.to_dtype(DType::F32)? - 1.0)? * 1e9
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, IndexOp};
    use candle_nn::VarMap;

    #[test]
    fn masked_keys_have_no_influence() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = crate::nn::seeded_var_builder(&vm, 0, DType::F32, &dev);
        let cfg = AttentionConfig { dim: 8, num_heads: 2, qk_norm: true, norm_eps: 1e-6 };
        let attn = Attention::new(&cfg, vb)?;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(1);
        let x = crate::rng::randn(&mut rng, (1, 3, 8), &dev)?;
        // Query 0 may only see key 0.
        let allowed = Tensor::new(&[[1f32, 0., 0.], [1., 1., 1.], [1., 1., 1.]], &dev)?;
        let mask = additive_mask(&allowed)?;
        let y1 = attn.forward(&x, None, Some(&mask))?;
        let x2 =
            x.slice_assign(&[0..1, 1..3, 0..8], &Tensor::zeros((1, 2, 8), DType::F32, &dev)?)?;
        let y2 = attn.forward(&x2, None, Some(&mask))?;
        let d0 = (y1.i((.., 0))? - y2.i((.., 0))?)?.abs()?.max_all()?.to_scalar::<f32>()?;
        let d1 = (y1.i((.., 1))? - y2.i((.., 1))?)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d0 < 1e-6, "masked keys changed query 0 by {d0}");
        assert!(d1 > 1e-4, "unmasked query did not react ({d1})");
        Ok(())
    }
}
