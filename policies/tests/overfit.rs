//! Tenma memorises a tiny synthetic dataset through the public API only: the training loss falls
//! at least 10x within a bounded number of steps and DDIM samples land near the training actions.

use candle_core::{DType, Device, Tensor};
use policies::Result;
use policies::diffusion::Prediction;
use policies::inputs::LanguageInput;
use policies::optim::{LrDecay, OptimConfig, Trainer};
use policies::policy::{Batch, Camera, LoadablePolicy, ObsWindow, Policy, Prompt};
use policies::rng::randn;
use policies::tenma::{Tenma, TenmaConfig, VisionInput};
use rand::SeedableRng;
use rand::rngs::SmallRng;

const SAMPLES: usize = 4;
const STEPS: usize = 1200;

fn config() -> TenmaConfig {
    TenmaConfig {
        dim: 32,
        num_heads: 4,
        encoder_layers: 1,
        decoder_layers: 2,
        mlp_ratio: 2,
        obs_horizon: 2,
        action_horizon: 4,
        proprio_dim: 4,
        action_dim: 3,
        vision: VisionInput::Patch { patch_size: 4 },
        language: LanguageInput::Learned { vocab_size: 8, dim: 8 },
        timestep_freq_dim: 32,
        ..TenmaConfig::paper()
    }
}

/// `SAMPLES` distinct random (observation, prompt, action chunk) triples, each repeated
/// `copies` times.
fn dataset(cfg: &TenmaConfig, copies: usize) -> Result<Batch> {
    let dev = Device::Cpu;
    let (t, n, a, p) = (cfg.obs_horizon, cfg.action_horizon, cfg.action_dim, cfg.proprio_dim);
    let mut rng = SmallRng::seed_from_u64(42);
    let one = |rng: &mut SmallRng, shape: &[usize], scale: f64| -> Result<Tensor> {
        let x = randn(rng, [&[SAMPLES][..], shape].concat(), &dev)?;
        Ok(Tensor::cat(&vec![(x * scale)?; copies], 0)?)
    };
    let pixels = one(&mut rng, &[t, 3, 8, 8], 0.25)?.affine(1.0, 0.5)?.clamp(0f32, 1f32)?;
    let proprio = one(&mut rng, &[t, p], 0.5)?;
    let action = one(&mut rng, &[n, a], 0.4)?.clamp(-0.9f32, 0.9f32)?;
    let b = SAMPLES * copies;
    let ids: Vec<u32> = (0..b * 2).map(|k| ((k / 2) % SAMPLES * 2 + k % 2) as u32).collect();
    Ok(Batch {
        obs: ObsWindow {
            cameras: vec![Camera::Pixels(pixels)],
            proprio,
            proprio_mask: Tensor::ones(p, DType::F32, &dev)?,
            embodiment: None,
        },
        prompt: Prompt::Tokens {
            ids: Tensor::from_vec(ids, (b, 2), &dev)?,
            mask: Tensor::ones((b, 2), DType::F32, &dev)?,
        },
        action,
        action_pad: Tensor::ones((b, n), DType::F32, &dev)?,
        action_mask: None,
        action_history: None,
    })
}

#[test]
fn tenma_overfits_a_tiny_dataset() -> Result<()> {
    overfits(Prediction::Epsilon)
}

#[test]
fn tenma_predicting_x0_overfits_a_tiny_dataset() -> Result<()> {
    overfits(Prediction::Sample)
}

fn overfits(prediction: Prediction) -> Result<()> {
    let steps = STEPS;
    let mut cfg = config();
    cfg.sampler.prediction = prediction;
    let model = Tenma::new(cfg, &Device::Cpu)?;
    let train = dataset(&cfg, 4)?;
    let opt = OptimConfig {
        lr: 2e-3,
        warmup_steps: 20,
        decay: LrDecay::Cosine { total_steps: steps },
        ema_decay: None,
        ..OptimConfig::paper()
    };
    let mut trainer = Trainer::new(model.varmap(), opt)?;
    let start = std::time::Instant::now();
    let rng = &mut SmallRng::seed_from_u64(0);
    let losses: Vec<f32> = (0..steps)
        .map(|_| Ok(trainer.step(&model.loss(&train, rng)?)?.loss))
        .collect::<Result<_>>()?;
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len() as f32;
    let (first, last) = (mean(&losses[..20]), mean(&losses[steps - 20..]));
    println!(
        "params {}, {steps} steps in {:.1}s; loss first 20 {first:.4}, last 20 {last:.4}, ratio {:.1}",
        model.num_params(),
        start.elapsed().as_secs_f32(),
        first / last
    );
    assert!(first / last >= 10.0, "loss fell only {first} -> {last}");

    let eval = dataset(&cfg, 1)?;
    let sampled = model.act(&eval.obs, &eval.prompt)?;
    // Each sample must be nearest to its own observation's chunk, not to another mode.
    for i in 0..SAMPLES {
        let dist = |j: usize| -> Result<f32> {
            Ok((sampled.get(i)? - eval.action.get(j)?)?.abs()?.mean_all()?.to_scalar::<f32>()?)
        };
        let row: Vec<f32> = (0..SAMPLES).map(dist).collect::<Result<_>>()?;
        println!("sample {i}: mean |err| to each training chunk {row:?}");
        assert!(
            (0..SAMPLES).all(|j| j == i || row[j] > 2.0 * row[i]),
            "sample {i} is not nearest its own chunk"
        );
    }
    let err = (sampled - &eval.action)?.abs()?;
    let (mean_err, max_err) =
        (err.mean_all()?.to_scalar::<f32>()?, err.max_all()?.to_scalar::<f32>()?);
    println!("DDIM (7 steps) vs training actions: mean |err| {mean_err:.4}, max {max_err:.4}");
    assert!(mean_err < 0.1 && max_err < 0.35, "samples are far from the training actions");
    Ok(())
}
