//! The training loop: one multi-task, language-conditioned model over every task of the
//! experiment, AdamW with warmup and an EMA, checkpoints every K steps, resume from the latest,
//! and a stop naming the step when the loss or the gradient stops being finite.
//!
//! Each step's batch, prompts and diffusion noise follow from (seed, step) alone, and checkpoints
//! keep the optimizer's moments, so a resumed run takes the same steps as an uninterrupted one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use policies::inputs::{FrozenEncoder, LanguageInput};
use policies::optim::{LrDecay, OptimConfig, Trainer};
use policies::tenma::TenmaConfig;
use policies::zoo::{BoxedPolicy, PolicyConfig};
use rand::SeedableRng;
use rand::rngs::SmallRng;
use serde_json::json;

use super::checkpoint::{self, LogRow, Snapshot, TrainState};
use super::config::{Experiment, LrSchedule};
use super::dataset::{self, Dataset};
use super::features::{
    self, Dinov2Small, EfficientNetLite0Encoder, EncoderSpec, FeatureCache, FrozenImageEncoder,
};
use super::fit::{self, FitError};
use super::language::{self, PromptEncoder};
use crate::fsutil::write_atomic;
use crate::provenance::Revision;

/// What a call to [`train`] did.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// The step training started from (0, or the resumed checkpoint's).
    pub start_step: usize,
    pub steps: usize,
    pub final_dir: PathBuf,
    pub log: Vec<LogRow>,
    /// Wall time of this call's steps, checkpoints included.
    pub loop_seconds: f64,
    /// The final EMA weights' sampled chunks against demonstrated ones.
    pub fit: FitError,
}

/// The resolved model configuration of `policy`: the profile's sizes with the experiment's
/// changes and seed, and in a controlled comparison the shared frozen-encoder tokens and
/// diffusion recipe.
pub fn model_config(exp: &Experiment, policy: &str) -> Result<PolicyConfig> {
    let cfg = exp.policy_config(policy)?.with_seed(exp.config.seed);
    Ok(match exp.config.controlled {
        Some(c) => {
            let cfg =
                cfg.with_controlled_vision(c.encoder, c.encoder.token_dim(), c.tokens_per_camera);
            match c.recipe {
                Some(recipe) => cfg.with_recipe(recipe),
                None => cfg,
            }
        }
        None => cfg,
    })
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

fn optim_config(exp: &Experiment) -> OptimConfig {
    let t = &exp.config.train;
    OptimConfig {
        lr: t.lr,
        beta1: t.beta1,
        beta2: t.beta2,
        ema_power: t.ema_power,
        warmup_steps: t.warmup_steps,
        weight_decay: t.weight_decay,
        grad_clip: t.grad_clip,
        ema_decay: Some(t.ema_decay),
        decay: match t.lr_schedule {
            LrSchedule::Constant => LrDecay::Constant,
            LrSchedule::Cosine => LrDecay::Cosine { total_steps: t.steps },
        },
        ..OptimConfig::paper()
    }
}

/// FNV-1a 64 of everything that shapes the run except how long it runs, so a longer `--steps`
/// resumes but another model, data selection or schedule does not.
pub fn config_hash(exp: &Experiment, policy: &str, model: &PolicyConfig) -> String {
    let c = &exp.config;
    let mut demos = json!(c.demos);
    // Only when changed from the default, and the train options below only when on, so runs
    // started before the option existed still resume.
    if c.demos.reset_joint_noise == tasks::EnvConfig::default().initial_joint_noise {
        demos.as_object_mut().map(|d| d.remove("reset_joint_noise"));
    }
    let mut doc = json!({
        "policy": policy, "model": model.config_json(), "optim": optim_config(exp), "batch_size": c.train.batch_size,
        "tasks": c.tasks, "demos": demos, "seed": c.seed,
    });
    if c.train.proprio_dropout > 0.0 {
        doc["proprio_dropout"] = json!(c.train.proprio_dropout);
    }
    if c.train.proprio_noise > 0.0 {
        doc["proprio_noise"] = json!(c.train.proprio_noise);
    }
    if c.train.image_shift > 0 {
        doc["image_shift"] = json!(c.train.image_shift);
    }
    if c.train.first_frames > 0.0 {
        doc["first_frames"] = json!(c.train.first_frames);
    }
    if !c.train.task_weights.is_empty() {
        doc["task_weights"] = json!(c.train.task_weights);
    }
    if c.train.shards > 1 {
        doc["shards"] = json!(c.train.shards);
    }
    fnv_hex(&doc.to_string())
}

/// 64-bit FNV-1a of `text`, as 16 hex digits: stable across Rust versions, unlike `Hasher`s.
fn fnv_hex(text: &str) -> String {
    let hash = text
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3));
    format!("{hash:016x}")
}

/// The configuration hash of a run of `stage`: the pretraining run's also names its corpus size,
/// a fine-tune's the pretraining checkpoint it starts from (whose model must be this one).
fn stage_hash(
    base: String,
    exp: &Experiment,
    stage: Stage,
    model_cfg: &PolicyConfig,
) -> Result<String> {
    let extra = match stage {
        Stage::Scratch => return Ok(base),
        Stage::Pretrain => {
            json!({ "stage": "pretrain", "corpus_episodes": exp.config.pretraining.as_ref().map(|p| p.episodes) })
        }
        Stage::FineTune { from } => {
            let pretrained = policies::zoo::checkpoint_config(from)
                .with_context(|| format!("the pretrained checkpoint {}", from.display()))?;
            if pretrained.config_json() != model_cfg.config_json() {
                bail!(
                    "{}: the pretrained model's configuration differs from the one to fine-tune",
                    from.display()
                );
            }
            json!({ "stage": "fine_tune", "from": checkpoint::read(from)?.state.config_hash })
        }
    };
    Ok(fnv_hex(&format!("{base}{extra}")))
}

/// The diffusion noise of shard `i` of the step whose seed is `seed` (shard 0: `seed` itself).
fn shard_seed(seed: u64, i: usize) -> u64 {
    seed ^ (i as u64).wrapping_mul(0xd1b5_4a32_d192_ed03)
}

/// Step `k`'s random stream (batch, prompts, diffusion noise).
fn step_seed(seed: u64, step: usize) -> u64 {
    seed ^ (step as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

fn finite(step: usize, what: &str, value: f32) -> Result<()> {
    if !value.is_finite() {
        bail!(
            "training diverged: {what} is {value} at step {step}; the last good checkpoint is the latest under checkpoints/"
        );
    }
    Ok(())
}

/// Where a training run's episodes come from and where its weights start: the
/// cross-embodiment curriculum is a [`Stage::Pretrain`] run, then a [`Stage::FineTune`] one.
#[derive(Debug, Clone, Copy)]
pub enum Stage<'a> {
    /// The experiment's tasks, from freshly initialised weights.
    Scratch,
    /// The pretraining corpus (`[pretraining]`; the demos folder given is the corpus's), from
    /// freshly initialised weights; run it with [`Experiment::pretraining_stage`].
    Pretrain,
    /// The experiment's tasks, from the EMA weights of the pretraining run's checkpoint here.
    FineTune { from: &'a Path },
}

/// Trains `policy` of the experiment on the episodes in `demos`, into `out`, with its training
/// settings ([`Experiment::train_config`]); `steps` overrides the config's step count.
pub fn train(
    exp: &Experiment,
    policy: &str,
    demos: &Path,
    out: &Path,
    steps: Option<usize>,
    stage: Stage,
) -> Result<Outcome> {
    let exp = &exp.for_policy(policy)?;
    let model_cfg = model_config(exp, policy)?;
    let encoder = frozen_encoder_of(&model_cfg)?;
    train_with(exp, policy, &model_cfg, demos, out, steps, encoder.as_deref(), stage)
}

/// [`train`] with the model configuration and the frozen image encoder given (the one token
/// inputs need, else `None`). The encoder's tokens are cached under `<demos>/features/`.
pub fn train_with(
    exp: &Experiment,
    policy: &str,
    model_cfg: &PolicyConfig,
    demos: &Path,
    out: &Path,
    steps: Option<usize>,
    encoder: Option<&dyn FrozenImageEncoder>,
    stage: Stage,
) -> Result<Outcome> {
    if !exp.config.policies.iter().any(|p| p == policy) {
        bail!(
            "{}: policy '{policy}' is not in policies = {:?}",
            exp.path.display(),
            exp.config.policies
        );
    }
    let c = &exp.config;
    let total = steps.unwrap_or(c.train.steps);
    let (language, patch_size) = inputs_of(model_cfg);
    let dev = Device::Cpu;
    let prompts = PromptEncoder::for_model(language, &dev)?;
    let mut data = match stage {
        Stage::Pretrain => {
            let p = c.pretraining.as_ref().with_context(|| {
                format!("{}: pretraining needs a [pretraining] table", exp.path.display())
            })?;
            Dataset::load_corpus(demos, 0..p.episodes)?
        }
        Stage::Scratch | Stage::FineTune { .. } => {
            Dataset::load(demos, &c.demos.seeds_of(&c.tasks), c.train.stats_scope)?
                .with_task_weights(&c.train.task_weights)?
        }
    };
    let (w, h) = data.image_size();
    if (w, h) != (c.demos.image_size, c.demos.image_size) {
        bail!(
            "{}: images are {w}x{h}, the experiment's demos.image_size is {}",
            demos.display(),
            c.demos.image_size
        );
    }
    if let Some(p) = patch_size
        && w % p != 0
    {
        bail!("{w}x{h} images do not split into the model's {p}-pixel patches");
    }
    let vision = match (model_cfg.token_dim(), encoder) {
        (Some(dim), Some(enc)) => {
            let cache = demos.join(features::DIR);
            data.attach_tokens(&FeatureCache::new(&cache, enc))
                .with_context(|| format!("frozen-encoder tokens under {}", cache.display()))?;
            match data.token_dim() {
                Some(d) if d != dim => bail!(
                    "{} gives {d}-wide tokens; the model's vision.dim is {dim}",
                    enc.spec().name
                ),
                _ => Some(enc.spec().clone()),
            }
        }
        (Some(_), None) => {
            bail!("policy '{policy}' takes frozen image-encoder tokens, but no encoder was given")
        }
        (None, _) => None,
    };
    let counts: Vec<String> = data.task_counts().iter().map(|(t, n)| format!("{t} {n}")).collect();
    tracing::info!(
        "dataset: {} episodes ({}), {} windows, {w}x{h} images",
        data.num_episodes(),
        counts.join(", "),
        data.num_windows()
    );

    let hash = stage_hash(config_hash(exp, policy, model_cfg), exp, stage, model_cfg)?;
    let model = model_cfg.build(&dev)?;
    let optim = optim_config(exp);
    let (mut state, mut log, mut trainer) = match checkpoint::latest(out)? {
        Some((step, dir)) => {
            let restored = checkpoint::read(&dir)?;
            if restored.state.config_hash != hash {
                bail!(
                    "{} was trained with another configuration (hash {}, now {hash}): use another --out or remove it",
                    dir.display(),
                    restored.state.config_hash
                );
            }
            if step > total {
                bail!(
                    "{} is past the requested {total} steps: use another --out or more --steps",
                    dir.display()
                );
            }
            if !language::read_spec(&dir)?.same_encoding(prompts.spec()) {
                bail!(
                    "{}: prompts were encoded differently (language.json differs)",
                    dir.display()
                );
            }
            if EncoderSpec::read(&dir)? != vision {
                bail!(
                    "{}: the cameras were encoded differently ({} differs)",
                    dir.display(),
                    features::FILE
                );
            }
            if &restored.standardizer != data.standardizer() {
                bail!(
                    "{}: the demonstrations changed since this checkpoint (standardizer statistics differ)",
                    dir.display()
                );
            }
            // The EMA starts from the checkpoint's EMA weights, then the live weights go in.
            checkpoint::load_ema(&dir, model.as_ref())?;
            let mut trainer = Trainer::new(model.varmap(), optim)?;
            checkpoint::load_live(&dir, model.as_ref())?;
            let mut state = restored.state;
            match checkpoint::read_optimizer(&dir)? {
                Some(moments) => trainer
                    .restore_optimizer(step, &moments)
                    .with_context(|| format!("resuming from {}", dir.display()))?,
                None if step < total => {
                    tracing::warn!(
                        "{} holds no optimizer state (an older checkpoint): AdamW and the lr warmup restart",
                        dir.display()
                    )
                }
                None => {}
            }
            if step < total {
                tracing::info!("resuming from {} at step {step}", dir.display());
                state.resumed_at.push(step);
                state.revision = Some(Revision::current().to_string());
            }
            (state, restored.log, trainer)
        }
        None => {
            if let Stage::FineTune { from } = stage {
                checkpoint::load_ema(from, model.as_ref())?;
                tracing::info!(
                    "{policy}: fine-tuning from the pretrained weights of {}",
                    from.display()
                );
            }
            let state = TrainState {
                step: 0,
                config_hash: hash,
                policy: policy.into(),
                profile: exp.profile.clone(),
                resumed_at: vec![],
                revision: Some(Revision::current().to_string()),
            };
            (state, vec![], Trainer::new(model.varmap(), optim)?)
        }
    };
    let start = state.step;
    tracing::info!(
        "{policy} ({} trainable parameters): steps {start}..{total}, batch {}",
        model.num_params(),
        c.train.batch_size
    );

    let bar = ProgressBar::new(total as u64).with_style(
        ProgressStyle::with_template(
            "train {prefix} [{bar:30}] {pos}/{len} {elapsed} eta {eta} {msg}",
        )
        .expect("valid template"),
    );
    bar.set_prefix(policy.to_string());
    bar.set_position(start as u64);
    let (oh, an, b) = (model_cfg.obs_horizon(), model_cfg.action_horizon(), c.train.batch_size);
    let noise_scales: BTreeMap<String, Vec<f32>> = data
        .initial_state_spread()
        .into_iter()
        .map(|(key, spread)| {
            (key, spread.iter().map(|s| s * c.train.proprio_noise as f32).collect())
        })
        .collect();
    if c.train.proprio_noise > 0.0 {
        for (key, scale) in &noise_scales {
            let fmt: Vec<String> = scale.iter().map(|s| format!("{s:.3}")).collect();
            tracing::info!(
                "proprio noise per canonical slot of {key} (standardized units): [{}]",
                fmt.join(", ")
            );
        }
    }
    let mut smoothed: Option<f32> = None;
    let loop_start = Instant::now();
    for step in start + 1..=total {
        let t0 = Instant::now();
        let seed = step_seed(c.seed, step);
        let mut rng = SmallRng::seed_from_u64(seed);
        let samples = data.sample(&mut rng, b, c.train.first_frames);
        // Shard 0's noise comes from the step's seed: with one shard a step is what it was
        // before sharding existed.
        let shards = samples
            .chunks(b / c.train.shards)
            .enumerate()
            .map(|(i, part)| {
                let mut batch = data.batch(part, oh, an, &prompts, &dev)?;
                if c.train.proprio_dropout > 0.0 {
                    dataset::hide_proprio(&mut batch, c.train.proprio_dropout, &mut rng)?;
                }
                if c.train.proprio_noise > 0.0 {
                    let scale: Vec<f32> = part
                        .iter()
                        .flat_map(|&s| noise_scales[&data.stats_key_of(s)].iter().copied())
                        .collect();
                    dataset::jitter_proprio(&mut batch, &scale, &mut rng)?;
                }
                if c.train.image_shift > 0 {
                    dataset::shift_images(&mut batch, c.train.image_shift, &mut rng)?;
                }
                Ok((batch, shard_seed(seed, i)))
            })
            .collect::<Result<Vec<_>>>()?;
        let (loss, grads) = trainer
            .sharded_gradients(shards.len(), |i| {
                model.loss(&shards[i].0, &mut SmallRng::seed_from_u64(shards[i].1))
            })
            .with_context(|| format!("step {step}"))?;
        finite(step, "the loss", loss)?;
        let stats = trainer.apply(grads, loss).with_context(|| format!("step {step}"))?;
        finite(step, "the gradient norm", stats.grad_norm)?;
        let samples_per_s = b as f64 / t0.elapsed().as_secs_f64();
        log.push(LogRow {
            step,
            loss: stats.loss,
            grad_norm: stats.grad_norm,
            lr: stats.lr,
            samples_per_s,
        });
        let s = smoothed.map_or(stats.loss, |m| 0.9 * m + 0.1 * stats.loss);
        smoothed = Some(s);
        bar.set_position(step as u64);
        bar.set_message(format!("loss {s:.4} | {samples_per_s:.1} samples/s"));
        // Without a terminal the bar is hidden: say where training is every twentieth.
        if bar.is_hidden() && step % (total / 20).max(1) == 0 {
            tracing::info!(
                "train {policy} {step}/{total} ({:.0?}, eta {:.0?}): {}",
                bar.elapsed(),
                bar.eta(),
                bar.message()
            );
        }
        state.step = step;
        if step % c.train.checkpoint_every == 0 || step == total {
            let dir = checkpoint::step_dir(out, step);
            write_snapshot(&dir, &model, &trainer, &data, &prompts, vision.as_ref(), &state, &log)?;
            bar.suspend(|| {
                tracing::info!(
                    "step {step}: loss {:.4} (smoothed {s:.4}), checkpoint {}",
                    stats.loss,
                    dir.display()
                )
            });
        }
    }
    bar.finish_and_clear();
    let loop_seconds = loop_start.elapsed().as_secs_f64();
    let final_dir = out.join("final");
    write_snapshot(&final_dir, &model, &trainer, &data, &prompts, vision.as_ref(), &state, &log)?;
    write_atomic(&out.join(checkpoint::LOG_FILE), checkpoint::log_csv(&log).as_bytes())?;
    // Scored with the EMA weights, as evaluation will use them.
    trainer.ema().context("the trainer keeps an EMA")?.weights().apply(model.varmap())?;
    model.reseed(c.seed);
    let fit = fit::fit_error(model.as_ref(), &data, &prompts, oh, an, c.seed)?;
    Ok(Outcome { start_step: start, steps: total, final_dir, log, loop_seconds, fit })
}

fn write_snapshot(
    dir: &Path,
    model: &BoxedPolicy,
    trainer: &Trainer,
    data: &Dataset,
    prompts: &PromptEncoder,
    vision: Option<&EncoderSpec>,
    state: &TrainState,
    log: &[LogRow],
) -> Result<()> {
    let ema = trainer.ema().context("the trainer keeps an EMA")?.weights();
    let (_, optimizer) = trainer.optimizer_state()?;
    let snap = Snapshot {
        policy: model.as_ref(),
        ema,
        optimizer: &optimizer,
        standardizer: data.standardizer(),
        prompts,
        vision,
        state,
        log,
    };
    checkpoint::write(dir, &snap).with_context(|| format!("writing checkpoint {}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::checkpoint::latest;
    use policies::tenma::VisionInput;
    use tasks::task::{TaskName, Variant};

    #[test]
    fn a_cosine_schedule_reaches_zero_at_the_configured_steps() -> Result<()> {
        let mut exp = Experiment::load("smoke")?;
        let t = &mut exp.config.train;
        (t.lr_schedule, t.steps, t.warmup_steps) = (LrSchedule::Cosine, 110, 10);
        let (lr, optim) = (t.lr, optim_config(&exp));
        assert_eq!(optim.lr_at(9), lr);
        assert!((optim.lr_at(60) - lr / 2.0).abs() < 1e-12, "{}", optim.lr_at(60));
        assert!(optim.lr_at(110) < 1e-15);
        exp.config.train.lr_schedule = LrSchedule::Constant;
        assert_eq!(optim_config(&exp).lr_at(110), lr);
        Ok(())
    }

    #[test]
    fn the_hash_ignores_the_run_length_but_not_the_scene() -> Result<()> {
        let mut exp = Experiment::load("smoke")?;
        let model = exp.policy_config("tenma")?;
        let base = config_hash(&exp, "tenma", &model);
        // Smoke's schedule is constant; a cosine one ends at train.steps, so there the length is
        // part of the schedule.
        exp.config.train.steps += 100;
        assert_eq!(config_hash(&exp, "tenma", &model), base, "a longer run resumes");
        exp.config.demos.reset_joint_noise = 0.03;
        let reset = config_hash(&exp, "tenma", &model);
        assert_ne!(reset, base, "demos from another reset do not");
        let mut cam = tasks::SceneParams::default().high_camera;
        cam.fovy /= 2.0;
        exp.config.demos.high_camera = Some(cam);
        assert_ne!(
            config_hash(&exp, "tenma", &model),
            reset,
            "nor demos seen through another camera"
        );
        Ok(())
    }

    #[test]
    fn divergence_names_the_step() {
        assert!(finite(3, "the loss", 0.5).is_ok());
        let msg = finite(17, "the loss", f32::NAN).unwrap_err().to_string();
        assert!(msg.contains("NaN at step 17"), "{msg}");
        assert!(
            finite(2, "the gradient norm", f32::INFINITY)
                .unwrap_err()
                .to_string()
                .contains("inf at step 2")
        );
    }

    /// The controlled comparison: every policy, configured by the experiment, takes the same
    /// pooled frozen-encoder tokens in place of its own image encoder, and trains on them.
    #[test]
    fn controlled_policies_see_only_the_shared_tokens() -> Result<()> {
        use crate::train::config::ControlledConfig;
        use candle_core::Tensor;
        use policies::policy::{Batch, Camera, ObsWindow};
        use policies::standardizer::NUM_SLOTS;
        let mut exp = Experiment::load("smoke")?;
        let dev = Device::Cpu;
        for name in policies::zoo::POLICIES {
            let own = crate::profiles::policy_config(name, "smoke")?;
            assert_eq!((own.token_dim(), own.frozen_encoder()), (None, None), "{name}");
            // Every policy gets the encoder the experiment names, DINOv2-S unless it names one.
            for (encoder, dim) in
                [(FrozenEncoder::Dinov2Small, 384), (FrozenEncoder::EfficientnetLite0, 112)]
            {
                exp.config.controlled =
                    Some(ControlledConfig { tokens_per_camera: 2, encoder, recipe: None });
                let cfg = model_config(&exp, name)?;
                assert_eq!(
                    (cfg.token_dim(), cfg.frozen_encoder()),
                    (Some(dim), Some(encoder)),
                    "{name}"
                );
            }
            // Shared tokens 6 wide, 4 per frame (a 2x2 grid) pooled to 1, for the four cameras.
            let cfg = own.with_controlled_vision(FrozenEncoder::Dinov2Small, 6, 1).with_seed(1);
            let model = cfg.build(&dev)?;
            let names: Vec<String> =
                model.varmap().data().lock().unwrap().keys().cloned().collect();
            assert!(
                !names.iter().any(|n| [
                    "backbone",
                    "stem",
                    "conv",
                    "vision_proj",
                    "pool.",
                    "layer1"
                ]
                .iter()
                .any(|k| n.contains(k))),
                "{name} kept image-encoder weights: {names:?}"
            );
            let (b, h, n) = (2, cfg.obs_horizon(), cfg.action_horizon());
            let tokens = || Tensor::randn(0f32, 1.0, (b, h, 4, 6), &dev);
            let obs = ObsWindow {
                cameras: (0..4).map(|_| Ok(Camera::Tokens(tokens()?))).collect::<Result<_>>()?,
                proprio: Tensor::randn(0f32, 1.0, (b, h, NUM_SLOTS), &dev)?,
                proprio_mask: Tensor::ones(NUM_SLOTS, candle_core::DType::F32, &dev)?,
                embodiment: None,
            };
            let prompt = PromptEncoder::for_model(language_of(&cfg), &dev)?
                .encode(&["pick up the cup", "pour the beans"], &dev)?;
            let batch = Batch {
                obs,
                prompt,
                action: Tensor::randn(0f32, 1.0, (b, n, NUM_SLOTS), &dev)?,
                action_pad: Tensor::ones((b, n), candle_core::DType::F32, &dev)?,
                action_mask: None,
                action_history: None,
            };
            let loss = model.loss(&batch, &mut SmallRng::seed_from_u64(3))?;
            let grads = loss.backward()?;
            let vars = model.varmap().data().lock().unwrap();
            let missing: Vec<&String> = vars
                .iter()
                .filter(|(_, v)| grads.get(v.as_tensor()).is_none())
                .map(|(k, _)| k)
                .collect();
            assert!(missing.is_empty(), "{name}: no gradient for {missing:?}");
            drop(vars);
            assert_eq!(model.act(&batch.obs, &batch.prompt)?.dims(), &[b, n, NUM_SLOTS], "{name}");
            // Pixels are refused, naming what the model expects.
            let px =
                Camera::Pixels(Tensor::zeros((b, h, 3, 32, 32), candle_core::DType::F32, &dev)?);
            let pixels = ObsWindow { cameras: vec![px; 4], ..batch.obs.clone() };
            assert!(model.act(&pixels, &batch.prompt).is_err(), "{name} took pixels");
        }
        Ok(())
    }

    /// A policy on frozen-encoder tokens: training fills the cache once and reuses it, the
    /// checkpoint names the encoder, and the policy acts from live frames through the same
    /// encoder, encoding only the frames it plans from.
    #[test]
    fn trains_on_cached_tokens_and_acts_through_the_encoder() -> Result<()> {
        use crate::eval::controller::PolicyController;
        use crate::train::features::tests::PoolEncoder;
        use std::sync::atomic::Ordering;
        let root = std::env::temp_dir().join(format!("tenma-train-tokens-{}", std::process::id()));
        let (demos, exp) = pick_cup_smoke(&root)?;
        let PolicyConfig::Tenma(base) = model_config(&exp, "tenma")? else { unreachable!("tenma") };
        let cfg = PolicyConfig::Tenma(TenmaConfig {
            vision: VisionInput::Tokens {
                dim: 3,
                per_camera: None,
                encoder: FrozenEncoder::Dinov2Small,
            },
            ..base
        });
        let encoder = PoolEncoder::new(1.0);
        let frames: usize = std::fs::read_dir(&demos)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .map(|p| crate::dataset::read_episode(&p).map(|r| r.frames.len()))
            .sum::<Result<usize>>()?;

        let run = root.join("run");
        train_with(&exp, "tenma", &cfg, &demos, &run, Some(2), Some(&encoder), Stage::Scratch)?;
        let calls = encoder.calls.load(Ordering::SeqCst);
        assert!(
            calls > 0 && calls <= (frames * 4).div_ceil(32) + 2,
            "{calls} encoder calls for {frames} frames"
        );
        assert_eq!(EncoderSpec::read(&run.join("final"))?.as_ref(), Some(encoder.spec()));
        // A second run reads the cache instead of encoding again.
        train_with(
            &exp,
            "tenma",
            &cfg,
            &demos,
            &root.join("again"),
            Some(1),
            Some(&encoder),
            Stage::Scratch,
        )?;
        assert_eq!(encoder.calls.load(Ordering::SeqCst), calls, "the cache was not reused");
        // Resuming with another encoder's tokens is refused.
        let other = PoolEncoder::new(2.0);
        let err =
            train_with(&exp, "tenma", &cfg, &demos, &run, Some(3), Some(&other), Stage::Scratch)
                .unwrap_err();
        assert!(format!("{err:#}").contains("encoded differently"), "{err:#}");

        let model = cfg.load(&run.join("final"), &Device::Cpu)?;
        let stats = checkpoint::read(&run.join("final"))?
            .standardizer
            .for_task(crate::train::embodiment::EMBODIMENT, TaskName::PickCup.name())?
            .clone();
        let prompts = PromptEncoder::for_model(language_of(&cfg), &Device::Cpu)?;
        let execute = exp.config.eval.execute_steps;
        let mut ctl = PolicyController::new(
            model.as_ref(),
            &stats,
            &prompts,
            Some(&encoder),
            cfg.obs_horizon(),
            execute,
        );
        let env_cfg = tasks::EnvConfig::with_image_size(32);
        let mut env = tasks::task::TaskEnv::new(
            TaskName::PickCup,
            Variant::InDistribution,
            env_cfg,
            tasks::task::Catalog::builtin(),
        )?;
        let before = encoder.calls.load(Ordering::SeqCst);
        let ended = crate::eval::rollout(&mut env, &mut ctl, 7, None)?;
        let (_, replans) = crate::eval::controller::Controller::inference(&ctl);
        let encoded = encoder.calls.load(Ordering::SeqCst) - before;
        assert!(
            ended.steps > execute && replans == ended.steps.div_ceil(execute),
            "{} steps, {replans} chunks",
            ended.steps
        );
        assert!(
            encoded >= replans && encoded <= replans * cfg.obs_horizon(),
            "{encoded} frames encoded for {replans} chunks"
        );
        std::fs::remove_dir_all(&root)?;
        Ok(())
    }

    /// Real expert demonstrations, a few smoke steps, a checkpoint, and resumes that do not redo
    /// finished steps.
    /// Two recorded pick_cup demos at 32 px in `root/demos`, and the smoke experiment narrowed
    /// to them with batches of 4, its policies on their own pixel encoders (the frozen-token
    /// path has its own test below).
    fn pick_cup_smoke(root: &Path) -> Result<(PathBuf, Experiment)> {
        let _ = std::fs::remove_dir_all(root);
        let demos = root.join("demos");
        crate::demos::run(
            TaskName::PickCup,
            Variant::InDistribution,
            2,
            0,
            &tasks::EnvConfig::with_image_size(32),
            &demos,
            &crate::demos::Recorder::InProcess,
        )?;
        let mut exp = Experiment::load("smoke")?;
        exp.config.controlled = None;
        exp.config.tasks = vec![TaskName::PickCup];
        exp.config.demos.image_size = 32;
        exp.config.train.batch_size = 4;
        Ok((demos, exp))
    }

    #[test]
    fn trains_checkpoints_and_resumes() -> Result<()> {
        let root = std::env::temp_dir().join(format!("tenma-train-{}", std::process::id()));
        let (demos, mut exp) = pick_cup_smoke(&root)?;
        let out = root.join("run");
        exp.config.train.checkpoint_every = 2;

        let first = train(&exp, "tenma", &demos, &out, Some(3), Stage::Scratch)?;
        assert_eq!((first.start_step, first.log.len()), (0, 3));
        assert!(first.log.iter().all(|r| r.loss.is_finite() && r.grad_norm.is_finite()));
        for dir in [checkpoint::step_dir(&out, 2), checkpoint::step_dir(&out, 3), out.join("final")]
        {
            for f in [
                "config.json",
                "model.safetensors",
                "live.safetensors",
                "optimizer.safetensors",
                "standardizer.json",
                "language.json",
                "train_state.json",
            ] {
                assert!(dir.join(f).is_file(), "{}", dir.join(f).display());
            }
        }
        let cfg = model_config(&exp, "tenma")?;
        let reloaded = cfg.load(&out.join("final"), &Device::Cpu)?;
        assert_eq!(reloaded.num_params(), cfg.build(&Device::Cpu)?.num_params());
        assert!(first.fit.mse.is_finite() && first.fit.zero_mse > 0.0, "{:?}", first.fit);

        // Longer: resumes at 3 and adds steps 4 and 5 only.
        let more = train(&exp, "tenma", &demos, &out, Some(5), Stage::Scratch)?;
        assert_eq!(more.start_step, 3);
        let steps: Vec<usize> =
            checkpoint::read_log(&out.join("train_log.csv"))?.iter().map(|r| r.step).collect();
        assert_eq!(steps, vec![1, 2, 3, 4, 5]);
        let key = |r: &LogRow| (r.step, r.loss, r.grad_norm, r.lr);
        assert!(
            first.log.iter().map(key).eq(more.log[..3].iter().map(key)),
            "earlier rows kept as they were"
        );
        assert_eq!(latest(&out)?.map(|(s, _)| s), Some(5));

        // A run killed after step 4's checkpoint restarts there; a finished one does nothing.
        std::fs::remove_dir_all(checkpoint::step_dir(&out, 5))?;
        std::fs::remove_dir_all(out.join("final"))?;
        let again = train(&exp, "tenma", &demos, &out, Some(5), Stage::Scratch)?;
        assert_eq!((again.start_step, again.log.len()), (4, 5));
        let state = checkpoint::read(&out.join("final"))?.state;
        assert_eq!((state.step, state.resumed_at.clone()), (5, vec![3, 4]));
        let done = train(&exp, "tenma", &demos, &out, Some(5), Stage::Scratch)?;
        assert_eq!((done.start_step, done.log.len()), (5, 5));

        // The interrupted-and-resumed run took the very steps of an uninterrupted one.
        let straight =
            train(&exp, "tenma", &demos, &root.join("straight"), Some(5), Stage::Scratch)?;
        assert!(
            straight
                .log
                .iter()
                .map(key)
                .eq(checkpoint::read_log(&out.join("train_log.csv"))?.iter().map(key)),
            "resumed != straight"
        );

        // Another schedule is refused rather than mixed into this run.
        exp.config.train.lr *= 2.0;
        let err = train(&exp, "tenma", &demos, &out, Some(6), Stage::Scratch).unwrap_err();
        assert!(format!("{err:#}").contains("another configuration"), "{err:#}");
        std::fs::remove_dir_all(&root)?;
        Ok(())
    }
    /// The curriculum: pretraining on a recorded corpus of every embodiment, then a fine-tune
    /// that starts from the pretrained EMA weights exactly (a run from scratch starts
    /// elsewhere), refusing a pretrained model of another configuration.
    #[test]
    fn pretrains_on_the_corpus_then_fine_tunes_from_it() -> Result<()> {
        use crate::train::config::PretrainingConfig;
        let root = std::env::temp_dir().join(format!("tenma-curriculum-{}", std::process::id()));
        let (demos, mut exp) = pick_cup_smoke(&root)?;
        let corpus = root.join("corpus");
        let recorded =
            crate::pretraining::run(1, 0, 32, &corpus, &crate::demos::Recorder::InProcess)?;
        // At full rate from the first step, so that pretraining moves the weights well away from
        // their initialisation (which a run from scratch shares).
        exp.config.train.warmup_steps = 0;
        exp.config.pretraining =
            Some(PretrainingConfig { episodes: 1, steps: 4, ..Default::default() });

        let pre = train(
            &exp.pretraining_stage().unwrap(),
            "tenma",
            &corpus,
            &root.join("pre"),
            None,
            Stage::Pretrain,
        )?;
        assert_eq!((pre.start_step, pre.steps), (0, 4));
        let stats = checkpoint::read(&pre.final_dir)?.standardizer;
        for (robot, _, _) in &recorded {
            stats.get(robot.id())?;
        }
        // Zero steps: the final weights are those training starts from.
        let ft = train(
            &exp,
            "tenma",
            &demos,
            &root.join("ft"),
            Some(0),
            Stage::FineTune { from: &pre.final_dir },
        )?;
        let scratch = train(&exp, "tenma", &demos, &root.join("scratch"), Some(0), Stage::Scratch)?;
        let weights = |dir: &Path| {
            candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)
        };
        let (pre_w, ft_w, scratch_w) =
            (weights(&pre.final_dir)?, weights(&ft.final_dir)?, weights(&scratch.final_dir)?);
        let dist = |a: &std::collections::HashMap<String, candle_core::Tensor>| -> Result<f32> {
            let mut sum = 0f32;
            for (name, t) in &pre_w {
                sum += (t - &a[name])?.sqr()?.sum_all()?.to_scalar::<f32>()?;
            }
            Ok(sum.sqrt())
        };
        let (near, far) = (dist(&ft_w)?, dist(&scratch_w)?);
        assert!(
            near == 0.0 && far > 0.1,
            "fine-tune {near} and scratch {far} from the pretrained weights"
        );
        // The fine-tune resumes and trains on; a pretrained model of another size is refused.
        let more = train(
            &exp,
            "tenma",
            &demos,
            &root.join("ft"),
            Some(2),
            Stage::FineTune { from: &pre.final_dir },
        )?;
        assert_eq!((more.start_step, more.log.len()), (0, 2));
        exp.config.model.insert("tenma".into(), toml::toml! { dim = 16 });
        let err = train(
            &exp,
            "tenma",
            &demos,
            &root.join("ft2"),
            Some(1),
            Stage::FineTune { from: &pre.final_dir },
        )
        .unwrap_err();
        assert!(format!("{err:#}").contains("configuration differs"), "{err:#}");
        std::fs::remove_dir_all(&root)?;
        Ok(())
    }
}
