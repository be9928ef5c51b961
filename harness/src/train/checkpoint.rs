//! Training checkpoints: `OUT/checkpoints/step_<k>/` and `OUT/final/`, each a directory written
//! under a temporary name and renamed into place, so a killed run leaves only whole ones.
//!
//! A checkpoint holds what evaluation loads (`config.json` + `model.safetensors` with the EMA
//! weights, `standardizer.json`, `language.json`) and what resuming needs on top
//! (`live.safetensors`, the raw weights; `optimizer.safetensors`, AdamW's moments;
//! `train_state.json`; the log so far), so a resumed run continues as if never stopped.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use policies::optim::Weights;
use policies::policy::{Policy, WEIGHTS_FILE, load_weights};
use policies::standardizer::Standardizer;
use serde::{Deserialize, Serialize};

use super::language::PromptEncoder;
use crate::features::EncoderSpec;

pub const STATE_FILE: &str = "train_state.json";
pub const STATS_FILE: &str = "standardizer.json";
pub const LIVE_WEIGHTS: &str = "live.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const LOG_FILE: &str = "train_log.csv";
const LOG_HEADER: &str = "step,loss,grad_norm,lr,samples_per_s";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainState {
    /// Optimizer steps done.
    pub step: usize,
    /// Hash of everything that shapes the run except its length (see `trainer::config_hash`).
    pub config_hash: String,
    pub policy: String,
    pub profile: String,
    /// Steps at which this run was resumed (each with a fresh optimizer).
    pub resumed_at: Vec<usize>,
    /// The code revision of the run's latest start (`provenance::Revision`); absent in
    /// checkpoints written before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub revision: Option<String>,
}

/// One optimizer step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogRow {
    pub step: usize,
    pub loss: f32,
    pub grad_norm: f32,
    pub lr: f64,
    pub samples_per_s: f64,
}

pub fn log_csv(rows: &[LogRow]) -> String {
    let mut s = format!("{LOG_HEADER}\n");
    for r in rows {
        s += &format!("{},{},{},{:e},{:.2}\n", r.step, r.loss, r.grad_norm, r.lr, r.samples_per_s);
    }
    s
}

pub fn read_log(path: &Path) -> Result<Vec<LogRow>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    if lines.next() != Some(LOG_HEADER) {
        bail!("{}: header is not '{LOG_HEADER}'", path.display());
    }
    lines
        .enumerate()
        .map(|(i, line)| {
            let f: Vec<&str> = line.split(',').collect();
            let parsed = (|| -> Option<LogRow> {
                let [step, loss, grad_norm, lr, sps] = f[..] else { return None };
                Some(LogRow {
                    step: step.parse().ok()?,
                    loss: loss.parse().ok()?,
                    grad_norm: grad_norm.parse().ok()?,
                    lr: lr.parse().ok()?,
                    samples_per_s: sps.parse().ok()?,
                })
            })();
            parsed.with_context(|| {
                format!("{} line {}: malformed row '{line}'", path.display(), i + 2)
            })
        })
        .collect()
}

pub fn checkpoints_dir(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

pub fn step_dir(out: &Path, step: usize) -> PathBuf {
    checkpoints_dir(out).join(format!("step_{step}"))
}

/// The complete checkpoint with the most steps, if any.
pub fn latest(out: &Path) -> Result<Option<(usize, PathBuf)>> {
    let dir = checkpoints_dir(out);
    if !dir.exists() {
        return Ok(None);
    }
    let mut best = None;
    for entry in std::fs::read_dir(&dir).with_context(|| format!("listing {}", dir.display()))? {
        let path = entry.with_context(|| format!("listing {}", dir.display()))?.path();
        let step =
            path.file_name().and_then(|n| n.to_str()?.strip_prefix("step_")?.parse::<usize>().ok());
        if let Some(step) = step
            && path.join(STATE_FILE).is_file()
            && best.as_ref().is_none_or(|(s, _)| step > *s)
        {
            best = Some((step, path));
        }
    }
    Ok(best)
}

/// Everything a checkpoint directory holds.
pub struct Snapshot<'a> {
    pub policy: &'a dyn Policy,
    pub ema: &'a Weights,
    /// AdamW's moments by name (`Trainer::optimizer_state`).
    pub optimizer: &'a HashMap<String, Tensor>,
    pub standardizer: &'a Standardizer,
    pub prompts: &'a PromptEncoder,
    /// The frozen image encoder the cameras' tokens came from, if any.
    pub vision: Option<&'a EncoderSpec>,
    pub state: &'a TrainState,
    pub log: &'a [LogRow],
}

/// Writes `dir` whole: into a temporary sibling first, renamed over any earlier `dir`.
pub fn write(dir: &Path, snap: &Snapshot) -> Result<()> {
    let name = dir.file_name().context("checkpoint path has no name")?.to_string_lossy();
    let tmp = dir.with_file_name(format!(".{name}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)
            .with_context(|| format!("removing stale {}", tmp.display()))?;
    }
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let varmap = snap.policy.varmap();
    varmap
        .save(tmp.join(LIVE_WEIGHTS))
        .with_context(|| format!("writing {}", tmp.join(LIVE_WEIGHTS).display()))?;
    // The evaluated weights are the EMA's: swap them in to save, then put the live ones back.
    let live = Weights::capture(varmap)?;
    snap.ema.apply(varmap)?;
    let saved = snap.policy.save(&tmp);
    live.apply(varmap)?;
    saved.with_context(|| format!("writing the policy into {}", tmp.display()))?;
    candle_core::safetensors::save(snap.optimizer, tmp.join(OPTIMIZER_FILE))
        .with_context(|| format!("writing {}", tmp.join(OPTIMIZER_FILE).display()))?;
    std::fs::write(tmp.join(STATS_FILE), snap.standardizer.to_json()?)?;
    snap.prompts.save(&tmp)?;
    if let Some(v) = snap.vision {
        v.save(&tmp)?;
    }
    std::fs::write(tmp.join(LOG_FILE), log_csv(snap.log))?;
    // The state file goes last: `latest` only trusts directories that have it.
    std::fs::write(tmp.join(STATE_FILE), serde_json::to_string_pretty(snap.state)?)?;
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("replacing {}", dir.display()))?;
    }
    std::fs::rename(&tmp, dir)
        .with_context(|| format!("renaming {} to {}", tmp.display(), dir.display()))
}

/// A checkpoint read back for resuming.
pub struct Restored {
    pub state: TrainState,
    pub standardizer: Standardizer,
    pub log: Vec<LogRow>,
}

pub fn read(dir: &Path) -> Result<Restored> {
    let read = |f: &str| {
        std::fs::read_to_string(dir.join(f))
            .with_context(|| format!("reading {}", dir.join(f).display()))
    };
    let state: TrainState = serde_json::from_str(&read(STATE_FILE)?)
        .with_context(|| format!("parsing {}", dir.join(STATE_FILE).display()))?;
    let standardizer = Standardizer::from_json(&read(STATS_FILE)?)
        .with_context(|| format!("parsing {}", dir.join(STATS_FILE).display()))?;
    let log = read_log(&dir.join(LOG_FILE))?;
    Ok(Restored { state, standardizer, log })
}

/// A checkpoint's AdamW moments, or `None` for one written before they were saved.
pub fn read_optimizer(dir: &Path) -> Result<Option<HashMap<String, Tensor>>> {
    let path = dir.join(OPTIMIZER_FILE);
    if !path.exists() {
        return Ok(None);
    }
    Ok(Some(
        candle_core::safetensors::load(&path, &Device::Cpu)
            .with_context(|| format!("reading {}", path.display()))?,
    ))
}

/// Loads a checkpoint's EMA weights into the policy's variables.
pub fn load_ema(dir: &Path, policy: &dyn Policy) -> Result<()> {
    load_weights(&dir.join(WEIGHTS_FILE), policy.varmap())
        .with_context(|| format!("loading {}", dir.display()))
}

/// Loads a checkpoint's live (training) weights into the policy's variables.
pub fn load_live(dir: &Path, policy: &dyn Policy) -> Result<()> {
    load_weights(&dir.join(LIVE_WEIGHTS), policy.varmap())
        .with_context(|| format!("loading {}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_round_trips() -> Result<()> {
        let rows = vec![
            LogRow { step: 1, loss: 1.25, grad_norm: 3.5, lr: 1e-5, samples_per_s: 12.5 },
            LogRow { step: 2, loss: 0.75, grad_norm: 0.125, lr: 2e-5, samples_per_s: 13.0 },
        ];
        let path = std::env::temp_dir().join(format!("tenma-log-{}.csv", std::process::id()));
        std::fs::write(&path, log_csv(&rows))?;
        assert_eq!(read_log(&path)?, rows);
        std::fs::write(&path, "step,loss,grad_norm,lr,samples_per_s\n1,x,2,3,4\n")?;
        assert!(format!("{:#}", read_log(&path).unwrap_err()).contains("line 2"));
        std::fs::remove_file(path)?;
        Ok(())
    }
}
