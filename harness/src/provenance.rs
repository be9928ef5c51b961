//! Which model produced a result: for each evaluated checkpoint its training seed, step,
//! configuration digest and image encoder, so every episode row of a committed table names what
//! made it (with the code revision, `checkout::Revision`).

use std::path::Path;

use anyhow::Result;
use serde::{Deserialize, Serialize};

use crate::features::EncoderSpec;
use crate::train::checkpoint;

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
