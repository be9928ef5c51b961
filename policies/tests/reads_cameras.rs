//! Tenma reads where an object is from its camera alone: every window has the same
//! proprioception and prompt, a camera shows one bright square on a dark table, and the action
//! chunk is the square's horizontal position. After training on a few positions the sampled
//! chunks must follow the square at positions it was never shown, which a policy that ignores
//! its camera (or only memorises its training images) cannot do.
//!
//! The model is the quick profile's kind at toy size: the patch stem with 2-D grid positions,
//! x0 prediction, two noisy copies per window.

use candle_core::{DType, Device, Tensor};
use policies::Result;
use policies::diffusion::Prediction;
use policies::policy::{Batch, Camera, LoadablePolicy, ObsWindow, Policy, Prompt};
use policies::tenma::{EncoderAttention, LanguageInput, Tenma, TenmaConfig, VisionInput};
use policies::train::{LrDecay, OptimConfig, Trainer};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

const IMAGE: usize = 32;
const SQUARE: usize = 4;
const STEPS: usize = 400;

fn config() -> TenmaConfig {
    let mut cfg = TenmaConfig {
        dim: 32,
        num_heads: 4,
        encoder_layers: 2,
        decoder_layers: 2,
        mlp_ratio: 2,
        obs_horizon: 2,
        action_horizon: 4,
        proprio_dim: 4,
        action_dim: 2,
        vision: VisionInput::Stem { patch_size: 8, width: 8, keypoints: 0, grid_positions: true },
        language: LanguageInput::Learned { vocab_size: 4, dim: 8 },
        encoder_attention: EncoderAttention::Factorized,
        noise_samples: 2,
        ..TenmaConfig::paper()
    };
    cfg.sampler.prediction = Prediction::Sample;
    cfg
}

/// Windows whose camera shows the square with its left edge at column `x`, in both frames;
/// the target chunk is x mapped to [-0.8, 0.8] in every step and dimension.
fn windows(cfg: &TenmaConfig, xs: &[usize]) -> Result<Batch> {
    let dev = Device::Cpu;
    let (b, h, n, a) = (xs.len(), cfg.obs_horizon, cfg.action_horizon, cfg.action_dim);
    let plane = IMAGE * IMAGE;
    let mut pixels = vec![0.1f32; b * h * 3 * plane];
    for (i, &x) in xs.iter().enumerate() {
        for k in 0..h {
            for c in 0..3 {
                let base = ((i * h + k) * 3 + c) * plane;
                for y in 12..12 + SQUARE {
                    for dx in 0..SQUARE {
                        pixels[base + y * IMAGE + x + dx] = 0.9;
                    }
                }
            }
        }
    }
    let target = |x: usize| -0.8 + 1.6 * x as f32 / (IMAGE - SQUARE) as f32;
    let action: Vec<f32> = xs.iter().flat_map(|&x| vec![target(x); n * a]).collect();
    Ok(Batch {
        obs: ObsWindow {
            cameras: vec![Camera::Pixels(Tensor::from_vec(pixels, (b, h, 3, IMAGE, IMAGE), &dev)?)],
            proprio: Tensor::zeros((b, h, cfg.proprio_dim), DType::F32, &dev)?,
            proprio_mask: Tensor::ones(cfg.proprio_dim, DType::F32, &dev)?,
        },
        prompt: Prompt::Tokens {
            ids: Tensor::zeros((b, 2), DType::U32, &dev)?,
            mask: Tensor::ones((b, 2), DType::F32, &dev)?,
        },
        action: Tensor::from_vec(action, (b, n, a), &dev)?,
        action_pad: Tensor::ones((b, n), DType::F32, &dev)?,
        action_mask: None,
    })
}

#[test]
fn tenma_locates_an_object_it_was_not_shown_at() -> Result<()> {
    let cfg = config();
    let model = Tenma::new(cfg, &Device::Cpu)?;
    // Even columns for training, odd ones held out.
    let train: Vec<usize> = (0..=IMAGE - SQUARE).step_by(2).collect();
    let held_out: Vec<usize> = (1..IMAGE - SQUARE).step_by(4).collect();
    let opt = OptimConfig {
        lr: 2e-3,
        warmup_steps: 20,
        decay: LrDecay::Cosine { total_steps: STEPS },
        ema_decay: None,
        ..OptimConfig::paper()
    };
    let mut trainer = Trainer::new(model.varmap(), opt)?;
    let rng = &mut SmallRng::seed_from_u64(0);
    let start = std::time::Instant::now();
    for step in 0..STEPS {
        let xs: Vec<usize> = (0..16).map(|_| train[rng.random_range(0..train.len())]).collect();
        let loss = trainer.step(&model.loss(&windows(&cfg, &xs)?, rng)?)?.loss;
        if step % 100 == 0 {
            println!("step {step}: loss {loss:.4}");
        }
    }
    let eval = windows(&cfg, &held_out)?;
    model.reseed(1);
    let got = model.act(&eval.obs, &eval.prompt)?.mean((1, 2))?.to_vec1::<f32>()?;
    let want = eval.action.mean((1, 2))?.to_vec1::<f32>()?;
    let err: Vec<f32> = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).collect();
    let spread = want.iter().map(|w| w.abs()).sum::<f32>() / want.len() as f32;
    let mean_err = err.iter().sum::<f32>() / err.len() as f32;
    println!(
        "{} params, {STEPS} steps in {:.1}s; held-out x {held_out:?}: want {want:?}, got {got:?}; mean |err| {mean_err:.3} (predicting 0: {spread:.3})",
        model.num_params(),
        start.elapsed().as_secs_f32()
    );
    // Measured (this seed): 0.10 with the grid positions; 0.33 without them at 400 steps
    // (0.08 at 800): the quick profile's stem turns them on for that reason.
    assert!(mean_err < 0.5 * spread, "the sampled chunks do not follow the square: mean |err| {mean_err} vs {spread} for a blind guess");
    Ok(())
}
