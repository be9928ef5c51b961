//! Every policy behind one door: a configuration enum keyed by the policy's checkpoint name, so
//! that the harness builds, sizes and loads any of them without naming their types.

use std::path::Path;

use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::baseline::BaselineVision;
use crate::diffusion::DiffusionRecipe;
use crate::diffusion_policy::{DiffusionPolicy, DiffusionPolicyConfig};
use crate::dit_policy::{DitPolicy, DitPolicyConfig};
use crate::error::{Error, Result, invalid};
use crate::inputs::FrozenEncoder;
use crate::octo::{Octo, OctoConfig};
use crate::policy::{CONFIG_FILE, LoadablePolicy, Policy};
use crate::tenma::{Tenma, TenmaConfig, VisionInput};

pub type BoxedPolicy = Box<dyn Policy + Send + Sync>;

/// Names as written into checkpoints and used in configs/policies/<name>.toml.
pub const POLICIES: [&str; 4] = [Tenma::KIND, DitPolicy::KIND, DiffusionPolicy::KIND, Octo::KIND];

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "policy", content = "config", rename_all = "snake_case")]
pub enum PolicyConfig {
    Tenma(TenmaConfig),
    DitPolicy(DitPolicyConfig),
    DiffusionPolicy(DiffusionPolicyConfig),
    Octo(OctoConfig),
}

fn unknown(name: &str) -> Error {
    invalid("policy", format!("{name:?} is none of {POLICIES:?}"))
}

impl PolicyConfig {
    /// The policy's paper configuration.
    pub fn paper(name: &str) -> Result<Self> {
        Ok(match name {
            n if n == Tenma::KIND => Self::Tenma(TenmaConfig::paper()),
            n if n == DitPolicy::KIND => Self::DitPolicy(DitPolicyConfig::paper()),
            n if n == DiffusionPolicy::KIND => {
                Self::DiffusionPolicy(DiffusionPolicyConfig::paper())
            }
            n if n == Octo::KIND => Self::Octo(OctoConfig::paper()),
            _ => return Err(unknown(name)),
        })
    }

    /// The configuration of policy `name` from its JSON form (as `config_json` writes it).
    pub fn from_json(name: &str, config: serde_json::Value) -> Result<Self> {
        if !POLICIES.contains(&name) {
            return Err(unknown(name));
        }
        let doc = serde_json::json!({ "policy": name, "config": config });
        serde_json::from_value(doc).map_err(|e| invalid("policy config", format!("{name}: {e}")))
    }

    pub fn name(&self) -> &'static str {
        match self {
            Self::Tenma(_) => Tenma::KIND,
            Self::DitPolicy(_) => DitPolicy::KIND,
            Self::DiffusionPolicy(_) => DiffusionPolicy::KIND,
            Self::Octo(_) => Octo::KIND,
        }
    }

    /// The configuration alone, as JSON (the form profiles override key by key).
    pub fn config_json(&self) -> serde_json::Value {
        let v = match self {
            Self::Tenma(c) => serde_json::to_value(c),
            Self::DitPolicy(c) => serde_json::to_value(c),
            Self::DiffusionPolicy(c) => serde_json::to_value(c),
            Self::Octo(c) => serde_json::to_value(c),
        };
        v.expect("policy configs serialise")
    }

    /// Observation steps h the policy reads.
    pub fn obs_horizon(&self) -> usize {
        match self {
            Self::Tenma(c) => c.obs_horizon,
            Self::DitPolicy(c) => c.obs_horizon,
            Self::DiffusionPolicy(c) => c.obs_horizon,
            Self::Octo(c) => c.obs_horizon,
        }
    }

    /// Action steps n it predicts.
    pub fn action_horizon(&self) -> usize {
        match self {
            Self::Tenma(c) => c.action_horizon,
            Self::DitPolicy(c) => c.action_horizon,
            Self::DiffusionPolicy(c) => c.action_horizon,
            Self::Octo(c) => c.action_horizon,
        }
    }

    /// The same configuration with another seed (initial weights and noise).
    pub fn with_seed(self, seed: u64) -> Self {
        match self {
            Self::Tenma(c) => Self::Tenma(TenmaConfig { seed, ..c }),
            Self::DitPolicy(c) => Self::DitPolicy(DitPolicyConfig { seed, ..c }),
            Self::DiffusionPolicy(c) => Self::DiffusionPolicy(DiffusionPolicyConfig { seed, ..c }),
            Self::Octo(c) => Self::Octo(OctoConfig { seed, ..c }),
        }
    }

    /// The controlled comparison's variant: every policy sees the same tokens of `encoder`,
    /// `dim` wide, pooled to `per_camera` per frame, in place of its own image encoder.
    pub fn with_controlled_vision(
        self,
        encoder: FrozenEncoder,
        dim: usize,
        per_camera: usize,
    ) -> Self {
        let own = BaselineVision::Tokens { dim, per_camera, encoder };
        match self {
            PolicyConfig::Tenma(c) => PolicyConfig::Tenma(TenmaConfig {
                vision: VisionInput::Tokens { dim, per_camera: Some(per_camera), encoder },
                ..c
            }),
            PolicyConfig::DitPolicy(c) => {
                PolicyConfig::DitPolicy(DitPolicyConfig { vision: own, ..c })
            }
            PolicyConfig::DiffusionPolicy(c) => {
                PolicyConfig::DiffusionPolicy(DiffusionPolicyConfig { vision: own, ..c })
            }
            PolicyConfig::Octo(c) => PolicyConfig::Octo(OctoConfig { vision: own, ..c }),
        }
    }

    /// The controlled comparison's variant: the policy trains and samples with the shared
    /// diffusion recipe `r` in place of its own settings. Tenma's own fields are the recipe's;
    /// a baseline keeps its authors' settings beside `recipe: Some(r)`, which overrides them.
    pub fn with_recipe(self, r: DiffusionRecipe) -> Self {
        match self {
            PolicyConfig::Tenma(c) => PolicyConfig::Tenma(TenmaConfig {
                train_timesteps: r.train_timesteps,
                timestep_power: r.timestep_power,
                noise_samples: r.noise_samples,
                sampler: r.sampler,
                ..c
            }),
            PolicyConfig::DitPolicy(c) => {
                PolicyConfig::DitPolicy(DitPolicyConfig { recipe: Some(r), ..c })
            }
            PolicyConfig::DiffusionPolicy(c) => {
                PolicyConfig::DiffusionPolicy(DiffusionPolicyConfig { recipe: Some(r), ..c })
            }
            PolicyConfig::Octo(c) => PolicyConfig::Octo(OctoConfig { recipe: Some(r), ..c }),
        }
    }

    /// The diffusion recipe the policy trains and samples with, where it is one a comparison
    /// can share: always Tenma's (its own fields), a baseline's only once set by
    /// [`Self::with_recipe`] (its authors' settings are not in that form).
    pub fn recipe(&self) -> Option<DiffusionRecipe> {
        match self {
            PolicyConfig::Tenma(c) => Some(DiffusionRecipe {
                train_timesteps: c.train_timesteps,
                timestep_power: c.timestep_power,
                noise_samples: c.noise_samples,
                sampler: c.sampler,
            }),
            PolicyConfig::DitPolicy(c) => c.recipe,
            PolicyConfig::DiffusionPolicy(c) => c.recipe,
            PolicyConfig::Octo(c) => c.recipe,
        }
    }

    /// The frozen image encoder whose tokens the policy takes instead of pixels, and their
    /// width, if it takes tokens.
    pub fn frozen_tokens(&self) -> Option<(FrozenEncoder, usize)> {
        let baseline = |v: BaselineVision| match v {
            BaselineVision::Tokens { encoder, dim, .. } => Some((encoder, dim)),
            BaselineVision::Own => None,
        };
        match self {
            PolicyConfig::Tenma(c) => match c.vision {
                VisionInput::Tokens { encoder, dim, .. } => Some((encoder, dim)),
                VisionInput::Patch { .. } | VisionInput::Stem { .. } => None,
            },
            PolicyConfig::DitPolicy(c) => baseline(c.vision),
            PolicyConfig::DiffusionPolicy(c) => baseline(c.vision),
            PolicyConfig::Octo(c) => baseline(c.vision),
        }
    }

    /// The width of the frozen-encoder tokens the policy takes, if it does.
    pub fn token_dim(&self) -> Option<usize> {
        self.frozen_tokens().map(|(_, dim)| dim)
    }

    /// The frozen image encoder whose tokens the policy takes, if it takes tokens.
    pub fn frozen_encoder(&self) -> Option<FrozenEncoder> {
        self.frozen_tokens().map(|(encoder, _)| encoder)
    }

    /// The side of the square images the policy is built for, where it fixes one: Octo's own
    /// stem, whose patch tokens have one learned position each. `None` where any size works
    /// (the ResNets pool, Tenma's patch positions are sinusoidal) or it takes tokens.
    pub fn image_size(&self) -> Option<usize> {
        match self {
            PolicyConfig::Octo(c) if c.vision == BaselineVision::Own => Some(c.image_size),
            _ => None,
        }
    }

    /// A freshly initialised policy.
    pub fn build(&self, dev: &Device) -> Result<BoxedPolicy> {
        Ok(match *self {
            Self::Tenma(c) => Box::new(Tenma::new(c, dev)?),
            Self::DitPolicy(c) => Box::new(DitPolicy::new(c, dev)?),
            Self::DiffusionPolicy(c) => Box::new(DiffusionPolicy::new(c, dev)?),
            Self::Octo(c) => Box::new(Octo::new(c, dev)?),
        })
    }

    /// This configuration with the weights of the checkpoint in `dir`, whatever configuration
    /// that checkpoint was saved with: for inference settings (the sampler) that leave the
    /// weights' shapes alone. Weights that do not fit are refused, naming the file.
    pub fn load_weights_of(&self, dir: &Path, dev: &Device) -> Result<BoxedPolicy> {
        let policy = self.build(dev)?;
        crate::policy::load_weights(&dir.join(crate::policy::WEIGHTS_FILE), policy.varmap())?;
        Ok(policy)
    }

    /// Loads the checkpoint in `dir`, refusing one of another policy or configuration.
    pub fn load(&self, dir: &Path, dev: &Device) -> Result<BoxedPolicy> {
        Ok(match self {
            Self::Tenma(c) => Box::new(Tenma::load_expecting(dir, dev, c)?),
            Self::DitPolicy(c) => Box::new(DitPolicy::load_expecting(dir, dev, c)?),
            Self::DiffusionPolicy(c) => Box::new(DiffusionPolicy::load_expecting(dir, dev, c)?),
            Self::Octo(c) => Box::new(Octo::load_expecting(dir, dev, c)?),
        })
    }
}

/// The policy name and configuration a checkpoint directory holds.
pub fn checkpoint_config(dir: &Path) -> Result<PolicyConfig> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path)
        .map_err(|source| Error::Io { path: path.clone(), source })?;
    serde_json::from_str(&text).map_err(|source| Error::Json { path, source })
}

/// Loads whichever policy the checkpoint in `dir` holds.
pub fn load(dir: &Path, dev: &Device) -> Result<BoxedPolicy> {
    checkpoint_config(dir)?.load(dir, dev)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dit_policy::DitPolicyConfig;

    #[test]
    fn token_inputs_name_their_frozen_encoder_and_dinov2_stays_implicit() -> Result<()> {
        let paper = PolicyConfig::paper("tenma")?;
        assert_eq!(paper.frozen_encoder(), Some(FrozenEncoder::Dinov2Small));
        // Configurations (and run hashes) from before the choice existed stay the same.
        assert!(
            paper.config_json()["vision"].get("encoder").is_none(),
            "{}",
            paper.config_json()["vision"]
        );
        let mut json = paper.config_json();
        json["vision"] =
            serde_json::json!({ "kind": "tokens", "dim": 112, "encoder": "efficientnet_lite0" });
        let effnet = PolicyConfig::from_json("tenma", json)?;
        assert_eq!(effnet.frozen_encoder(), Some(FrozenEncoder::EfficientnetLite0));
        assert_eq!(effnet.token_dim(), Some(112));
        assert_eq!(PolicyConfig::from_json("tenma", effnet.config_json())?, effnet);
        let mut bad = paper.config_json();
        bad["vision"] = serde_json::json!({ "kind": "tokens", "dim": 112, "encoder": "dinov3" });
        assert!(PolicyConfig::from_json("tenma", bad).is_err(), "an unknown encoder is refused");
        // A baseline in the controlled comparison names its encoder the same way: DINOv2-S's
        // implicitly, any other in its configuration, which round-trips.
        let dit = PolicyConfig::paper("dit_policy")?.with_controlled_vision(
            FrozenEncoder::Dinov2Small,
            384,
            4,
        );
        assert_eq!(dit.frozen_encoder(), Some(FrozenEncoder::Dinov2Small));
        assert!(
            dit.config_json()["vision"].get("encoder").is_none(),
            "{}",
            dit.config_json()["vision"]
        );
        let dit = PolicyConfig::paper("dit_policy")?.with_controlled_vision(
            FrozenEncoder::EfficientnetLite0,
            112,
            4,
        );
        assert_eq!(
            (dit.frozen_encoder(), dit.token_dim()),
            (Some(FrozenEncoder::EfficientnetLite0), Some(112))
        );
        assert_eq!(PolicyConfig::from_json("dit_policy", dit.config_json())?, dit);
        assert_eq!(PolicyConfig::paper("dit_policy")?.frozen_encoder(), None);
        Ok(())
    }

    fn recipe() -> DiffusionRecipe {
        DiffusionRecipe {
            train_timesteps: 50,
            timestep_power: 1.5,
            noise_samples: 2,
            sampler: crate::diffusion::DdimConfig {
                num_inference_steps: 5,
                prediction: crate::diffusion::Prediction::Sample,
                ..TenmaConfig::paper().sampler
            },
        }
    }

    #[test]
    fn with_recipe_round_trips_and_none_keeps_the_authors_json() -> Result<()> {
        let r = recipe();
        for name in POLICIES {
            let paper = PolicyConfig::paper(name)?;
            // The authors' settings: no `recipe` key, so existing configs and run hashes stay.
            assert!(paper.config_json().get("recipe").is_none(), "{name}");
            let shared = paper.with_recipe(r);
            assert_eq!(shared.recipe(), Some(r), "{name}");
            assert_eq!(PolicyConfig::from_json(name, shared.config_json())?, shared, "{name}");
            if name == Tenma::KIND {
                assert_eq!(paper.recipe().map(|p| p.train_timesteps), Some(1000));
                assert!(shared.config_json().get("recipe").is_none(), "Tenma's own fields");
            } else {
                assert_eq!(paper.recipe(), None, "{name}");
                assert_eq!(shared.config_json()["recipe"]["noise_samples"], 2, "{name}");
                let mut unknown = shared.config_json();
                unknown["recipe"]["noise_copies"] = 2.into();
                let err = PolicyConfig::from_json(name, unknown).unwrap_err().to_string();
                assert!(err.contains("noise_copies"), "{name}: {err}");
            }
        }
        let mut bad = r;
        bad.noise_samples = 0;
        let dit = PolicyConfig::paper("dit_policy")?.with_recipe(bad);
        let err = dit.build(&Device::Cpu).err().unwrap().to_string();
        assert!(err.contains("recipe.noise_samples") && err.contains("got 0"), "{err}");
        Ok(())
    }

    #[test]
    fn zoo_builds_saves_and_loads_every_policy_by_name() -> Result<()> {
        let dev = Device::Cpu;
        for name in POLICIES {
            let paper = PolicyConfig::paper(name)?;
            assert_eq!(paper.name(), name);
            let back = PolicyConfig::from_json(name, paper.config_json())?;
            assert_eq!(back, paper);
            assert_eq!(back.with_seed(5).config_json()["seed"], 5);
        }
        assert!(PolicyConfig::paper("octo_large").is_err());
        let err = PolicyConfig::from_json("dit_policy", serde_json::json!({"dim": 3}))
            .unwrap_err()
            .to_string();
        assert!(err.contains("dit_policy"), "{err}");
        // A small DiT-Policy through the boxed interface.
        let mut cfg = PolicyConfig::paper("dit_policy")?.config_json();
        for (k, v) in [
            ("dim", 16),
            ("num_heads", 2),
            ("encoder_layers", 1),
            ("decoder_layers", 1),
            ("ffn_dim", 16),
            ("num_cameras", 1),
        ] {
            cfg[k] = v.into();
        }
        cfg["resnet"]["base_width"] = 2.into();
        let small = PolicyConfig::from_json("dit_policy", cfg)?;
        let policy = small.build(&dev)?;
        assert_eq!(policy.kind(), "dit_policy");
        let dir = std::env::temp_dir().join(format!("zoo-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        policy.save(&dir)?;
        assert_eq!(checkpoint_config(&dir)?, small);
        let loaded = load(&dir, &dev)?;
        assert_eq!(loaded.num_params(), policy.num_params());
        assert_eq!(loaded.config_json(), policy.config_json());
        // Expecting another configuration or policy is refused.
        let other = PolicyConfig::DitPolicy(DitPolicyConfig {
            seed: 1,
            ..match small {
                PolicyConfig::DitPolicy(c) => c,
                _ => unreachable!(),
            }
        });
        assert!(other.load(&dir, &dev).is_err());
        let msg = PolicyConfig::paper("tenma")?.load(&dir, &dev).err().unwrap().to_string();
        assert!(msg.contains("dit_policy"), "{msg}");
        // Its weights under another seed (a setting that leaves the shapes alone) are the same
        // weights; under another width they are refused.
        let reloaded = other.load_weights_of(&dir, &dev)?;
        assert_eq!(reloaded.config_json()["seed"], 1);
        let weights = |p: &BoxedPolicy| -> Result<Vec<f32>> {
            let vars = p.varmap().all_vars();
            let mut all = Vec::new();
            for v in vars {
                all.extend(v.flatten_all()?.to_vec1::<f32>()?);
            }
            all.sort_by(f32::total_cmp);
            Ok(all)
        };
        assert_eq!(weights(&reloaded)?, weights(&policy)?);
        let mut wider = small.config_json();
        wider["dim"] = 32.into();
        assert!(PolicyConfig::from_json("dit_policy", wider)?.load_weights_of(&dir, &dev).is_err());
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }
}
