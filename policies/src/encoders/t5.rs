//! The frozen T5 encoder (Raffel et al. 2020; the paper's language encoder, `t5-small`) on the
//! shared blocks, loaded from Hugging Face safetensors, with its Unigram tokenizer and a padding
//! mask (prompts of different lengths are batched).
//!
//! T5 attention has no biases and no 1/sqrt(d_kv) scaling: the loader gives the shared attention
//! block zero biases and queries pre-multiplied by sqrt(d_kv) (8 for d_kv = 64, exact in floating
//! point), so its usual scaling cancels.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::unigram::Unigram;
use crate::error::{Error, Result, invalid};
use crate::nn::{Attention, AttentionConfig, Linear, RmsNorm, additive_mask};

fn default_max_distance() -> usize {
    128
}

fn default_ff() -> String {
    "relu".into()
}

/// The fields of a Hugging Face `T5Config` the encoder needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct T5Config {
    pub vocab_size: usize,
    pub d_model: usize,
    pub d_kv: usize,
    pub d_ff: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    pub relative_attention_num_buckets: usize,
    #[serde(default = "default_max_distance")]
    pub relative_attention_max_distance: usize,
    pub layer_norm_epsilon: f64,
    /// "relu" (t5-small) or "gated-gelu" (T5 v1.1, Flan-T5).
    #[serde(default = "default_ff")]
    pub feed_forward_proj: String,
}

enum FeedForward {
    Relu { wi: Linear, wo: Linear },
    GatedGelu { wi0: Linear, wi1: Linear, wo: Linear },
}

impl Module for FeedForward {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            FeedForward::Relu { wi, wo } => wo.forward(&wi.forward(x)?.relu()?),
            // "gelu_new" is the tanh approximation.
            FeedForward::GatedGelu { wi0, wi1, wo } => {
                wo.forward(&(wi0.forward(x)?.gelu()? * wi1.forward(x)?)?)
            }
        }
    }
}

struct Layer {
    attn_norm: RmsNorm,
    attn: Attention,
    ff_norm: RmsNorm,
    ff: FeedForward,
}

pub struct T5Encoder {
    cfg: T5Config,
    tokenizer: Unigram,
    embed: Tensor,
    relative_bias: Tensor,
    layers: Vec<Layer>,
    final_norm: RmsNorm,
    max_len: usize,
}

/// T5's bidirectional relative-position bucket of `rel` = key position - query position,
/// computed in f32 as the reference does.
pub fn relative_bucket(rel: i64, num_buckets: usize, max_distance: usize) -> usize {
    let half = (num_buckets / 2) as i64;
    let base = if rel > 0 { half } else { 0 };
    let n = rel.abs();
    let max_exact = half / 2;
    if n < max_exact {
        return (base + n) as usize;
    }
    let scale = ((max_distance as f64 / max_exact as f64).ln()) as f32;
    let large =
        max_exact + ((n as f32 / max_exact as f32).ln() / scale * (half - max_exact) as f32) as i64;
    (base + large.min(half - 1)) as usize
}

/// HF T5 encoder tensor name -> this module's name; `None` for the decoder and LM head.
fn internal_name(name: &str) -> std::result::Result<Option<String>, String> {
    if name.starts_with("decoder.") || name == "lm_head.weight" {
        return Ok(None);
    }
    match name {
        "shared.weight" | "encoder.embed_tokens.weight" => return Ok(Some("embed".into())),
        "encoder.final_layer_norm.weight" => return Ok(Some("final_norm.weight".into())),
        "encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight" => {
            return Ok(Some("relative_bias".into()));
        }
        _ => {}
    }
    let rest = name.strip_prefix("encoder.block.").ok_or_else(|| name.to_string())?;
    let (layer, tail) = rest.split_once('.').ok_or_else(|| name.to_string())?;
    let tail = match tail {
        "layer.0.SelfAttention.q.weight" => "attn.q.weight",
        "layer.0.SelfAttention.k.weight" => "attn.k.weight",
        "layer.0.SelfAttention.v.weight" => "attn.v.weight",
        "layer.0.SelfAttention.o.weight" => "attn.o.weight",
        "layer.0.layer_norm.weight" => "attn_norm.weight",
        "layer.1.DenseReluDense.wi.weight" => "ff.wi.weight",
        "layer.1.DenseReluDense.wi_0.weight" => "ff.wi0.weight",
        "layer.1.DenseReluDense.wi_1.weight" => "ff.wi1.weight",
        "layer.1.DenseReluDense.wo.weight" => "ff.wo.weight",
        "layer.1.layer_norm.weight" => "ff_norm.weight",
        _ => return Err(name.to_string()),
    };
    Ok(Some(format!("layers.{layer}.{tail}")))
}

impl T5Encoder {
    /// Loads `dir/{config.json, model.safetensors, tokenizer.json}` (the Hugging Face `t5-small`
    /// files); prompts are truncated to `max_len` tokens.
    pub fn load(dir: &Path, max_len: usize, dev: &Device) -> Result<Self> {
        let names = ["config.json", "model.safetensors", "tokenizer.json"];
        let (files, cfg): (_, T5Config) = super::pretrained_files(dir, names, || {
            format!(
                "T5 file not found: put config.json, model.safetensors and tokenizer.json of t5-small in {} \
                 (e.g. a Hugging Face cache snapshot of t5-small)",
                dir.display()
            )
        })?;
        if cfg.num_heads * cfg.d_kv != cfg.d_model {
            return Err(invalid(
                "T5 config",
                "num_heads * d_kv must equal d_model for the shared attention block",
            ));
        }
        let file = &files[1];
        let err = |message: String| Error::Checkpoint { file: file.clone(), message };
        let mut tensors = HashMap::new();
        for (name, t) in candle_core::safetensors::load(file, dev)? {
            let Some(internal) =
                internal_name(&name).map_err(|n| err(format!("tensor {n:?} is not part of T5")))?
            else {
                continue;
            };
            let t = t.to_dtype(DType::F32)?;
            // Undo the shared block's 1/sqrt(d_kv) score scaling.
            let t = if internal.ends_with("attn.q.weight") {
                (t * (cfg.d_kv as f64).sqrt())?
            } else {
                t
            };
            tensors.insert(internal, t);
        }
        for i in 0..cfg.num_layers {
            for p in ["q", "k", "v", "o"] {
                tensors.insert(
                    format!("layers.{i}.attn.{p}.bias"),
                    Tensor::zeros(cfg.d_model, DType::F32, dev)?,
                );
            }
        }
        let tokenizer = Unigram::from_file(&files[2])?;
        Self::new(cfg, tokenizer, max_len, VarBuilder::from_tensors(tensors, DType::F32, dev))
            .map_err(|e| match e {
                Error::Candle(c) => err(c.to_string()),
                other => other,
            })
    }

    fn new(cfg: T5Config, tokenizer: Unigram, max_len: usize, vb: VarBuilder) -> Result<Self> {
        let (d, eps) = (cfg.d_model, cfg.layer_norm_epsilon);
        let attn =
            AttentionConfig { dim: d, num_heads: cfg.num_heads, qk_norm: false, norm_eps: eps };
        let lin = |vb: &VarBuilder, name: &str, out: usize, inp: usize| -> Result<Linear> {
            Ok(Linear::new(vb.get((out, inp), &format!("{name}.weight"))?, None))
        };
        let layers = (0..cfg.num_layers)
            .map(|i| {
                let vb = vb.pp(format!("layers.{i}"));
                let ff = match cfg.feed_forward_proj.as_str() {
                    "relu" => FeedForward::Relu {
                        wi: lin(&vb, "ff.wi", cfg.d_ff, d)?,
                        wo: lin(&vb, "ff.wo", d, cfg.d_ff)?,
                    },
                    "gated-gelu" => FeedForward::GatedGelu {
                        wi0: lin(&vb, "ff.wi0", cfg.d_ff, d)?,
                        wi1: lin(&vb, "ff.wi1", cfg.d_ff, d)?,
                        wo: lin(&vb, "ff.wo", d, cfg.d_ff)?,
                    },
                    other => {
                        return Err(invalid(
                            "T5 config",
                            format!("feed_forward_proj {other:?} is not supported"),
                        ));
                    }
                };
                Ok(Layer {
                    attn_norm: RmsNorm::new(d, eps, vb.pp("attn_norm"))?,
                    attn: Attention::new(&attn, vb.pp("attn"))?,
                    ff_norm: RmsNorm::new(d, eps, vb.pp("ff_norm"))?,
                    ff,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            embed: vb.get((cfg.vocab_size, d), "embed")?,
            relative_bias: vb
                .get((cfg.relative_attention_num_buckets, cfg.num_heads), "relative_bias")?,
            final_norm: RmsNorm::new(d, eps, vb.pp("final_norm"))?,
            layers,
            tokenizer,
            max_len,
            cfg,
        })
    }

    pub fn config(&self) -> &T5Config {
        &self.cfg
    }

    pub fn tokenizer(&self) -> &Unigram {
        &self.tokenizer
    }

    /// Position bias [1, heads, L, L] shared by all layers.
    fn position_bias(&self, l: usize) -> Result<Tensor> {
        let (nb, md) =
            (self.cfg.relative_attention_num_buckets, self.cfg.relative_attention_max_distance);
        let buckets: Vec<u32> = (0..l * l)
            .map(|k| relative_bucket((k % l) as i64 - (k / l) as i64, nb, md) as u32)
            .collect();
        let idx = Tensor::from_vec(buckets, l * l, self.embed.device())?;
        let bias = self.relative_bias.index_select(&idx, 0)?.reshape((l, l, self.cfg.num_heads))?;
        Ok(bias.permute((2, 0, 1))?.unsqueeze(0)?)
    }

    /// Per-token outputs [B, L, d_model] and the mask [B, L] for prompts padded to the longest.
    pub fn encode(&self, prompts: &[&str]) -> Result<(Tensor, Tensor)> {
        let dev = self.embed.device();
        let ids: Vec<Vec<u32>> =
            prompts.iter().map(|p| self.tokenizer.encode(p, self.max_len)).collect();
        let (b, l) = (ids.len(), ids.iter().map(Vec::len).max().unwrap_or(0));
        if b == 0 {
            return Err(invalid("prompts", "no prompt to encode"));
        }
        let mut flat = vec![self.tokenizer.pad_id(); b * l];
        let mut mask = vec![0f32; b * l];
        for (i, seq) in ids.iter().enumerate() {
            flat[i * l..i * l + seq.len()].copy_from_slice(seq);
            mask[i * l..i * l + seq.len()].fill(1.0);
        }
        let mask = Tensor::from_vec(mask, (b, l), dev)?;
        let d = self.cfg.d_model;
        let mut x =
            self.embed.index_select(&Tensor::from_vec(flat, b * l, dev)?, 0)?.reshape((b, l, d))?;
        let bias =
            self.position_bias(l)?.broadcast_add(&additive_mask(&mask.reshape((b, 1, 1, l))?)?)?;
        for layer in &self.layers {
            x = (&x + layer.attn.forward(&layer.attn_norm.forward(&x)?, None, Some(&bias))?)?;
            x = (&x + layer.ff.forward(&layer.ff_norm.forward(&x)?)?)?;
        }
        Ok((self.final_norm.forward(&x)?.detach(), mask))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::softmax_last_dim;
    use crate::rng::randn;
    use rand::SeedableRng;
    use rand::rngs::SmallRng;

    #[test]
    fn relative_buckets_match_t5() {
        let b = |r| relative_bucket(r, 32, 128);
        let got: Vec<usize> =
            [0, -1, 1, -7, 7, -8, -16, 16, -200, 200].into_iter().map(b).collect();
        assert_eq!(got, vec![0, 1, 17, 7, 23, 8, 10, 26, 15, 31]);
    }

    fn tiny_dir(extra: Option<&str>) -> Result<(std::path::PathBuf, HashMap<String, Tensor>)> {
        let dir = std::env::temp_dir().join(format!(
            "t5-tiny-{}-{}",
            extra.unwrap_or("ok"),
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let cfg = r#"{"vocab_size": 14, "d_model": 8, "d_kv": 4, "d_ff": 12, "num_layers": 2, "num_heads": 2,
            "relative_attention_num_buckets": 8, "relative_attention_max_distance": 16,
            "layer_norm_epsilon": 1e-6, "feed_forward_proj": "relu", "model_type": "t5"}"#;
        std::fs::write(dir.join("config.json"), cfg).unwrap();
        std::fs::write(dir.join("tokenizer.json"), crate::encoders::unigram::tests::TOKENIZER)
            .unwrap();
        let dev = Device::Cpu;
        let mut rng = SmallRng::seed_from_u64(5);
        let mut w = HashMap::new();
        let mut put = |name: &str, shape: &[usize]| -> Result<()> {
            w.insert(name.to_string(), (randn(&mut rng, shape, &dev)? * 0.4)?);
            Ok(())
        };
        put("shared.weight", &[14, 8])?;
        put("encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight", &[8, 2])?;
        put("encoder.final_layer_norm.weight", &[8])?;
        put("decoder.block.0.layer.0.SelfAttention.q.weight", &[8, 8])?;
        put("lm_head.weight", &[14, 8])?;
        for i in 0..2 {
            for p in ["q", "k", "v", "o"] {
                put(&format!("encoder.block.{i}.layer.0.SelfAttention.{p}.weight"), &[8, 8])?;
            }
            put(&format!("encoder.block.{i}.layer.0.layer_norm.weight"), &[8])?;
            put(&format!("encoder.block.{i}.layer.1.DenseReluDense.wi.weight"), &[12, 8])?;
            put(&format!("encoder.block.{i}.layer.1.DenseReluDense.wo.weight"), &[8, 12])?;
            put(&format!("encoder.block.{i}.layer.1.layer_norm.weight"), &[8])?;
        }
        if let Some(name) = extra {
            put(name, &[8])?;
        }
        candle_core::safetensors::save(&w, dir.join("model.safetensors"))?;
        Ok((dir, w))
    }

    #[test]
    fn attention_is_unscaled_with_position_bias_and_padding_is_inert() -> Result<()> {
        let (dir, w) = tiny_dir(None)?;
        let t5 = T5Encoder::load(&dir, 32, &Device::Cpu)?;
        // Layer 0 attention against a direct T5 computation: softmax(q k^T + bias) v, no scaling.
        let x = randn(&mut SmallRng::seed_from_u64(9), (1, 3, 8), &Device::Cpu)?;
        let bias = t5.position_bias(3)?;
        let ours = t5.layers[0].attn.forward(&x, None, Some(&bias))?;
        let proj = |p: &str| -> Result<Tensor> {
            let wt = &w[&format!("encoder.block.0.layer.0.SelfAttention.{p}.weight")];
            Ok(x.squeeze(0)?.matmul(&wt.t()?)?.reshape((3, 2, 4))?.transpose(0, 1)?.contiguous()?)
        };
        let (q, k, v) = (proj("q")?, proj("k")?, proj("v")?);
        let p = softmax_last_dim(&q.matmul(&k.t()?)?.broadcast_add(&bias.squeeze(0)?)?)?;
        let heads = p.matmul(&v)?.transpose(0, 1)?.reshape((3, 8))?;
        let want = heads.matmul(&w["encoder.block.0.layer.0.SelfAttention.o.weight"].t()?)?;
        let diff = (ours.squeeze(0)? - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "T5 attention differs by {diff}");
        // Batched prompts of different lengths: padding does not change the real tokens.
        let (out, mask) = t5.encode(&["pick up the cup", "the"])?;
        assert_eq!(out.dims(), &[2, 5, 8]);
        assert_eq!(mask.to_vec2::<f32>()?[1], vec![1.0, 1.0, 0.0, 0.0, 0.0]);
        let (alone, _) = t5.encode(&["the"])?;
        let d = (out.narrow(0, 1, 1)?.narrow(1, 0, 2)? - alone)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(d < 1e-5, "padding changed real tokens by {d}");
        std::fs::remove_dir_all(dir).unwrap();
        Ok(())
    }

    #[test]
    fn bad_files_are_refused() -> Result<()> {
        let (dir, _) = tiny_dir(Some("encoder.block.0.layer.2.weight"))?;
        let m = T5Encoder::load(&dir, 32, &Device::Cpu).err().expect("unknown tensor").to_string();
        assert!(
            m.contains("encoder.block.0.layer.2.weight") && m.contains("model.safetensors"),
            "{m}"
        );
        std::fs::remove_file(dir.join("tokenizer.json")).unwrap();
        let m =
            T5Encoder::load(&dir, 32, &Device::Cpu).err().expect("missing tokenizer").to_string();
        assert!(m.contains("tokenizer.json") && m.contains("t5-small"), "{m}");
        std::fs::remove_dir_all(dir).unwrap();
        Ok(())
    }
}
