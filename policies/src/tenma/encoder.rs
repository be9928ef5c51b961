//! The encoder over observation and prompt tokens: Joint State-Time blocks, or one full
//! block-causal attention for the ablation.

use candle_core::Tensor;
use candle_nn::VarBuilder;

use super::config::{EncoderAttention, TenmaConfig};
use super::layers::{AttnLayer, MlpLayer};
use super::masks::{causal_mask, full_attention_mask};
use crate::error::Result;
use crate::nn::additive_mask;

/// One Joint State-Time block.
#[derive(Debug, Clone)]
pub(super) struct FactorizedBlock {
    temporal: AttnLayer,
    state: AttnLayer,
    language: AttnLayer,
    mlp: MlpLayer,
}

impl FactorizedBlock {
    /// `x`: [B, T, S, d]; `lang`: [B, L, d]; `lang_mask`: additive [B, 1, 1, L]; `causal`: [T, T].
    fn forward(
        &self,
        x: &Tensor,
        lang: &Tensor,
        lang_mask: &Tensor,
        causal: &Tensor,
    ) -> Result<Tensor> {
        let (b, t, s, d) = x.dims4()?;
        // Temporal: each spatial position attends to itself at the same or earlier timesteps.
        let xt = x.transpose(1, 2)?.contiguous()?.reshape((b * s, t, d))?;
        let xt = self.temporal.forward(&xt, None, Some(causal))?;
        // State: all tokens of one timestep, bidirectional.
        let xs = xt.reshape((b, s, t, d))?.transpose(1, 2)?.contiguous()?.reshape((b * t, s, d))?;
        let xs = self.state.forward(&xs, None, None)?;
        // Language: every observation token attends to the prompt.
        let xf = self.language.forward(&xs.reshape((b, t * s, d))?, Some(lang), Some(lang_mask))?;
        self.mlp.forward(&xf)?.reshape((b, t, s, d)).map_err(Into::into)
    }
}

/// One full-attention block over [language; observation tokens].
#[derive(Debug, Clone)]
pub(super) struct FullBlock {
    attn: AttnLayer,
    mlp: MlpLayer,
}

#[derive(Debug, Clone)]
pub(super) enum Encoder {
    Factorized(Vec<FactorizedBlock>),
    Full(Vec<FullBlock>),
}

impl Encoder {
    pub(super) fn new(cfg: &TenmaConfig, vb: &VarBuilder) -> Result<Self> {
        Ok(match cfg.encoder_attention {
            EncoderAttention::Factorized => Encoder::Factorized(
                (0..cfg.encoder_layers)
                    .map(|i| {
                        let vb = vb.pp(format!("encoder.{i}"));
                        Ok(FactorizedBlock {
                            temporal: AttnLayer::new(cfg, vb.pp("temporal"))?,
                            state: AttnLayer::new(cfg, vb.pp("state"))?,
                            language: AttnLayer::new(cfg, vb.pp("language"))?,
                            mlp: MlpLayer::new(cfg, vb.pp("mlp"))?,
                        })
                    })
                    .collect::<Result<_>>()?,
            ),
            EncoderAttention::Full => Encoder::Full(
                (0..cfg.encoder_layers)
                    .map(|i| {
                        let vb = vb.pp(format!("encoder.{i}"));
                        Ok(FullBlock {
                            attn: AttnLayer::new(cfg, vb.pp("attn"))?,
                            mlp: MlpLayer::new(cfg, vb.pp("mlp"))?,
                        })
                    })
                    .collect::<Result<_>>()?,
            ),
        })
    }

    /// `x`: the embedded observation tokens [B, T, S, d]; `lang`: the prompt tokens [B, L, d]
    /// with their [B, L] mask. Returns [B, T, S, d].
    pub(super) fn forward(&self, x: Tensor, lang: &Tensor, lang_mask: &Tensor) -> Result<Tensor> {
        let (b, t, s, d) = x.dims4()?;
        let l = lang.dim(1)?;
        match self {
            Encoder::Factorized(blocks) => {
                let lmask = additive_mask(&lang_mask.reshape((b, 1, 1, l))?)?;
                let causal = causal_mask(t, x.device())?;
                let mut x = x;
                for blk in blocks {
                    x = blk.forward(&x, lang, &lmask, &causal)?;
                }
                Ok(x)
            }
            Encoder::Full(blocks) => {
                let mask = full_attention_mask(lang_mask, t, s)?;
                let mut seq = Tensor::cat(&[lang.clone(), x.reshape((b, t * s, d))?], 1)?;
                for blk in blocks {
                    seq = blk.mlp.forward(&blk.attn.forward(&seq, None, Some(&mask))?)?;
                }
                Ok(seq.narrow(1, l, t * s)?.reshape((b, t, s, d))?)
            }
        }
    }
}
