//! Which code and which model produced a result: the source tree's revision, and for each
//! evaluated checkpoint its training seed, step, configuration digest and image encoder, so
//! every episode row of a committed table names what made it.

use std::path::Path;

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

use crate::features::EncoderSpec;
use crate::profiles;
use crate::train::checkpoint;

/// The source tree's revision: the commit, and whether the tree has uncommitted changes to
/// tracked files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Revision {
    /// `git rev-parse --short=10 HEAD`, or "unknown" outside a git checkout.
    pub commit: String,
    pub dirty: bool,
}

impl Revision {
    /// The revision of the checkout the binary reads its configs from.
    pub fn current() -> Self {
        let git = |args: &[&str]| {
            std::process::Command::new("git")
                .args(args)
                .current_dir(profiles::configs_dir())
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        };
        match git(&["rev-parse", "--short=10", "HEAD"]) {
            Some(commit) => {
                let dirty = git(&["status", "--porcelain", "--untracked-files=no"])
                    .is_some_and(|s| !s.is_empty());
                Self { commit, dirty }
            }
            None => Self { commit: "unknown".into(), dirty: false },
        }
    }

    /// Refuses a tree with uncommitted changes unless the caller allows it: a committed table
    /// must name the code that made it.
    pub fn require_clean(&self, allow_dirty: bool) -> Result<()> {
        if self.dirty && !allow_dirty {
            bail!(
                "the source tree at {} has uncommitted changes: commit them, or pass --allow-dirty (recorded in every episode row) for a run that is not a committed result",
                self.commit
            );
        }
        Ok(())
    }
}

impl std::fmt::Display for Revision {
    /// `<commit>` or `<commit>-dirty`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}{}", self.commit, if self.dirty { "-dirty" } else { "" })
    }
}

/// What produced an evaluated policy's weights, read from its checkpoint folder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelProvenance {
    /// The experiment seed the policy trained with (initial weights, noise, batches).
    pub train_seed: u64,
    /// Optimizer steps behind the weights.
    pub checkpoint_step: u64,
    /// `trainer::config_hash`: everything that shapes the training run but its length.
    pub config_digest: String,
    /// The code revision of the training run's last start (`unknown` for checkpoints written
    /// before it was recorded).
    pub train_revision: String,
    /// `<name> r<revision>` of the frozen image encoder whose tokens the policy reads, or
    /// `own` for a policy that encodes pixels itself.
    pub image_encoder: String,
    /// sha256 of the frozen encoder's weights file; empty for `own`.
    pub image_encoder_sha256: String,
    /// Trainable parameters of the evaluated model.
    pub trainable_params: u64,
}

impl ModelProvenance {
    /// Reads the training state and the encoder record of the checkpoint in `dir`, whose model
    /// has `trainable_params` parameters.
    pub fn of_checkpoint(dir: &Path, train_seed: u64, trainable_params: usize) -> Result<Self> {
        let state = checkpoint::read(dir)?.state;
        let encoder = EncoderSpec::read(dir)?;
        Ok(Self {
            train_seed,
            checkpoint_step: state.step as u64,
            config_digest: state.config_hash,
            train_revision: state.revision.unwrap_or_else(|| "unknown".into()),
            image_encoder: encoder
                .as_ref()
                .map_or("own".into(), |e| format!("{} r{}", e.name, e.revision)),
            image_encoder_sha256: encoder.map(|e| e.weights_sha256).unwrap_or_default(),
            trainable_params: trainable_params as u64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dirty_tree_is_refused_unless_allowed() {
        let clean = Revision { commit: "abc".into(), dirty: false };
        let dirty = Revision { commit: "abc".into(), dirty: true };
        assert!(clean.require_clean(false).is_ok());
        assert!(dirty.require_clean(true).is_ok());
        let err = dirty.require_clean(false).unwrap_err().to_string();
        assert!(err.contains("--allow-dirty"), "{err}");
        assert_eq!(
            (clean.to_string(), dirty.to_string()),
            ("abc".to_string(), "abc-dirty".to_string())
        );
    }
}
