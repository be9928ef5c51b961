//! Checks every policy runs through: random inputs, gradient coverage, overfitting, checkpoints.

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand::rngs::SmallRng;

use crate::baseline::repeat_samples;
use crate::diffusion::{DdimConfig, DiffusionRecipe, Prediction, Spacing};
use crate::error::Result;
use crate::optim::{LrDecay, OptimConfig, Trainer};
use crate::policy::{ActionHistory, Batch, Camera, LoadablePolicy, ObsWindow, Policy, Prompt};
use crate::rng::randn;

/// Sizes of the random inputs.
#[derive(Debug, Clone, Copy)]
pub struct Sizes {
    pub cameras: usize,
    pub image: usize,
    pub obs_horizon: usize,
    pub action_horizon: usize,
    pub proprio_dim: usize,
    pub action_dim: usize,
    pub vocab: usize,
}

pub fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}

/// `samples` distinct random (observation, prompt, action) triples, each repeated `copies`
/// times, with an action history when h > 1; the last proprio slot is inactive, sample 0's
/// prompt is padded.
pub fn batch(s: &Sizes, samples: usize, copies: usize, seed: u64) -> Result<Batch> {
    let dev = Device::Cpu;
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut one = |shape: &[usize], scale: f64| -> Result<Tensor> {
        let x = randn(&mut rng, [&[samples][..], shape].concat(), &dev)?;
        Ok(Tensor::cat(&vec![(x * scale)?; copies], 0)?)
    };
    let (h, n) = (s.obs_horizon, s.action_horizon);
    let cameras = (0..s.cameras)
        .map(|_| {
            Ok(Camera::Pixels(
                one(&[h, 3, s.image, s.image], 0.25)?.affine(1.0, 0.5)?.clamp(0f32, 1f32)?,
            ))
        })
        .collect::<Result<_>>()?;
    let proprio = one(&[h, s.proprio_dim], 0.5)?;
    let action = one(&[n, s.action_dim], 0.4)?.clamp(-0.9f32, 0.9f32)?;
    let action_history = if h > 1 {
        let action = one(&[h - 1, s.action_dim], 0.4)?.clamp(-0.9f32, 0.9f32)?;
        let pad = Tensor::ones((samples * copies, h - 1), DType::F32, &dev)?;
        Some(ActionHistory { action, pad })
    } else {
        None
    };
    let b = samples * copies;
    let ids: Vec<u32> = (0..b * 3)
        .map(|k| ((k / 3 % samples * 3 + k % 3 + seed as usize) % s.vocab) as u32)
        .collect();
    let mut pmask = vec![1f32; b * 3];
    pmask[2] = 0.0;
    let mut mask = vec![1f32; s.proprio_dim];
    mask[s.proprio_dim - 1] = 0.0;
    Ok(Batch {
        obs: ObsWindow {
            cameras,
            proprio,
            proprio_mask: Tensor::from_vec(mask, s.proprio_dim, &dev)?,
            embodiment: None,
        },
        prompt: Prompt::Tokens {
            ids: Tensor::from_vec(ids, (b, 3), &dev)?,
            mask: Tensor::from_vec(pmask, (b, 3), &dev)?,
        },
        action,
        action_pad: Tensor::ones((b, n), DType::F32, &dev)?,
        action_mask: None,
        action_history,
    })
}

/// The shared recipe the baselines' recipe tests train with: x0 target, timesteps favouring
/// the noisy end, `copies` noisy copies per window.
pub fn recipe(copies: usize) -> DiffusionRecipe {
    DiffusionRecipe {
        train_timesteps: 100,
        timestep_power: 1.5,
        noise_samples: copies,
        sampler: DdimConfig::diffusers(8, Prediction::Sample, Spacing::Leading),
    }
}

/// `b` with every camera's frames replaced by random frozen-encoder tokens [B, h, n, d].
pub fn with_tokens(b: &Batch, n: usize, d: usize, seed: u64) -> Result<Batch> {
    let mut rng = SmallRng::seed_from_u64(seed);
    let (batch, h, _) = b.obs.proprio.dims3()?;
    let mut out = b.clone();
    for cam in &mut out.obs.cameras {
        *cam = Camera::Tokens(randn(&mut rng, (batch, h, n, d), &Device::Cpu)?);
    }
    Ok(out)
}

/// `b` with every window `copies` times in a row.
pub fn repeat_windows(b: &Batch, copies: usize) -> Result<Batch> {
    let r = |t: &Tensor| repeat_samples(t, copies);
    let prompt = match &b.prompt {
        Prompt::Tokens { ids, mask } => Prompt::Tokens { ids: r(ids)?, mask: r(mask)? },
        Prompt::Embeddings { embeddings, mask } => {
            Prompt::Embeddings { embeddings: r(embeddings)?, mask: r(mask)? }
        }
    };
    let cameras = b.obs.cameras.iter().map(|c| {
        Ok(match c {
            Camera::Pixels(p) => Camera::Pixels(r(p)?),
            Camera::Tokens(t) => Camera::Tokens(r(t)?),
        })
    });
    Ok(Batch {
        obs: ObsWindow {
            cameras: cameras.collect::<Result<_>>()?,
            proprio: r(&b.obs.proprio)?,
            proprio_mask: b.obs.proprio_mask.clone(),
            embodiment: b.obs.embodiment,
        },
        prompt,
        action: r(&b.action)?,
        action_pad: r(&b.action_pad)?,
        action_mask: b.action_mask.clone(),
        action_history: match &b.action_history {
            Some(h) => Some(ActionHistory { action: r(&h.action)?, pad: r(&h.pad)? }),
            None => None,
        },
    })
}

/// `with_copies` (recipe with k noisy copies per window) and `plain` (the same weights, one
/// copy) give the same loss and gradients, `with_copies` on `b` and `plain` on `b` with every
/// window repeated k times, both from one generator seed: the copies repeat the conditioning
/// and draw their timesteps and noise as the repeated windows would.
pub fn noise_copies_equal_repeated_windows(
    with_copies: &impl Policy,
    plain: &impl Policy,
    b: &Batch,
    copies: usize,
) -> Result<()> {
    let repeated = repeat_windows(b, copies)?;
    let rng = || SmallRng::seed_from_u64(5);
    let (lk, l1) = (with_copies.loss(b, &mut rng())?, plain.loss(&repeated, &mut rng())?);
    let (vk, v1) = (lk.to_scalar::<f32>()?, l1.to_scalar::<f32>()?);
    assert!((vk - v1).abs() <= 1e-5 * v1.abs(), "{}: {vk} vs {v1}", plain.kind());
    let (gk, g1) = (lk.backward()?, l1.backward()?);
    let other = plain.varmap().data().lock().unwrap();
    for (name, var) in with_copies.varmap().data().lock().unwrap().iter() {
        let (a, b) = (gk.get(var.as_tensor()), g1.get(other[name].as_tensor()));
        let (Some(a), Some(b)) = (a, b) else {
            assert!(a.is_none() && b.is_none(), "{name}: a gradient on one side only");
            continue;
        };
        // The floor: gradients that vanish in exact arithmetic (a key bias under softmax)
        // are rounding noise on both sides.
        let scale = b.abs()?.max_all()?.to_scalar::<f32>()?;
        let diff = max_diff(a, b);
        assert!(
            diff <= 1e-4 * scale + 1e-6,
            "{}: {name}: gradients differ by {diff}",
            plain.kind()
        );
    }
    Ok(())
}

fn opt(lr: f64, steps: usize) -> OptimConfig {
    OptimConfig {
        lr,
        warmup_steps: 0,
        decay: LrDecay::Cosine { total_steps: steps },
        ema_decay: None,
        ..OptimConfig::paper()
    }
}

/// After two updates every variable's gradient is non-zero (a zero-initialised head opens
/// in the first, the zero-initialised gates behind it in the second).
pub fn every_variable_learns(model: &impl Policy, b: &Batch) -> Result<()> {
    let mut trainer = Trainer::new(model.varmap(), opt(1e-2, 1000))?;
    let rng = &mut SmallRng::seed_from_u64(0);
    for _ in 0..2 {
        trainer.step(&model.loss(b, rng)?)?;
    }
    let grads = model.loss(b, rng)?.backward()?;
    let vars = model.varmap().data().lock().unwrap();
    let mut dead: Vec<&String> = vars
        .iter()
        .filter(|(_, v)| {
            grads.get(v.as_tensor()).is_none_or(|g| {
                g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() == 0.0
            })
        })
        .map(|(k, _)| k)
        .collect();
    dead.sort();
    assert!(vars.len() > 20, "{} variables", vars.len());
    assert!(
        dead.is_empty(),
        "{} of {} variables got no gradient: {dead:?}",
        dead.len(),
        vars.len()
    );
    Ok(())
}

/// Trains `steps` on a tiny dataset; the loss must fall `factor`-fold and samples must land
/// nearest their own observation's chunk.
pub fn overfits(
    model: &impl Policy,
    s: &Sizes,
    steps: usize,
    lr: f64,
    factor: f32,
    check_samples: bool,
) -> Result<()> {
    let samples = 3;
    let train = batch(s, samples, 4, 42)?;
    let mut trainer = Trainer::new(model.varmap(), opt(lr, steps))?;
    let start = std::time::Instant::now();
    let rng = &mut SmallRng::seed_from_u64(1);
    let losses: Vec<f32> = (0..steps)
        .map(|_| Ok(trainer.step(&model.loss(&train, rng)?)?.loss))
        .collect::<Result<_>>()?;
    let mean = |x: &[f32]| x.iter().sum::<f32>() / x.len() as f32;
    let k = (steps / 10).max(1);
    let (first, last) = (mean(&losses[..k]), mean(&losses[steps - k..]));
    println!(
        "{}: {} params, {steps} steps in {:.1}s, loss {first:.4} -> {last:.4} ({:.1}x)",
        model.kind(),
        model.num_params(),
        start.elapsed().as_secs_f32(),
        first / last
    );
    assert!(first / last >= factor, "loss fell only {first} -> {last}");
    if !check_samples {
        return Ok(());
    }
    let eval = batch(s, samples, 1, 42)?;
    // The mean of a few samples, so that one unlucky noise draw of a tiny model does not
    // decide; a sample still has to sit near its own chunk rather than between modes.
    let draws = 4;
    let chunks =
        (0..draws).map(|_| model.act(&eval.obs, &eval.prompt)).collect::<Result<Vec<_>>>()?;
    let sampled = Tensor::stack(&chunks, 0)?.mean(0)?;
    for i in 0..samples {
        let row: Vec<f32> = (0..samples)
            .map(|j| {
                Ok((sampled.get(i)? - eval.action.get(j)?)?
                    .abs()?
                    .mean_all()?
                    .to_scalar::<f32>()?)
            })
            .collect::<Result<_>>()?;
        println!("sample {i}: mean |err| to each training chunk {row:?}");
        assert!(
            (0..samples).all(|j| j == i || row[j] > 2.0 * row[i]) && row[i] < 0.2,
            "sample {i} is not near its own chunk"
        );
    }
    Ok(())
}

/// A trained model saved and loaded acts identically; a fresh one does not.
pub fn save_load_round_trip<P: LoadablePolicy>(model: &P, fresh: &P, s: &Sizes) -> Result<()> {
    let b = batch(s, 2, 1, 2)?;
    let mut trainer = Trainer::new(model.varmap(), opt(1e-2, 100))?;
    let rng = &mut SmallRng::seed_from_u64(0);
    for _ in 0..2 {
        trainer.step(&model.loss(&b, rng)?)?;
    }
    let dir = std::env::temp_dir().join(format!("{}-roundtrip-{}", P::KIND, std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    model.save(&dir)?;
    let loaded = P::load_expecting(&dir, &Device::Cpu, model.config())?;
    assert_eq!(loaded.num_params(), model.num_params());
    let act = |m: &P| {
        m.reseed(9);
        m.act(&b.obs, &b.prompt).unwrap()
    };
    assert_eq!(max_diff(&act(model), &act(&loaded)), 0.0);
    assert!(max_diff(&act(model), &act(fresh)) > 1e-5, "training did not change the weights");
    let loss = |m: &P| -> Result<f32> {
        Ok(m.loss(&b, &mut SmallRng::seed_from_u64(3))?.to_scalar::<f32>()?)
    };
    assert_eq!(loss(model)?, loss(&loaded)?);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
