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
use policies::optim::{LrDecay, OptimConfig, Trainer};
use policies::standardizer::{ActionFrame, Standardizer};
use policies::zoo::{BoxedPolicy, PolicyConfig};
use rand::SeedableRng;
use rand::rngs::SmallRng;
use serde_json::json;

use super::augment;
use super::checkpoint::{self, LogRow, Snapshot, TrainState};
use super::dataset::{Dataset, Sample};
use super::fit::{self, FitError};
use super::image_augment::{self, ImageAugment};
use super::language::{self, PromptEncoder};
use crate::checkout::Revision;
use crate::experiment::Experiment;
use crate::experiment::config::{LrSchedule, TrainConfig};
use crate::experiment::model::{frozen_encoder_of, inputs_of};
use crate::features::{self, EncoderSpec, FeatureCache, FrozenImageEncoder};
use crate::fsutil::write_atomic;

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
    if c.train.image_augment.copies > 0 {
        doc["image_augment"] = json!(c.train.image_augment);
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
    if c.train.action_frame != ActionFrame::Absolute {
        doc["action_frame"] = json!(c.train.action_frame);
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

/// A step's windows, first from its stream: `batch_size` of them, each with the copy of its
/// images it shows when `[train.image_augment]` is on.
fn step_samples(data: &Dataset, t: &TrainConfig, rng: &mut SmallRng) -> Vec<Sample> {
    let mut samples = data.sample(rng, t.batch_size, t.first_frames);
    // Drawn only when on: off, a step draws what it drew before the option existed.
    if t.image_augment.copies > 0 {
        image_augment::draw_copies(&mut samples, t.image_augment.copies, rng);
    }
    samples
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
    let model_cfg = exp.model_config(policy)?;
    let encoder = frozen_encoder_of(&model_cfg)?;
    let model = Model { config: &model_cfg, encoder: encoder.as_deref() };
    train_with(exp, policy, model, demos, out, steps, stage)
}

/// The model a run trains: its configuration, and the frozen image encoder its token inputs
/// come from (`None` for a model that takes pixels).
#[derive(Clone, Copy)]
pub struct Model<'a> {
    pub config: &'a PolicyConfig,
    pub encoder: Option<&'a dyn FrozenImageEncoder>,
}

/// [`train`] with the model given. The encoder's tokens are cached under `<demos>/features/`.
pub fn train_with(
    exp: &Experiment,
    policy: &str,
    Model { config: model_cfg, encoder }: Model,
    demos: &Path,
    out: &Path,
    steps: Option<usize>,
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
    }
    .with_action_frame(c.train.action_frame, model_cfg.action_horizon())?;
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
    let augment =
        (c.train.image_augment.copies > 0).then(|| ImageAugment::new(&c.train.image_augment));
    let vision = match (model_cfg.token_dim(), encoder) {
        (Some(dim), Some(enc)) => {
            let cache = demos.join(features::DIR);
            let mut tokens = FeatureCache::new(&cache, enc);
            if let Some(aug) = &augment {
                tokens = tokens.with_copies(aug);
            }
            data.attach_tokens(&tokens)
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
    if augment.is_some() {
        let how = if vision.is_some() { "copies in the feature cache" } else { "drawn per window" };
        tracing::info!("image augmentation ({how}): {:?}", c.train.image_augment);
    }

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
    let kept =
        Kept { standardizer: data.standardizer(), prompts: &prompts, vision: vision.as_ref() };
    let loop_start = Instant::now();
    for step in start + 1..=total {
        let t0 = Instant::now();
        let seed = step_seed(c.seed, step);
        let mut rng = SmallRng::seed_from_u64(seed);
        let samples = step_samples(&data, &c.train, &mut rng);
        // Shard 0's noise comes from the step's seed: with one shard a step is what it was
        // before sharding existed.
        let shards = samples
            .chunks(b / c.train.shards)
            .enumerate()
            .map(|(i, part)| {
                let mut batch = data.batch(part, oh, an, &prompts, &dev)?;
                if let Some(aug) = &augment {
                    image_augment::augment_pixel_windows(&mut batch, part, aug, &mut rng)?;
                }
                if c.train.proprio_dropout > 0.0 {
                    augment::hide_proprio(&mut batch, c.train.proprio_dropout, &mut rng)?;
                }
                if c.train.proprio_noise > 0.0 {
                    let scale: Vec<f32> = part
                        .iter()
                        .flat_map(|&s| noise_scales[&data.stats_key_of(s)].iter().copied())
                        .collect();
                    augment::jitter_proprio(&mut batch, &scale, &mut rng)?;
                }
                if c.train.image_shift > 0 {
                    augment::shift_images(&mut batch, c.train.image_shift, &mut rng)?;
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
            write_snapshot(&dir, &model, &trainer, &kept, &state, &log)?;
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
    write_snapshot(&final_dir, &model, &trainer, &kept, &state, &log)?;
    write_atomic(&out.join(checkpoint::LOG_FILE), checkpoint::log_csv(&log).as_bytes())?;
    // Scored with the EMA weights, as evaluation will use them.
    trainer.ema().context("the trainer keeps an EMA")?.weights().apply(model.varmap())?;
    model.reseed(c.seed);
    let fit = fit::fit_error(model.as_ref(), &data, &prompts, oh, an, c.seed)?;
    Ok(Outcome { start_step: start, steps: total, final_dir, log, loop_seconds, fit })
}

/// What every checkpoint of a run keeps besides its weights and progress: how the run's inputs
/// were standardized and encoded.
struct Kept<'a> {
    standardizer: &'a Standardizer,
    prompts: &'a PromptEncoder,
    vision: Option<&'a EncoderSpec>,
}

fn write_snapshot(
    dir: &Path,
    model: &BoxedPolicy,
    trainer: &Trainer,
    kept: &Kept,
    state: &TrainState,
    log: &[LogRow],
) -> Result<()> {
    let ema = trainer.ema().context("the trainer keeps an EMA")?.weights();
    let (_, optimizer) = trainer.optimizer_state()?;
    let snap = Snapshot {
        policy: model.as_ref(),
        ema,
        optimizer: &optimizer,
        standardizer: kept.standardizer,
        prompts: kept.prompts,
        vision: kept.vision,
        state,
        log,
    };
    checkpoint::write(dir, &snap).with_context(|| format!("writing checkpoint {}", dir.display()))
}

#[cfg(test)]
mod tests;
