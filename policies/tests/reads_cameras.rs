//! Tenma reads where an object is from its camera alone: every window has the same
//! proprioception and prompt, a camera shows one bright square on a dark table, and the action
//! chunk is the square's horizontal position. After training on a few positions the sampled
//! chunks must follow the square at positions it was never shown, which a policy that ignores
//! its camera (or only memorises its training images) cannot do.
//!
//! The model is the quick profile's kind at toy size: the patch stem with 2-D grid positions,
//! x0 prediction, two noisy copies per window.
//!
//! `camera_study` (ignored; `cargo test --workspace --test reads_cameras -- --ignored
//! --nocapture`) runs the same toy with the settings `TOY_*` environment variables give (see
//! `Toy::from_env`), to find which difference between the toy and the quick profile slows
//! learning from the cameras.

use candle_core::{DType, Device, Tensor};
use policies::Result;
use policies::diffusion::Prediction;
use policies::inputs::LanguageInput;
use policies::optim::{LrDecay, OptimConfig, Trainer};
use policies::policy::{Batch, Camera, LoadablePolicy, ObsWindow, Policy, Prompt};
use policies::tenma::{EncoderAttention, Tenma, TenmaConfig, VisionInput};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

/// What the toy varies.
#[derive(Debug, Clone, Copy)]
struct Toy {
    /// Cameras per window: the first shows the square, the others a distractor.
    cameras: usize,
    /// Distractors show one fixed random image (true) or fresh noise in every window (false).
    static_distractors: bool,
    image: usize,
    /// Tokens per camera side: the stem's patch is `image / grid` pixels.
    grid: usize,
    /// Spatial-softmax keypoints per camera (0: none).
    keypoints: usize,
    /// The decoder's conditioning adds the mean encoder token (`TenmaConfig::pooled_condition`).
    pooled: bool,
    dim: usize,
    layers: usize,
    lr: f64,
    steps: usize,
}

impl Default for Toy {
    fn default() -> Self {
        Self {
            cameras: 1,
            static_distractors: true,
            image: 32,
            grid: 4,
            keypoints: 0,
            pooled: false,
            dim: 32,
            layers: 2,
            lr: 2e-3,
            steps: 400,
        }
    }
}

impl Toy {
    /// The defaults with `TOY_CAMERAS`, `TOY_NOISE` (1: noise distractors), `TOY_IMAGE`,
    /// `TOY_GRID`, `TOY_KEYPOINTS`, `TOY_POOLED` (1: on), `TOY_DIM`, `TOY_LAYERS`, `TOY_LR` and
    /// `TOY_STEPS` applied.
    fn from_env() -> Self {
        fn var<T: std::str::FromStr>(name: &str, default: T) -> T {
            std::env::var(name)
                .ok()
                .map(|v| v.parse().unwrap_or_else(|_| panic!("{name}={v} does not parse")))
                .unwrap_or(default)
        }
        let d = Self::default();
        Self {
            cameras: var("TOY_CAMERAS", d.cameras),
            static_distractors: var("TOY_NOISE", 0u8) == 0,
            image: var("TOY_IMAGE", d.image),
            grid: var("TOY_GRID", d.grid),
            keypoints: var("TOY_KEYPOINTS", d.keypoints),
            pooled: var("TOY_POOLED", 0u8) == 1,
            dim: var("TOY_DIM", d.dim),
            layers: var("TOY_LAYERS", d.layers),
            lr: var("TOY_LR", d.lr),
            steps: var("TOY_STEPS", d.steps),
        }
    }

    fn square(&self) -> usize {
        self.image / 8
    }

    fn config(&self) -> TenmaConfig {
        let mut cfg = TenmaConfig {
            dim: self.dim,
            num_heads: 4,
            encoder_layers: self.layers,
            decoder_layers: self.layers,
            mlp_ratio: 2,
            obs_horizon: 2,
            action_horizon: 4,
            proprio_dim: 4,
            action_dim: 2,
            vision: VisionInput::Stem {
                patch_size: self.image / self.grid,
                width: 8,
                keypoints: self.keypoints,
                grid_positions: true,
            },
            language: LanguageInput::Learned { vocab_size: 4, dim: 8 },
            encoder_attention: EncoderAttention::Factorized,
            noise_samples: 2,
            pooled_condition: self.pooled,
            ..TenmaConfig::paper()
        };
        cfg.sampler.prediction = Prediction::Sample;
        cfg
    }

    /// Windows whose first camera shows the square with its left edge at column `x`, in both
    /// frames; the target chunk is x mapped to [-0.8, 0.8] in every step and dimension.
    fn windows(&self, cfg: &TenmaConfig, xs: &[usize]) -> Result<Batch> {
        let dev = Device::Cpu;
        let (b, h, n, a) = (xs.len(), cfg.obs_horizon, cfg.action_horizon, cfg.action_dim);
        let (size, square) = (self.image, self.square());
        let plane = size * size;
        let mut pixels = vec![0.1f32; b * h * 3 * plane];
        for (i, &x) in xs.iter().enumerate() {
            for k in 0..h {
                for c in 0..3 {
                    let base = ((i * h + k) * 3 + c) * plane;
                    for y in size * 3 / 8..size * 3 / 8 + square {
                        pixels[base + y * size + x..][..square].fill(0.9);
                    }
                }
            }
        }
        let mut cameras =
            vec![Camera::Pixels(Tensor::from_vec(pixels, (b, h, 3, size, size), &dev)?)];
        for c in 1..self.cameras {
            let shape = (b, h, 3, size, size);
            cameras.push(Camera::Pixels(if self.static_distractors {
                let mut rng = SmallRng::seed_from_u64(c as u64);
                let one: Vec<f32> = (0..3 * plane).map(|_| rng.random::<f32>()).collect();
                Tensor::from_vec(one, (1, 1, 3, size, size), &dev)?
                    .broadcast_as(shape)?
                    .contiguous()?
            } else {
                Tensor::rand(0f32, 1.0, shape, &dev)?
            }));
        }
        let target = |x: usize| -0.8 + 1.6 * x as f32 / (size - square) as f32;
        let action: Vec<f32> = xs.iter().flat_map(|&x| vec![target(x); n * a]).collect();
        Ok(Batch {
            obs: ObsWindow {
                cameras,
                proprio: Tensor::zeros((b, h, cfg.proprio_dim), DType::F32, &dev)?,
                proprio_mask: Tensor::ones(cfg.proprio_dim, DType::F32, &dev)?,
                embodiment: None,
            },
            prompt: Prompt::Tokens {
                ids: Tensor::zeros((b, 2), DType::U32, &dev)?,
                mask: Tensor::ones((b, 2), DType::F32, &dev)?,
            },
            action: Tensor::from_vec(action, (b, n, a), &dev)?,
            action_pad: Tensor::ones((b, n), DType::F32, &dev)?,
            action_mask: None,
            action_history: None,
        })
    }

    /// Trains on even columns and returns the mean |error| of the sampled chunks at held-out
    /// odd ones, beside that of a blind guess (predicting 0).
    fn train_and_score(&self) -> Result<(f32, f32)> {
        let cfg = self.config();
        let model = Tenma::new(cfg, &Device::Cpu)?;
        let last = self.image - self.square();
        let train: Vec<usize> = (0..=last).step_by(2).collect();
        let held_out: Vec<usize> = (1..last).step_by(4).collect();
        let opt = OptimConfig {
            lr: self.lr,
            warmup_steps: 20,
            decay: LrDecay::Cosine { total_steps: self.steps },
            ema_decay: None,
            ..OptimConfig::paper()
        };
        let mut trainer = Trainer::new(model.varmap(), opt)?;
        let rng = &mut SmallRng::seed_from_u64(0);
        let start = std::time::Instant::now();
        for step in 0..self.steps {
            let xs: Vec<usize> = (0..16).map(|_| train[rng.random_range(0..train.len())]).collect();
            let loss = trainer.step(&model.loss(&self.windows(&cfg, &xs)?, rng)?)?.loss;
            if step % 100 == 0 {
                println!("step {step}: loss {loss:.4}");
            }
        }
        // Sampled chunk's mean and its target per window, and the mean |error| over them.
        let score = |xs: &[usize]| -> Result<(Vec<f32>, Vec<f32>, f32)> {
            let eval = self.windows(&cfg, xs)?;
            model.reseed(1);
            let got = model.act(&eval.obs, &eval.prompt)?.mean((1, 2))?.to_vec1::<f32>()?;
            let want = eval.action.mean((1, 2))?.to_vec1::<f32>()?;
            let err =
                got.iter().zip(&want).map(|(g, w)| (g - w).abs()).sum::<f32>() / want.len() as f32;
            Ok((got, want, err))
        };
        let (got, want, mean_err) = score(&held_out)?;
        // On the training columns too: a low error there and a high one held out is memorising.
        let (_, _, train_err) = score(&train)?;
        let blind = want.iter().map(|w| w.abs()).sum::<f32>() / want.len() as f32;
        println!(
            "{self:?}: {} params, {} steps in {:.1}s; held-out x {held_out:?}: want {want:?}, got {got:?}; mean |err| {mean_err:.3} (training columns {train_err:.3}; predicting 0: {blind:.3})",
            model.num_params(),
            self.steps,
            start.elapsed().as_secs_f32()
        );
        Ok((mean_err, blind))
    }
}

#[test]
fn tenma_locates_an_object_it_was_not_shown_at() -> Result<()> {
    let (err, blind) = Toy::default().train_and_score()?;
    // Measured (this seed): 0.10 with the grid positions; 0.33 without them at 400 steps
    // (0.08 at 800): the quick profile's stem turns them on for that reason.
    assert!(
        err < 0.5 * blind,
        "the sampled chunks do not follow the square: mean |err| {err} vs {blind} for a blind guess"
    );
    Ok(())
}

#[test]
#[ignore = "a study: run with --ignored and TOY_* settings"]
fn camera_study() -> Result<()> {
    Toy::from_env().train_and_score().map(|_| ())
}
