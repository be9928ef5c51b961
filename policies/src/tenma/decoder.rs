//! The DiT decoder block: AdaLN-zero modulation and gating, cross-attention to the aligned
//! observation tokens.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;

use super::config::TenmaConfig;
use super::layers::{AttnLayer, attn_cfg};
use crate::error::Result;
use crate::nn::{AdaLnZero, Attention, KeyValue, Mlp, RmsNorm, modulate};

/// DiT block with cross-attention: AdaLN-zero modulates and gates self-attention and the MLP;
/// cross-attention to the aligned observation tokens is a plain pre-norm residual.
#[derive(Debug, Clone)]
pub(super) struct DecoderBlock {
    ada: AdaLnZero,
    norm1: RmsNorm,
    self_attn: Attention,
    pub(super) cross: AttnLayer,
    norm2: RmsNorm,
    mlp: Mlp,
}

impl DecoderBlock {
    pub(super) fn new(cfg: &TenmaConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.dim;
        Ok(Self {
            ada: AdaLnZero::new(d, d, 6, vb.pp("ada"))?,
            norm1: RmsNorm::new(d, cfg.norm_eps, vb.pp("norm1"))?,
            self_attn: Attention::new(&attn_cfg(cfg), vb.pp("self_attn"))?,
            cross: AttnLayer::new(cfg, vb.pp("cross"))?,
            norm2: RmsNorm::new(d, cfg.norm_eps, vb.pp("norm2"))?,
            mlp: Mlp::new(d, cfg.mlp_ratio * d, d, vb.pp("mlp"))?,
        })
    }

    /// `x`: [B, n, d]; `c`: [B, d]; `kv`: this block's keys/values of the observation tokens;
    /// `mask`: [n, T S].
    pub(super) fn forward(
        &self,
        x: &Tensor,
        c: &Tensor,
        kv: &KeyValue,
        mask: &Tensor,
    ) -> Result<Tensor> {
        let m = self.ada.forward(c)?;
        let h = self.self_attn.forward(
            &modulate(&self.norm1.forward(x)?, &m[0], &m[1])?,
            None,
            None,
        )?;
        let x = (x + h.broadcast_mul(&m[2])?)?;
        let x = self.cross.forward_kv(&x, kv, mask)?;
        let h = self.mlp.forward(&modulate(&self.norm2.forward(&x)?, &m[3], &m[4])?)?;
        Ok((x + h.broadcast_mul(&m[5])?)?)
    }
}
