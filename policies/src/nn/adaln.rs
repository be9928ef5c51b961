//! AdaLN-zero (Peebles & Xie 2023): per-sample shift/scale/gate vectors regressed from a
//! conditioning vector by a zero-initialised linear layer, so every modulated residual branch
//! starts as the identity.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::Linear;

#[derive(Debug, Clone)]
pub struct AdaLnZero {
    linear: Linear,
    chunks: usize,
}

impl AdaLnZero {
    /// `chunks` vectors of width `dim` from a `cond_dim` conditioning vector.
    pub fn new(cond_dim: usize, dim: usize, chunks: usize, vb: VarBuilder) -> Result<Self> {
        let zero = candle_nn::init::ZERO;
        let weight = vb.get_with_hints((chunks * dim, cond_dim), "weight", zero)?;
        let bias = vb.get_with_hints(chunks * dim, "bias", zero)?;
        Ok(Self { linear: Linear::new(weight, Some(bias)), chunks })
    }

    /// `c`: [B, cond_dim] -> `chunks` tensors of shape [B, 1, dim] (broadcast over tokens).
    pub fn forward(&self, c: &Tensor) -> Result<Vec<Tensor>> {
        self.linear.forward(&c.silu()?)?.unsqueeze(1)?.chunk(self.chunks, D::Minus1)
    }
}

/// x * (1 + scale) + shift.
pub fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    x.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(shift)
}
