//! The interface every policy implements, the tensors it consumes, and checkpoints
//! (`config.json` + `model.safetensors` in one directory).

use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand::rngs::SmallRng;
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::{Error, Result};

/// One camera's input over the observation window.
#[derive(Debug, Clone)]
pub enum Camera {
    /// RGB frames [B, h, 3, H, W] with values in [0, 1].
    Pixels(Tensor),
    /// Tokens of a frozen image encoder, precomputed: [B, h, N, D].
    Tokens(Tensor),
}

impl Camera {
    /// Frozen-encoder tokens pooled to `k` per frame, [B, h, k, D], so that every policy of a
    /// controlled comparison gets the same token budget: the N tokens as they are when k = N,
    /// else the means over the k square tiles of their square patch grid (row-major, as the
    /// tokens), which needs N and k perfect squares with sqrt(k) dividing sqrt(N): 16 tokens
    /// pool into 4 tiles of 2x2 or 1 of 4x4.
    pub fn pooled_tokens(&self, k: usize) -> Result<Tensor> {
        let Camera::Tokens(t) = self else {
            return Err(crate::error::invalid(
                "camera",
                "must be frozen-encoder tokens for this model, got pixels",
            ));
        };
        let (b, h, n, d) = t.dims4()?;
        if k == n {
            return Ok(t.clone());
        }
        let (side, tiles) = (exact_sqrt(n), exact_sqrt(k));
        let (Some(side), Some(tiles)) = (side, tiles.filter(|&s| s > 0)) else {
            return Err(crate::error::invalid(
                "tokens per camera",
                format!(
                    "must be N = {n} or, with N a square grid, a square number of tiles, got {k}"
                ),
            ));
        };
        if !side.is_multiple_of(tiles) {
            return Err(crate::error::invalid(
                "tokens per camera",
                format!("must tile the {side}x{side} token grid into equal squares, got {k}"),
            ));
        }
        let tile = side / tiles;
        // [B, h, tile rows, rows in a tile, tile columns, columns in a tile, D]
        let grid = t.reshape(vec![b, h, tiles, tile, tiles, tile, d])?;
        Ok(grid.mean(5)?.mean(3)?.reshape((b, h, k, d))?)
    }
}

/// The integer square root of `n`, if `n` is a perfect square.
fn exact_sqrt(n: usize) -> Option<usize> {
    let r = (n as f64).sqrt().round() as usize;
    (r * r == n).then_some(r)
}

/// The h-step observation window o_t.
#[derive(Debug, Clone)]
pub struct ObsWindow {
    /// One entry per camera; the count may differ between embodiments.
    pub cameras: Vec<Camera>,
    /// Standardized proprioception [B, h, P] (see `standardizer`).
    pub proprio: Tensor,
    /// Active proprio slots (1 active, 0 inactive): [P] for one embodiment, [B, P] for a batch
    /// that mixes embodiments.
    pub proprio_mask: Tensor,
    /// Which embodiment the window comes from, for a model with layers per embodiment (Tenma's
    /// `embodiment_projectors`); the others ignore it.
    pub embodiment: Option<usize>,
}

/// The language instruction.
#[derive(Debug, Clone)]
pub enum Prompt {
    /// Token ids [B, L] (u32) for the learned-embedding path, with a [B, L] mask (1 = real token).
    Tokens { ids: Tensor, mask: Tensor },
    /// Precomputed frozen-encoder embeddings [B, L, D] with a [B, L] mask.
    Embeddings { embeddings: Tensor, mask: Tensor },
}

impl Prompt {
    pub fn mask(&self) -> &Tensor {
        match self {
            Prompt::Tokens { mask, .. } | Prompt::Embeddings { mask, .. } => mask,
        }
    }
}

/// A training batch.
#[derive(Debug, Clone)]
pub struct Batch {
    pub obs: ObsWindow,
    pub prompt: Prompt,
    /// Standardized action chunk [B, n, A].
    pub action: Tensor,
    /// [B, n]: 1 for real steps, 0 for padding past the episode end.
    pub action_pad: Tensor,
    /// Active action slots, [A] or [B, A]; `None` trains on every dimension.
    pub action_mask: Option<Tensor>,
    /// The actions of the window's earlier observation frames, for a policy that trains every
    /// observation step on the chunk starting there (Octo; the others ignore it). `None` where
    /// the window has one step or the caller has no history: such a policy then trains the
    /// last step alone.
    pub action_history: Option<ActionHistory>,
}

/// The standardized actions at frames t-h+1..t-1 of a window whose chunk starts at t.
#[derive(Debug, Clone)]
pub struct ActionHistory {
    /// [B, h-1, A], oldest first; a frame before the episode start repeats frame 0's action.
    pub action: Tensor,
    /// [B, h-1]: 1 for frames in the episode, 0 before its start (where the observation at
    /// that step is padding too).
    pub pad: Tensor,
}

/// Every policy: a diffusion loss for training and an action chunk for acting.
pub trait Policy {
    /// Name written into checkpoints, e.g. "tenma".
    fn kind(&self) -> &'static str;
    /// The resolved configuration as JSON.
    fn config_json(&self) -> serde_json::Value;
    /// All trainable variables.
    fn varmap(&self) -> &VarMap;
    /// Scalar training loss on a batch. Its timesteps, noise and any dropout are drawn from
    /// `rng`, not from the policy's own generator: the loss is a function of the weights, the
    /// batch and `rng`, so the shards of a data-parallel step stay reproducible.
    fn loss(&self, batch: &Batch, rng: &mut SmallRng) -> Result<Tensor>;
    /// A standardized action chunk [B, n, A] for the observation window and prompt.
    fn act(&self, obs: &ObsWindow, prompt: &Prompt) -> Result<Tensor>;
    /// Restarts the policy's noise generator, so that the `act` calls that follow are
    /// reproducible (an eval episode's chunks depend on its seed, not on what ran before).
    fn reseed(&self, seed: u64);

    fn num_params(&self) -> usize {
        self.varmap().all_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// Writes `dir/config.json` and `dir/model.safetensors`.
    fn save(&self, dir: &Path) -> Result<()> {
        save_checkpoint(dir, self.kind(), &self.config_json(), self.varmap())
    }
}

/// Policies that can be built from their configuration, hence loaded from a checkpoint.
pub trait LoadablePolicy: Policy + Sized {
    type Config: Serialize + DeserializeOwned + PartialEq + std::fmt::Debug;
    const KIND: &'static str;

    fn new(cfg: Self::Config, dev: &Device) -> Result<Self>;
    fn config(&self) -> &Self::Config;

    /// Rebuilds the policy from `dir`; every variable must be present in the checkpoint with
    /// the shape the configuration implies, and the checkpoint may hold nothing else.
    fn load(dir: &Path, dev: &Device) -> Result<Self> {
        let cfg = read_config::<Self::Config>(dir, Self::KIND)?;
        let policy = Self::new(cfg, dev)?;
        load_weights(&dir.join(WEIGHTS_FILE), policy.varmap())?;
        Ok(policy)
    }

    /// As [`Self::load`], but also refuses a checkpoint whose configuration differs from
    /// `expected` (e.g. the profile the caller resolved).
    fn load_expecting(dir: &Path, dev: &Device, expected: &Self::Config) -> Result<Self> {
        let cfg = read_config::<Self::Config>(dir, Self::KIND)?;
        if &cfg != expected {
            return Err(Error::Checkpoint {
                file: dir.join(CONFIG_FILE),
                message: format!(
                    "configuration differs from the expected one:\n  file:     {cfg:?}\n  expected: {expected:?}"
                ),
            });
        }
        let policy = Self::new(cfg, dev)?;
        load_weights(&dir.join(WEIGHTS_FILE), policy.varmap())?;
        Ok(policy)
    }
}

/// The `Policy` methods every model answers alike from its fields `cfg` (its configuration),
/// `varmap` and `rng` (the generator of its sampling noise), written inside its `impl Policy`
/// next to its own `loss` and `act`.
macro_rules! policy_plumbing {
    () => {
        fn kind(&self) -> &'static str {
            <Self as $crate::policy::LoadablePolicy>::KIND
        }

        fn config_json(&self) -> serde_json::Value {
            serde_json::to_value(self.cfg).expect("a policy configuration serialises")
        }

        fn varmap(&self) -> &candle_nn::VarMap {
            &self.varmap
        }

        fn reseed(&self, seed: u64) {
            *self.rng.lock().expect("rng poisoned") = rand::SeedableRng::seed_from_u64(seed);
        }
    };
}

/// `LoadablePolicy` for a model that its `build(cfg, dev)` makes and that keeps its
/// configuration in its field `cfg`, written under the name `kind` into checkpoints.
macro_rules! loadable_policy {
    ($model:ty, $config:ty, $kind:literal) => {
        impl $crate::policy::LoadablePolicy for $model {
            type Config = $config;
            const KIND: &'static str = $kind;

            fn new(cfg: $config, dev: &candle_core::Device) -> $crate::Result<Self> {
                Self::build(cfg, dev)
            }

            fn config(&self) -> &$config {
                &self.cfg
            }
        }
    };
}

pub(crate) use {loadable_policy, policy_plumbing};

/// A policy's own generator of sampling noise, seeded apart from its initial weights (`seed`).
pub(crate) fn sampling_rng(seed: u64) -> Mutex<SmallRng> {
    Mutex::new(SmallRng::seed_from_u64(seed.wrapping_add(1)))
}

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";

fn save_checkpoint(
    dir: &Path,
    kind: &str,
    config: &serde_json::Value,
    varmap: &VarMap,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Io { path: dir.to_path_buf(), source })?;
    let doc = serde_json::json!({ "policy": kind, "config": config });
    let path = dir.join(CONFIG_FILE);
    let text = serde_json::to_string_pretty(&doc)
        .map_err(|source| Error::Json { path: path.clone(), source })?;
    std::fs::write(&path, text).map_err(|source| Error::Io { path, source })?;
    varmap.save(dir.join(WEIGHTS_FILE))?;
    Ok(())
}

fn read_config<C: DeserializeOwned>(dir: &Path, kind: &str) -> Result<C> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path)
        .map_err(|source| Error::Io { path: path.clone(), source })?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).map_err(|source| Error::Json { path: path.clone(), source })?;
    let found = doc.get("policy").and_then(|p| p.as_str()).unwrap_or("<none>");
    if found != kind {
        return Err(Error::Checkpoint {
            file: path,
            message: format!("holds policy {found:?}, not {kind:?}"),
        });
    }
    let cfg = doc.get("config").cloned().unwrap_or(serde_json::Value::Null);
    serde_json::from_value(cfg).map_err(|source| Error::Json { path, source })
}

/// Copies every tensor of `file` into the variable of the same name, refusing missing,
/// surplus and mis-shaped tensors.
pub fn load_weights(file: &Path, varmap: &VarMap) -> Result<()> {
    if !file.exists() {
        return Err(Error::Checkpoint {
            file: file.to_path_buf(),
            message: "weights file not found".into(),
        });
    }
    let vars = varmap.data().lock().expect("varmap poisoned");
    let dev = vars.values().next().map(|v| v.device().clone()).unwrap_or(Device::Cpu);
    let tensors: HashMap<String, Tensor> = candle_core::safetensors::load(file, &dev)?;
    let err = |message: String| Error::Checkpoint { file: file.to_path_buf(), message };
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for name in names {
        let var = &vars[name];
        let t = tensors.get(name).ok_or_else(|| err(format!("tensor {name:?} is missing")))?;
        if t.dims() != var.dims() {
            return Err(err(format!(
                "tensor {name:?} has shape {:?}, the model expects {:?}",
                t.dims(),
                var.dims()
            )));
        }
        var.set(&t.to_dtype(var.dtype())?)?;
    }
    if let Some(extra) = tensors.keys().filter(|k| !vars.contains_key(*k)).min() {
        return Err(err(format!("tensor {extra:?} is not part of the model")));
    }
    Ok(())
}

/// An all-ones action padding mask [B, n].
pub fn full_action_pad(batch: usize, horizon: usize, dev: &Device) -> Result<Tensor> {
    Ok(Tensor::ones((batch, horizon), DType::F32, dev)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooled_tokens_average_square_tiles_of_the_grid() -> Result<()> {
        let dev = Device::Cpu;
        // A 4x4 grid whose token at (row, col) holds 10 row + col in channel 0 and 1 in channel 1.
        let values: Vec<f32> = (0..16).flat_map(|i| [(10 * (i / 4) + i % 4) as f32, 1.0]).collect();
        let cam = Camera::Tokens(Tensor::from_vec(values, (1, 1, 16, 2), &dev)?);
        let pooled = cam.pooled_tokens(4)?.squeeze(0)?.squeeze(0)?.to_vec2::<f32>()?;
        // Tiles in row-major order: rows 0-1 x cols 0-1 has mean 5.5, cols 2-3 7.5, then 25.5, 27.5.
        assert_eq!(pooled, vec![vec![5.5, 1.0], vec![7.5, 1.0], vec![25.5, 1.0], vec![27.5, 1.0]]);
        let all = cam.pooled_tokens(1)?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(all, vec![16.5, 1.0]);
        let Camera::Tokens(t) = &cam else { unreachable!() };
        let same = cam.pooled_tokens(16)?;
        assert_eq!(same.dims(), t.dims());
        assert_eq!(same.flatten_all()?.to_vec1::<f32>()?, t.flatten_all()?.to_vec1::<f32>()?);
        for (k, what) in [(2, "square number of tiles"), (9, "equal squares"), (0, "square number")]
        {
            let msg = cam.pooled_tokens(k).unwrap_err().to_string();
            assert!(msg.contains(what) && msg.contains(&format!("got {k}")), "{k}: {msg}");
        }
        // 6 tokens are no square grid: only k = 6 is accepted.
        let six = Camera::Tokens(Tensor::zeros((1, 1, 6, 2), DType::F32, &dev)?);
        assert_eq!(six.pooled_tokens(6)?.dims(), &[1, 1, 6, 2]);
        assert!(six.pooled_tokens(1).is_err());
        let px = Camera::Pixels(Tensor::zeros((1, 1, 3, 2, 2), DType::F32, &dev)?);
        assert!(px.pooled_tokens(1).unwrap_err().to_string().contains("got pixels"));
        Ok(())
    }
}
