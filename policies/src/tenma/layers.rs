//! The residual pre-norm sub-layers the encoder and decoder blocks are built from.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;

use super::config::TenmaConfig;
use crate::error::Result;
use crate::nn::{Attention, AttentionConfig, KeyValue, Mlp, RmsNorm};

pub(super) fn attn_cfg(cfg: &TenmaConfig) -> AttentionConfig {
    AttentionConfig {
        dim: cfg.dim,
        num_heads: cfg.num_heads,
        qk_norm: true,
        norm_eps: cfg.norm_eps,
    }
}

/// Residual pre-norm attention sub-layer.
#[derive(Debug, Clone)]
pub(super) struct AttnLayer {
    norm: RmsNorm,
    pub(super) attn: Attention,
}

impl AttnLayer {
    pub(super) fn new(cfg: &TenmaConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: RmsNorm::new(cfg.dim, cfg.norm_eps, vb.pp("norm"))?,
            attn: Attention::new(&attn_cfg(cfg), vb.pp("attn"))?,
        })
    }

    pub(super) fn forward(
        &self,
        x: &Tensor,
        context: Option<&Tensor>,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        Ok((x + self.attn.forward(&self.norm.forward(x)?, context, mask)?)?)
    }

    pub(super) fn forward_kv(&self, x: &Tensor, kv: &KeyValue, mask: &Tensor) -> Result<Tensor> {
        Ok((x + self.attn.forward_kv(&self.norm.forward(x)?, kv, Some(mask))?)?)
    }
}

#[derive(Debug, Clone)]
pub(super) struct MlpLayer {
    norm: RmsNorm,
    mlp: Mlp,
}

impl MlpLayer {
    pub(super) fn new(cfg: &TenmaConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: RmsNorm::new(cfg.dim, cfg.norm_eps, vb.pp("norm"))?,
            mlp: Mlp::new(cfg.dim, cfg.mlp_ratio * cfg.dim, cfg.dim, vb.pp("mlp"))?,
        })
    }

    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok((x + self.mlp.forward(&self.norm.forward(x)?)?)?)
    }
}
