//! DINOv2 ViT (Oquab et al. 2023), frozen, returning the full patch-token sequence (no pooling).
//! Loads `facebook/dinov2-small` safetensors in the Hugging Face layout or the torch-hub layout
//! (fused `qkv`), built on the crate's shared blocks.
//!
//! Position embeddings are resized with bicubic interpolation as both reference implementations
//! do: `interpolate(scale_factor = (h + 0.1) / M, mode = "bicubic", align_corners = False)` on the
//! M x M grid, height along rows (`interpolate_offset` = 0.1; 0 gives `size = (h, w)`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, invalid};
use crate::nn::interpolate::bicubic_resize;
use crate::nn::{Attention, AttentionConfig, LayerNorm, Mlp};

/// The subset of the Hugging Face `Dinov2Config` the encoder needs (same field names, so a
/// model's `config.json` deserialises directly).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Dinov2Config {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub mlp_ratio: usize,
    pub patch_size: usize,
    /// Training resolution: the position grid is (image_size / patch_size)².
    pub image_size: usize,
    pub layer_norm_eps: f64,
    #[serde(default = "default_offset")]
    pub interpolate_offset: f64,
}

fn default_offset() -> f64 {
    0.1
}

impl Dinov2Config {
    /// facebook/dinov2-small.
    pub fn small() -> Self {
        Self {
            hidden_size: 384,
            num_hidden_layers: 12,
            num_attention_heads: 6,
            mlp_ratio: 4,
            patch_size: 14,
            image_size: 518,
            layer_norm_eps: 1e-6,
            interpolate_offset: 0.1,
        }
    }

    fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }
}

/// Bumped whenever this code gives other tokens for the same weights and images (see
/// `efficientnet::OUTPUT_REVISION`).
pub const OUTPUT_REVISION: u32 = 1;
const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Tensor,
}

pub struct Dinov2 {
    cfg: Dinov2Config,
    cls_token: Tensor,
    pos_embed: Tensor,
    patch_weight: Tensor,
    patch_bias: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
}

/// Maps a checkpoint tensor name (HF or torch-hub) to this module's names; `None` for tensors
/// that inference does not use. A fused torch-hub `qkv` maps to "qkv" and is split by the caller.
fn internal_name(name: &str) -> std::result::Result<Option<String>, String> {
    let fixed = match name {
        "embeddings.mask_token" | "mask_token" => return Ok(None),
        "embeddings.cls_token" | "cls_token" => "cls_token",
        "embeddings.position_embeddings" | "pos_embed" => "pos_embed",
        "embeddings.patch_embeddings.projection.weight" | "patch_embed.proj.weight" => {
            "patch_embed.weight"
        }
        "embeddings.patch_embeddings.projection.bias" | "patch_embed.proj.bias" => {
            "patch_embed.bias"
        }
        "layernorm.weight" | "norm.weight" => "norm.weight",
        "layernorm.bias" | "norm.bias" => "norm.bias",
        _ => "",
    };
    if !fixed.is_empty() {
        return Ok(Some(fixed.to_string()));
    }
    let rest = name
        .strip_prefix("encoder.layer.")
        .or_else(|| name.strip_prefix("blocks."))
        .ok_or_else(|| name.to_string())?;
    let (layer, tail) = rest.split_once('.').ok_or_else(|| name.to_string())?;
    let tail = match tail {
        "attention.attention.query.weight" => "attn.q.weight",
        "attention.attention.query.bias" => "attn.q.bias",
        "attention.attention.key.weight" => "attn.k.weight",
        "attention.attention.key.bias" => "attn.k.bias",
        "attention.attention.value.weight" => "attn.v.weight",
        "attention.attention.value.bias" => "attn.v.bias",
        "attention.output.dense.weight" | "attn.proj.weight" => "attn.o.weight",
        "attention.output.dense.bias" | "attn.proj.bias" => "attn.o.bias",
        "attn.qkv.weight" => "attn.qkv.weight",
        "attn.qkv.bias" => "attn.qkv.bias",
        "layer_scale1.lambda1" | "ls1.gamma" => "ls1",
        "layer_scale2.lambda1" | "ls2.gamma" => "ls2",
        t @ ("norm1.weight" | "norm1.bias" | "norm2.weight" | "norm2.bias" | "mlp.fc1.weight"
        | "mlp.fc1.bias" | "mlp.fc2.weight" | "mlp.fc2.bias") => t,
        _ => return Err(name.to_string()),
    };
    Ok(Some(format!("blocks.{layer}.{tail}")))
}

/// Where the weights are looked for when no path is given.
pub fn default_weights_path() -> PathBuf {
    let hub = std::env::var_os("HF_HOME")
        .map(|h| PathBuf::from(h).join("hub"))
        .or_else(|| {
            std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/huggingface/hub"))
        })
        .unwrap_or_else(|| PathBuf::from(".cache/huggingface/hub"));
    hub.join("models--facebook--dinov2-small/snapshots")
}

/// Resolves `path` (a safetensors file, a directory holding `model.safetensors`, or `None` for
/// the Hugging Face cache) to a weights file, or says where to put one.
pub fn resolve_weights(path: Option<&Path>) -> Result<PathBuf> {
    let candidates: Vec<PathBuf> = match path {
        Some(p) if p.is_dir() => vec![p.join("model.safetensors")],
        Some(p) => vec![p.to_path_buf()],
        None => std::fs::read_dir(default_weights_path())
            .map(|it| {
                it.filter_map(|e| e.ok()).map(|e| e.path().join("model.safetensors")).collect()
            })
            .unwrap_or_default(),
    };
    candidates.into_iter().find(|p| p.is_file()).ok_or_else(|| Error::Checkpoint {
        file: path.map_or_else(default_weights_path, Path::to_path_buf),
        message: format!(
            "DINOv2-S weights not found: put facebook/dinov2-small's model.safetensors (HF or torch-hub layout) there, \
             or in the Hugging Face cache under {}/<revision>/",
            default_weights_path().display()
        ),
    })
}

impl Dinov2 {
    /// Loads the frozen encoder from a safetensors file; every tensor must be known and present.
    pub fn load(file: &Path, cfg: Dinov2Config, dev: &Device) -> Result<Self> {
        let err = |message: String| Error::Checkpoint { file: file.to_path_buf(), message };
        let raw = candle_core::safetensors::load(file, dev)?;
        let d = cfg.hidden_size;
        let mut tensors = HashMap::new();
        for (name, t) in raw {
            let Some(internal) = internal_name(&name)
                .map_err(|n| err(format!("tensor {n:?} is not part of DINOv2")))?
            else {
                continue;
            };
            if let Some(rest) = internal.strip_prefix("blocks.") {
                let layer = rest.split('.').next().and_then(|i| i.parse::<usize>().ok());
                if layer.is_none_or(|i| i >= cfg.num_hidden_layers) {
                    return Err(err(format!(
                        "tensor {name:?} is beyond the {} configured layers",
                        cfg.num_hidden_layers
                    )));
                }
            }
            let t = t.to_dtype(DType::F32)?;
            if let Some(prefix) =
                internal.strip_suffix("qkv.weight").or_else(|| internal.strip_suffix("qkv.bias"))
            {
                let kind = if internal.ends_with("weight") { "weight" } else { "bias" };
                if t.dim(0)? != 3 * d {
                    return Err(err(format!(
                        "tensor {name:?} has {} rows, expected {}",
                        t.dim(0)?,
                        3 * d
                    )));
                }
                for (i, part) in ["q", "k", "v"].iter().enumerate() {
                    tensors.insert(
                        format!("{prefix}{part}.{kind}"),
                        t.narrow(0, i * d, d)?.contiguous()?,
                    );
                }
            } else {
                tensors.insert(internal, t);
            }
        }
        Self::new(cfg, VarBuilder::from_tensors(tensors, DType::F32, dev)).map_err(|e| match e {
            Error::Candle(c) => err(c.to_string()),
            other => other,
        })
    }

    fn new(cfg: Dinov2Config, vb: VarBuilder) -> Result<Self> {
        let (d, p, m) = (cfg.hidden_size, cfg.patch_size, cfg.grid());
        let attn = AttentionConfig {
            dim: d,
            num_heads: cfg.num_attention_heads,
            qk_norm: false,
            norm_eps: cfg.layer_norm_eps,
        };
        let blocks = (0..cfg.num_hidden_layers)
            .map(|i| {
                let vb = vb.pp(format!("blocks.{i}"));
                Ok(Block {
                    norm1: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("norm1"))?,
                    attn: Attention::new(&attn, vb.pp("attn"))?,
                    ls1: vb.get(d, "ls1")?,
                    norm2: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("norm2"))?,
                    mlp: Mlp::new(d, cfg.mlp_ratio * d, d, vb.pp("mlp"))?,
                    ls2: vb.get(d, "ls2")?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            cls_token: vb.get((1, 1, d), "cls_token")?,
            pos_embed: vb.get((1, 1 + m * m, d), "pos_embed")?,
            patch_weight: vb.get((d, 3, p, p), "patch_embed.weight")?.reshape((d, 3 * p * p))?,
            patch_bias: vb.get(d, "patch_embed.bias")?,
            blocks,
            norm: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("norm"))?,
            cfg,
        })
    }

    pub fn config(&self) -> &Dinov2Config {
        &self.cfg
    }

    /// Patch position embeddings for an hp x wp grid: [hp * wp, D].
    fn patch_positions(&self, hp: usize, wp: usize) -> Result<Tensor> {
        let (m, d) = (self.cfg.grid(), self.cfg.hidden_size);
        let grid = self.pos_embed.narrow(1, 1, m * m)?.reshape((m, m, d))?;
        if hp == m && wp == m {
            return Ok(grid.reshape((m * m, d))?);
        }
        let off = self.cfg.interpolate_offset;
        let chw = grid.permute((2, 0, 1))?;
        let resized = bicubic_resize(
            &chw,
            hp,
            wp,
            m as f64 / (hp as f64 + off),
            m as f64 / (wp as f64 + off),
        )?;
        Ok(resized.permute((1, 2, 0))?.reshape((hp * wp, d))?)
    }

    /// `pixels` [N, 3, H, W] with values in [0, 1] (ImageNet normalisation is applied here) ->
    /// patch tokens [N, (H / p)(W / p), D] after the final LayerNorm; trailing pixels that do not
    /// fill a patch are dropped, as the strided convolution does.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = pixels.dims4()?;
        let (p, d) = (self.cfg.patch_size, self.cfg.hidden_size);
        let (hp, wp) = (h / p, w / p);
        if c != 3 || hp == 0 || wp == 0 {
            return Err(invalid(
                "DINOv2 input",
                format!("[{n}, {c}, {h}, {w}] is not RGB of at least one {p}-pixel patch"),
            ));
        }
        let dev = pixels.device();
        let mean = Tensor::new(&IMAGENET_MEAN, dev)?.reshape((1, 3, 1, 1))?;
        let std = Tensor::new(&IMAGENET_STD, dev)?.reshape((1, 3, 1, 1))?;
        let x = pixels
            .narrow(2, 0, hp * p)?
            .narrow(3, 0, wp * p)?
            .broadcast_sub(&mean)?
            .broadcast_div(&std)?;
        let patches = x
            .reshape((n, c, hp, p, wp, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((n * hp * wp, c * p * p))?;
        let tokens = patches
            .matmul(&self.patch_weight.t()?)?
            .broadcast_add(&self.patch_bias)?
            .reshape((n, hp * wp, d))?;
        let cls = self
            .cls_token
            .broadcast_add(&self.pos_embed.narrow(1, 0, 1)?)?
            .broadcast_as((n, 1, d))?;
        let tokens = tokens.broadcast_add(&self.patch_positions(hp, wp)?.unsqueeze(0)?)?;
        let mut x = Tensor::cat(&[cls.contiguous()?, tokens], 1)?;
        for b in &self.blocks {
            x = (&x + b.attn.forward(&b.norm1.forward(&x)?, None, None)?.broadcast_mul(&b.ls1)?)?;
            x = (&x + b.mlp.forward(&b.norm2.forward(&x)?)?.broadcast_mul(&b.ls2)?)?;
        }
        Ok(self.norm.forward(&x)?.narrow(1, 1, hp * wp)?.detach())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::randn;
    use rand::SeedableRng;
    use rand::rngs::SmallRng;

    fn tiny() -> Dinov2Config {
        Dinov2Config {
            hidden_size: 8,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            mlp_ratio: 2,
            patch_size: 2,
            image_size: 8,
            layer_norm_eps: 1e-6,
            interpolate_offset: 0.1,
        }
    }

    /// Random weights in the Hugging Face layout.
    fn hf_weights(cfg: &Dinov2Config) -> Result<HashMap<String, Tensor>> {
        let dev = Device::Cpu;
        let mut rng = SmallRng::seed_from_u64(11);
        let (d, p, m, h) =
            (cfg.hidden_size, cfg.patch_size, cfg.grid(), cfg.mlp_ratio * cfg.hidden_size);
        let mut w = HashMap::new();
        let mut put = |name: String, shape: &[usize]| -> Result<()> {
            w.insert(name, (randn(&mut rng, shape, &dev)? * 0.3)?);
            Ok(())
        };
        put("embeddings.cls_token".into(), &[1, 1, d])?;
        put("embeddings.mask_token".into(), &[1, d])?;
        put("embeddings.position_embeddings".into(), &[1, 1 + m * m, d])?;
        put("embeddings.patch_embeddings.projection.weight".into(), &[d, 3, p, p])?;
        put("embeddings.patch_embeddings.projection.bias".into(), &[d])?;
        for i in 0..cfg.num_hidden_layers {
            let l = format!("encoder.layer.{i}");
            for n in ["norm1", "norm2"] {
                put(format!("{l}.{n}.weight"), &[d])?;
                put(format!("{l}.{n}.bias"), &[d])?;
            }
            for n in [
                "attention.attention.query",
                "attention.attention.key",
                "attention.attention.value",
                "attention.output.dense",
            ] {
                put(format!("{l}.{n}.weight"), &[d, d])?;
                put(format!("{l}.{n}.bias"), &[d])?;
            }
            put(format!("{l}.layer_scale1.lambda1"), &[d])?;
            put(format!("{l}.layer_scale2.lambda1"), &[d])?;
            put(format!("{l}.mlp.fc1.weight"), &[h, d])?;
            put(format!("{l}.mlp.fc1.bias"), &[h])?;
            put(format!("{l}.mlp.fc2.weight"), &[d, h])?;
            put(format!("{l}.mlp.fc2.bias"), &[d])?;
        }
        put("layernorm.weight".into(), &[d])?;
        put("layernorm.bias".into(), &[d])?;
        Ok(w)
    }

    /// The same weights renamed to the torch-hub layout, with q, k, v fused into `qkv`.
    fn hub_weights(hf: &HashMap<String, Tensor>, layers: usize) -> Result<HashMap<String, Tensor>> {
        let mut w = HashMap::new();
        for (k, v) in hf {
            let name = k
                .replace("embeddings.cls_token", "cls_token")
                .replace("embeddings.mask_token", "mask_token")
                .replace("embeddings.position_embeddings", "pos_embed")
                .replace("embeddings.patch_embeddings.projection", "patch_embed.proj")
                .replace("encoder.layer.", "blocks.")
                .replace("attention.output.dense", "attn.proj")
                .replace("layer_scale1.lambda1", "ls1.gamma")
                .replace("layer_scale2.lambda1", "ls2.gamma")
                .replace("layernorm", "norm");
            if !name.contains("attention.attention") {
                w.insert(name, v.clone());
            }
        }
        for i in 0..layers {
            for kind in ["weight", "bias"] {
                let part = |n: &str| {
                    hf[&format!("encoder.layer.{i}.attention.attention.{n}.{kind}")].clone()
                };
                w.insert(
                    format!("blocks.{i}.attn.qkv.{kind}"),
                    Tensor::cat(&[part("query"), part("key"), part("value")], 0)?,
                );
            }
        }
        Ok(w)
    }

    fn write(name: &str, w: &HashMap<String, Tensor>) -> PathBuf {
        let path =
            std::env::temp_dir().join(format!("dinov2-{name}-{}.safetensors", std::process::id()));
        candle_core::safetensors::save(w, &path).unwrap();
        path
    }

    #[test]
    fn hf_and_torch_hub_layouts_agree_at_any_batch_and_shape() -> Result<()> {
        let (cfg, dev) = (tiny(), Device::Cpu);
        let hf = hf_weights(&cfg)?;
        let (a, b) = (write("hf", &hf), write("hub", &hub_weights(&hf, 2)?));
        let (m_hf, m_hub) = (Dinov2::load(&a, cfg, &dev)?, Dinov2::load(&b, cfg, &dev)?);
        let px = randn(&mut SmallRng::seed_from_u64(1), (3, 3, 8, 13), &dev)?.affine(0.2, 0.5)?;
        let out = m_hf.forward(&px)?;
        assert_eq!(out.dims(), &[3, 4 * 6, 8], "full patch sequence, odd pixel column dropped");
        let diff = |x: &Tensor, y: &Tensor| {
            (x - y).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
        };
        assert!(diff(&out, &m_hub.forward(&px)?) < 1e-6);
        // Batch elements are independent.
        let single = m_hf.forward(&px.narrow(0, 1, 1)?)?;
        assert!(diff(&single, &out.narrow(0, 1, 1)?) < 1e-5);
        // Native resolution uses the stored grid unchanged.
        let native = m_hf.patch_positions(4, 4)?;
        let stored = hf["embeddings.position_embeddings"].narrow(1, 1, 16)?.squeeze(0)?;
        assert_eq!(diff(&native, &stored), 0.0);
        let _ = (std::fs::remove_file(a), std::fs::remove_file(b));
        Ok(())
    }

    #[test]
    fn reads_the_hugging_face_config() {
        let json = r#"{"architectures": ["Dinov2Model"], "hidden_size": 384, "num_hidden_layers": 12,
            "num_attention_heads": 6, "mlp_ratio": 4, "patch_size": 14, "image_size": 518,
            "layer_norm_eps": 1e-06, "layerscale_value": 1.0, "model_type": "dinov2"}"#;
        assert_eq!(serde_json::from_str::<Dinov2Config>(json).unwrap(), Dinov2Config::small());
    }

    #[test]
    fn position_interpolation_keeps_height_along_rows() -> Result<()> {
        let (cfg, dev) = (tiny(), Device::Cpu);
        let mut hf = hf_weights(&cfg)?;
        // Grid value = row index in every channel: resizing to 2 x 6 must stay constant along rows.
        let rows: Vec<f32> = (0..1 + 16)
            .flat_map(|k| vec![if k == 0 { 0.0 } else { ((k - 1) / 4) as f32 }; 8])
            .collect();
        hf.insert(
            "embeddings.position_embeddings".into(),
            Tensor::from_vec(rows, (1, 17, 8), &dev)?,
        );
        let path = write("rows", &hf);
        let pos = Dinov2::load(&path, cfg, &dev)?
            .patch_positions(2, 6)?
            .reshape((2, 6, 8))?
            .to_vec3::<f32>()?;
        for r in &pos {
            assert!(
                r.iter().all(|c| (c[0] - r[0][0]).abs() < 1e-5),
                "row varies across columns: {r:?}"
            );
        }
        assert!(pos[1][0][0] > pos[0][0][0] + 1.0, "rows must follow height");
        let _ = std::fs::remove_file(path);
        Ok(())
    }

    #[test]
    fn bad_checkpoints_are_refused_with_the_file_and_tensor() -> Result<()> {
        let (cfg, dev) = (tiny(), Device::Cpu);
        let msg = |r: Result<Dinov2>| r.err().expect("load must fail").to_string();
        let mut hf = hf_weights(&cfg)?;
        hf.remove("encoder.layer.1.layer_scale2.lambda1");
        let path = write("missing", &hf);
        let m = msg(Dinov2::load(&path, cfg, &dev));
        assert!(m.contains("dinov2-missing") && m.contains("blocks.1.ls2"), "{m}");
        let mut hf = hf_weights(&cfg)?;
        hf.insert("encoder.layer.2.norm1.weight".into(), Tensor::zeros(8, DType::F32, &dev)?);
        hf.insert("head.weight".into(), Tensor::zeros(8, DType::F32, &dev)?);
        let path2 = write("extra", &hf);
        let m = msg(Dinov2::load(&path2, cfg, &dev));
        assert!(m.contains("head.weight") || m.contains("encoder.layer.2"), "{m}");
        let nowhere = std::env::temp_dir().join("no-such-dinov2.safetensors");
        let m = resolve_weights(Some(&nowhere)).unwrap_err().to_string();
        assert!(m.contains("no-such-dinov2") && m.contains("put facebook/dinov2-small"), "{m}");
        let _ = (std::fs::remove_file(path), std::fs::remove_file(path2));
        Ok(())
    }
}
