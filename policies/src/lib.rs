//! Candle models for Tenma-sim: shared blocks, diffusion, the cross-embodiment standardizer, the
//! `Policy` trait and the `inputs` every policy reads, the optimizer (`optim`), the Tenma model,
//! the baselines (`dit_policy`, `diffusion_policy`, `octo`) with their trainable encoders, frozen
//! encoders, and `zoo` to build or load any policy by name.
//!
//! Training and acting with Tenma, end to end (tiny sizes; `TenmaConfig::paper()` has the
//! paper's):
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use policies::inputs::LanguageInput;
//! use policies::optim::{OptimConfig, Trainer};
//! use policies::policy::{Batch, Camera, LoadablePolicy, ObsWindow, Policy, Prompt};
//! use policies::tenma::{Tenma, TenmaConfig, VisionInput};
//!
//! # fn main() -> policies::Result<()> {
//! let dev = Device::Cpu;
//! let cfg = TenmaConfig {
//!     dim: 16, num_heads: 2, encoder_layers: 1, decoder_layers: 1, action_horizon: 4,
//!     proprio_dim: 6, action_dim: 6,
//!     vision: VisionInput::Patch { patch_size: 8 },
//!     language: LanguageInput::Learned { vocab_size: 32, dim: 8 },
//!     ..TenmaConfig::paper()
//! };
//! let policy = Tenma::new(cfg, &dev)?;
//! let (b, h) = (2, cfg.obs_horizon);
//! let obs = ObsWindow {
//!     // One entry per camera: [B, h, 3, H, W] in [0, 1] (or Camera::Tokens of a frozen encoder).
//!     cameras: vec![Camera::Pixels(Tensor::full(0.5f32, (b, h, 3, 16, 16), &dev)?)],
//!     proprio: Tensor::zeros((b, h, 6), DType::F32, &dev)?, // standardized
//!     proprio_mask: Tensor::ones(6, DType::F32, &dev)?,     // [P] or [B, P]
//!     embodiment: None,
//! };
//! let prompt = Prompt::Tokens {
//!     ids: Tensor::zeros((b, 3), DType::U32, &dev)?,
//!     mask: Tensor::ones((b, 3), DType::F32, &dev)?,
//! };
//! let batch = Batch {
//!     obs: obs.clone(),
//!     prompt: prompt.clone(),
//!     action: Tensor::zeros((b, 4, 6), DType::F32, &dev)?, // standardized, [B, n, A]
//!     action_pad: Tensor::ones((b, 4), DType::F32, &dev)?,
//!     action_mask: None,
//!     action_history: None,
//! };
//! let mut trainer = Trainer::new(policy.varmap(), OptimConfig::paper())?;
//! let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(0); // the loss's noise
//! let stats = trainer.step(&policy.loss(&batch, &mut rng)?)?; // loss, grad_norm, lr
//! assert!(stats.loss.is_finite());
//! let chunk = policy.act(&obs, &prompt)?; // [B, n, A], standardized
//! assert_eq!(chunk.dims(), &[2, 4, 6]);
//!
//! // Evaluate and save the EMA weights; reload refuses any mismatch.
//! trainer.ema().expect("paper config keeps an EMA").weights().apply(policy.varmap())?;
//! let dir = std::env::temp_dir().join(format!("tenma-doc-{}", std::process::id()));
//! policy.save(&dir)?;
//! let again = Tenma::load_expecting(&dir, &dev, policy.config())?;
//! assert_eq!(again.num_params(), policy.num_params());
//! # std::fs::remove_dir_all(&dir).unwrap();
//! # Ok(())
//! # }
//! ```

pub mod baseline;
pub mod diffusion;
pub mod diffusion_policy;
pub mod dit_policy;
pub mod encoders;
pub mod error;
pub mod inputs;
pub mod nn;
pub mod octo;
pub mod optim;
pub mod policy;
pub mod rng;
pub mod standardizer;
pub mod tenma;
#[cfg(test)]
mod testing;
pub mod zoo;

pub use error::{Error, Result};
