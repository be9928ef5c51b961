//! The inputs every policy reads alike: where the prompt features come from, which frozen image
//! encoder makes precomputed camera tokens, and slot masks given per embodiment or per sample.

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Result, invalid};

/// Where the prompt features come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LanguageInput {
    /// Weight-free: learned token embeddings.
    Learned { vocab_size: usize, dim: usize },
    /// Precomputed embeddings of a frozen encoder (T5-small: 512 wide).
    Embeddings { dim: usize },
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
