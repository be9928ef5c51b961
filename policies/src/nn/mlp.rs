//! Feed-forward blocks: the transformer MLP and the modality tokenizer.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::{Linear, RmsNorm, gelu_erf, linear};

/// Linear -> GELU (erf form, PyTorch's default) -> Linear.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(in_dim: usize, hidden: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: linear(in_dim, hidden, vb.pp("fc1"))?,
            fc2: linear(hidden, out_dim, vb.pp("fc2"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&gelu_erf(&self.fc1.forward(x)?)?)
    }
}

/// Tenma's modality tokenizer: a two-layer MLP with RMSNorm and GELU mapping one modality's raw
/// features into the shared width: Linear -> RMSNorm -> GELU -> Linear.
#[derive(Debug, Clone)]
pub struct Tokenizer {
    fc1: Linear,
    norm: RmsNorm,
    fc2: Linear,
}

impl Tokenizer {
    pub fn new(in_dim: usize, dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: linear(in_dim, dim, vb.pp("fc1"))?,
            norm: RmsNorm::new(dim, eps, vb.pp("norm"))?,
            fc2: linear(dim, dim, vb.pp("fc2"))?,
        })
    }
}

impl Module for Tokenizer {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&gelu_erf(&self.norm.forward(&self.fc1.forward(x)?)?)?)
    }
}
