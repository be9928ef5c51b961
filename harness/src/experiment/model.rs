//! The models an experiment builds: each policy's configuration resolved, what it asks of the
//! data, and the frozen image encoder its token inputs come from.

use anyhow::Result;
use policies::inputs::{FrozenEncoder, LanguageInput};
use policies::tenma::TenmaConfig;
use policies::zoo::PolicyConfig;

use super::Experiment;
use crate::features::{Dinov2Small, EfficientNetLite0Encoder, FrozenImageEncoder};

impl Experiment {
    /// The resolved model configuration of `policy`: the profile's sizes with the experiment's
    /// changes and seed, and in a controlled comparison the shared frozen-encoder tokens and
    /// diffusion recipe.
    pub fn model_config(&self, policy: &str) -> Result<PolicyConfig> {
        let cfg = self.policy_config(policy)?.with_seed(self.config.seed);
        Ok(match self.config.controlled {
            Some(c) => {
                let cfg = cfg.with_controlled_vision(
                    c.encoder,
                    c.encoder.token_dim(),
                    c.tokens_per_camera,
                );
                match c.recipe {
                    Some(recipe) => cfg.with_recipe(recipe),
                    None => cfg,
                }
            }
            None => cfg,
        })
    }
}

/// The prompt input a policy's configuration asks for.
pub fn language_of(cfg: &PolicyConfig) -> LanguageInput {
    match cfg {
        PolicyConfig::Tenma(c) => c.language,
        PolicyConfig::DitPolicy(c) => c.language,
        PolicyConfig::DiffusionPolicy(c) => c.language,
        PolicyConfig::Octo(c) => c.language,
    }
}

/// What a policy's configuration asks of the data: its prompt input, and the patch size that
/// the image side must divide into (policies with convolutional encoders take any size).
pub fn inputs_of(cfg: &PolicyConfig) -> (LanguageInput, Option<usize>) {
    let patch = match cfg {
        PolicyConfig::Tenma(TenmaConfig { vision, .. }) => vision.patch_size(),
        _ => None,
    };
    (language_of(cfg), patch)
}

/// The frozen image encoder a policy's token inputs come from, loaded.
pub fn frozen_encoder_of(cfg: &PolicyConfig) -> Result<Option<Box<dyn FrozenImageEncoder>>> {
    Ok(match cfg.frozen_encoder() {
        Some(FrozenEncoder::Dinov2Small) => Some(Box::new(Dinov2Small::load()?)),
        Some(FrozenEncoder::EfficientnetLite0) => Some(Box::new(EfficientNetLite0Encoder::load()?)),
        None => None,
    })
}
