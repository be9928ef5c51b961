//! Experiment configuration, `configs/experiment/<profile>.toml`: what a run trains on and how
//! (tasks, demonstrations, schedule) and how the later eval stage scores it.
//!
//! Every key has a default (the paper's value where the paper gives one), so a profile lists
//! only what differs; unknown keys are rejected, and every error names the file.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use tasks::EnvConfig;
use tasks::scene::CameraPose;
use tasks::task::{TaskName, Variant};

use policies::diffusion::DiffusionRecipe;
use policies::inputs::FrozenEncoder;
use policies::standardizer::StatsScope;
use policies::zoo::PolicyConfig;

use crate::profiles;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentConfig {
    /// The experiment file this one starts from, relative to this file's folder: its values
    /// stand unless this file sets them, table by table and key by key
    /// (`Experiment::from_file` resolves it, so an ablation states only what it changes).
    #[serde(skip_serializing)]
    pub extends: Option<PathBuf>,
    /// Tasks of the one multi-task model (and of the eval table).
    pub tasks: Vec<TaskName>,
    /// Policies to train and evaluate (names of `configs/policies/<policy>.toml`).
    pub policies: Vec<String>,
    /// Table of `configs/policies/<policy>.toml` giving the model sizes; by default the
    /// experiment's own profile name.
    pub model_profile: Option<String>,
    /// Per-policy changes to the profile's model configuration, key by key as in
    /// `configs/policies/<policy>.toml` (`[model.tenma] noise_samples = 1`), so an ablation
    /// changes one setting in its own file instead of in the profile every run shares.
    pub model: BTreeMap<String, toml::Table>,
    /// Seeds the model's initial weights and diffusion noise, batch sampling and prompt draws.
    pub seed: u64,
    pub demos: DemosConfig,
    pub train: TrainConfig,
    pub eval: EvalConfig,
    /// The cross-embodiment curriculum: when present, each of its policies is also pretrained
    /// on the simulated corpus and fine-tuned on the tasks, evaluated as one more row
    /// (`<policy>_pretrained`) beside the one trained on the tasks alone.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pretraining: Option<PretrainingConfig>,
    /// The controlled comparison: when present, every policy sees the same frozen image
    /// encoder's tokens with the same budget per camera instead of its own encoder, and trains
    /// and samples with one diffusion recipe, so the table compares architectures alone.
    pub controlled: Option<ControlledConfig>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlledConfig {
    /// Tokens per camera and frame, each the mean of an equal tile of the encoder's token grid
    /// (all of them when it equals the encoder's count).
    pub tokens_per_camera: usize,
    /// Whose tokens: the paper's DINOv2-S (the default), or `efficientnet_lite0`, whose weights
    /// `just setup` fetches where DINOv2's cannot be had.
    #[serde(default)]
    pub encoder: FrozenEncoder,
    /// The diffusion recipe every policy trains and samples with (schedule, timestep draw,
    /// target, noise copies per window, DDIM sampler) in place of its own; absent, each keeps
    /// the one of its `configs/policies/<policy>.toml`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe: Option<DiffusionRecipe>,
}

/// The pretraining corpus and schedule (`ExperimentConfig::pretraining`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainingConfig {
    /// Policies of the experiment that get a pretrained row.
    pub policies: Vec<String>,
    /// Corpus size: scripted-expert episodes per embodiment and pretraining task (seeds from 0),
    /// recorded at `demos.image_size` (`tenma pretraining-demos`).
    pub episodes: u64,
    /// Pretraining steps on the corpus, with `[train]`'s batch, optimizer and schedule; the
    /// fine-tune then takes `train.steps`, as many as the row without pretraining.
    pub steps: usize,
}

impl Default for PretrainingConfig {
    fn default() -> Self {
        Self { policies: vec!["tenma".into()], episodes: 100, steps: 5_000 }
    }
}

/// The suffix of a pretrained row's policy name.
pub const PRETRAINED: &str = "_pretrained";

/// The policy a row of the table runs: `tenma` for both `tenma` and `tenma_pretrained`.
pub fn base_policy(row: &str) -> &str {
    row.strip_suffix(PRETRAINED).unwrap_or(row)
}

/// Scripted-expert demonstrations (always the in-distribution variant, as in the paper).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DemosConfig {
    /// Episodes per task; training uses at most this many per task from the demos folder.
    pub per_task: u64,
    /// Episodes of the tasks named here instead of `per_task`: a task whose scenes the policy
    /// generalises over least gets more of them (its share of the training draws stays set by
    /// `[train] task_weights`, not by its episode count).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub task_episodes: BTreeMap<TaskName, u64>,
    pub seed_start: u64,
    /// Width and height of every camera image.
    pub image_size: usize,
    /// Uniform noise (radians) on the arms' home joint angles at every reset, of the
    /// demonstrations and of the eval episodes alike (`EnvConfig::initial_joint_noise`).
    pub reset_joint_noise: f64,
    /// Where the overhead `high` camera stands and looks, and its field of view, for the
    /// demonstrations and eval episodes alike; unset = the scene's default
    /// (`tasks::SceneParams::default`). scene_shift jitters it as it does the default.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub high_camera: Option<CameraPose>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// AdamW's moment decays (the paper: 0.9, 0.999).
    pub beta1: f64,
    pub beta2: f64,
    pub warmup_steps: usize,
    pub weight_decay: f64,
    /// Global gradient-norm clip; absent = none (the paper).
    pub grad_clip: Option<f64>,
    /// Decay of the weights' moving average that is saved and evaluated; 0 evaluates the live
    /// weights (no averaging).
    pub ema_decay: f64,
    /// The average's warmup: absent = diffusers' default, min(ema_decay, (1 + t) / (10 + t));
    /// a power p = diffusers' `EMAModel(power = p)`, min(ema_decay, 1 - (1 + t)^-p).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ema_power: Option<f64>,
    /// After warmup: a constant learning rate (the paper) or a cosine decay reaching zero at
    /// `steps` (`tenma train --steps` runs shorter or longer on the same schedule).
    pub lr_schedule: LrSchedule,
    /// Probability that a training window's proprioception is hidden from the model
    /// (`dataset::hide_proprio`); 0 = never (the paper).
    pub proprio_dropout: f64,
    /// Initial-state noise augmentation (`dataset::jitter_proprio`): each training window's
    /// proprioception moves by Gaussian noise of this many times the spread of the episodes'
    /// first states, per slot; 0 = none (the paper). Why: the seeded reset noise makes each
    /// episode's state a fingerprint of its scene (a joint the experts never move spans [-1, 1]
    /// after min-max scaling on its reset noise alone), and a model can memorise which arm goes
    /// from that fingerprint instead of reading the cameras
    /// (`results/ablations/pick_cup_fingerprint/`).
    pub proprio_noise: f64,
    /// Random-shift augmentation: each training window's camera images move by up to this many
    /// pixels in x and y (`dataset::shift_images`); 0 = none (the paper).
    pub image_shift: usize,
    /// Probability that a training window is drawn at its episode's first frame instead of
    /// uniformly (`Dataset::sample`); 0 = uniform (the paper). At the first frame the cameras
    /// alone say which arm goes where: from the second on, the moving arm's velocity in the
    /// proprioception tells, so uniform windows give that decision one window in 47 on pick_cup
    /// (its demos' mean length) and fewer on the longer tasks.
    pub first_frames: f64,
    /// Relative sampling weight per task, a task not named weighing 1 (`Dataset::
    /// with_task_weights`); empty = every task alike (the paper trains on its mixture as
    /// recorded). Lets a short schedule spend its steps where the tasks are hard instead of on
    /// one it already solves.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub task_weights: BTreeMap<TaskName, f64>,
    /// Whose min-max statistics scale the demos' states and actions: `embodiment` (the paper's
    /// standardizer, all tasks on one scale) or `task` (each task's own, chosen again by the
    /// evaluated task at inference; `policies::standardizer::StatsScope` says why). The
    /// pretraining corpus is always per embodiment.
    pub stats_scope: StatsScope,
    /// Each step's batch is split into this many equal parts whose forward and backward passes
    /// run in parallel, one per core, and whose gradients are averaged (`Trainer::
    /// sharded_gradients`); 1 = one pass over the whole batch. A fixed number rather than the
    /// core count, so a run's result does not depend on the machine.
    pub shards: usize,
    /// A checkpoint every this many steps (and always at the last step).
    pub checkpoint_every: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    Constant,
    Cosine,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Generalization axes evaluated.
    pub variants: Vec<Variant>,
    pub episodes_per_cell: u64,
    /// Eval seeds start here, far from the demonstration seeds.
    pub seed_start: u64,
    /// Actions of each predicted chunk executed before replanning.
    pub execute_steps: usize,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        Self {
            tasks: TaskName::ALL.to_vec(),
            policies: vec!["tenma".into()],
            extends: None,
            model_profile: None,
            model: BTreeMap::new(),
            seed: 0,
            demos: DemosConfig::default(),
            train: TrainConfig::default(),
            eval: EvalConfig::default(),
            pretraining: None,
            controlled: None,
        }
    }
}

impl Default for DemosConfig {
    fn default() -> Self {
        Self {
            per_task: 50,
            task_episodes: BTreeMap::new(),
            seed_start: 0,
            image_size: 96,
            reset_joint_noise: EnvConfig::default().initial_joint_noise,
            high_camera: None,
        }
    }
}

impl DemosConfig {
    /// How many demonstrations of `task` the experiment records and trains on.
    pub fn episodes(&self, task: TaskName) -> u64 {
        self.task_episodes.get(&task).copied().unwrap_or(self.per_task)
    }

    /// The seeds of `task`'s demonstrations.
    pub fn seeds(&self, task: TaskName) -> Range<u64> {
        self.seed_start..self.seed_start + self.episodes(task)
    }

    /// Every task's demonstration seeds, as `Dataset::load` takes them.
    pub fn seeds_of(&self, tasks: &[TaskName]) -> BTreeMap<TaskName, Range<u64>> {
        tasks.iter().map(|&t| (t, self.seeds(t))).collect()
    }

    /// The environment every demonstration and eval episode of the experiment runs in.
    pub fn env(&self) -> EnvConfig {
        let mut env = EnvConfig {
            initial_joint_noise: self.reset_joint_noise,
            ..EnvConfig::with_image_size(self.image_size)
        };
        if let Some(pose) = &self.high_camera {
            env.scene.high_camera = pose.clone();
        }
        env
    }
}

impl Default for TrainConfig {
    /// The paper's hyperparameter table (per-GPU batch 32, lr 1e-4, 500 warmup steps, EMA 0.9999,
    /// no weight decay or clipping); it gives no step count.
    fn default() -> Self {
        Self {
            steps: 100_000,
            batch_size: 32,
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            warmup_steps: 500,
            weight_decay: 0.0,
            grad_clip: None,
            ema_decay: 0.9999,
            ema_power: None,
            lr_schedule: LrSchedule::Constant,
            proprio_dropout: 0.0,
            proprio_noise: 0.0,
            image_shift: 0,
            first_frames: 0.0,
            task_weights: BTreeMap::new(),
            stats_scope: StatsScope::Embodiment,
            shards: 1,
            checkpoint_every: 5_000,
        }
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            variants: Variant::ALL.to_vec(),
            episodes_per_cell: 50,
            seed_start: 1_000_000,
            execute_steps: 8,
        }
    }
}

/// A loaded experiment: its profile name, file and values.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub profile: String,
    pub path: PathBuf,
    /// The files the configuration was read from: the ones `path` extends, then `path`.
    pub sources: Vec<PathBuf>,
    pub config: ExperimentConfig,
}

impl ExperimentConfig {
    /// The table's policy rows: every policy, then each pretrained one.
    pub fn rows(&self) -> Vec<String> {
        let pretrained = self
            .pretraining
            .iter()
            .flat_map(|p| p.policies.iter().map(|n| format!("{n}{PRETRAINED}")));
        self.policies.iter().cloned().chain(pretrained).collect()
    }
}

impl Experiment {
    /// The experiment the pretraining stage runs: `[pretraining]`'s step count on the same
    /// batch, optimizer and schedule, no task weights (the corpus has none of the tasks).
    pub fn pretraining_stage(&self) -> Option<Experiment> {
        let p = self.config.pretraining.as_ref()?;
        let mut exp = self.clone();
        exp.config.train.steps = p.steps;
        exp.config.train.task_weights.clear();
        Some(exp)
    }

    /// The training settings `policy` trains with: `[train]`, under the policy's own recipe (the
    /// `train` table of this experiment's model profile in `configs/policies/<policy>.toml`)
    /// unless this is a controlled comparison, where every policy shares `[train]`.
    pub fn train_config(&self, policy: &str) -> Result<TrainConfig> {
        Ok(self.for_policy(policy)?.config.train)
    }

    /// This experiment as `policy` trains in it: [`Self::train_config`] in place of `[train]`.
    pub fn for_policy(&self, policy: &str) -> Result<Experiment> {
        let own = match self.config.controlled {
            Some(_) => None,
            None => profiles::policy_train(policy, self.model_profile())?,
        };
        let Some((file, over)) = own else { return Ok(self.clone()) };
        let mut train = serde_json::to_value(&self.config.train)?;
        let table = format!("{} [{}.train]", file.display(), self.model_profile());
        // `Add`: keys absent from the JSON (unset options) may be set; TrainConfig refuses unknown ones.
        profiles::merge(&mut train, &over, "", profiles::NewKeys::Add)
            .with_context(|| table.clone())?;
        let mut exp = self.clone();
        exp.config.train =
            serde_json::from_value(train).with_context(|| format!("{table}: invalid value"))?;
        exp.validate().with_context(|| format!("{}'s training recipe, {table}", policy))?;
        Ok(exp)
    }

    /// The profile's shipped file, `configs/experiment/<profile>.toml`.
    pub fn load(profile: &str) -> Result<Self> {
        Self::from_file(&profiles::configs_dir().join("experiment").join(format!("{profile}.toml")))
    }

    /// `config` if given, else the profile's shipped file.
    pub fn resolve(profile: &str, config: Option<&Path>) -> Result<Self> {
        match config {
            Some(path) => Self::from_file(path),
            None => Self::load(profile),
        }
    }

    /// Any experiment file; its stem is the profile name. With `extends`, the files it
    /// extends are read first and this one's values merged over theirs.
    pub fn from_file(path: &Path) -> Result<Self> {
        let profile =
            path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let (merged, sources) = read_extended(path)?;
        let config: ExperimentConfig = serde_json::from_value(merged)
            .with_context(|| format!("{}: invalid experiment config", path.display()))?;
        let exp = Self { profile, path: path.to_path_buf(), sources, config };
        exp.validate()?;
        Ok(exp)
    }

    #[cfg(test)]
    fn parse(text: &str, path: &Path, profile: &str) -> Result<Self> {
        let config = parse_file(text, path)?;
        let exp = Self {
            profile: profile.to_string(),
            path: path.to_path_buf(),
            sources: vec![path.to_path_buf()],
            config,
        };
        exp.validate()?;
        Ok(exp)
    }

    fn validate(&self) -> Result<()> {
        let (c, file) = (&self.config, self.path.display());
        let positive = [
            ("train.steps", c.train.steps),
            ("train.batch_size", c.train.batch_size),
            ("train.checkpoint_every", c.train.checkpoint_every),
            ("demos.image_size", c.demos.image_size),
            ("eval.execute_steps", c.eval.execute_steps),
        ];
        if let Some((key, _)) = positive.iter().find(|(_, v)| *v == 0) {
            bail!("{file}: {key} must be at least 1");
        }
        if c.tasks.is_empty() {
            bail!("{file}: tasks is empty");
        }
        if c.policies.is_empty() {
            bail!("{file}: policies is empty");
        }
        if let Some(p) = &c.pretraining {
            if let Some(policy) = p.policies.iter().find(|n| !c.policies.contains(n)) {
                bail!(
                    "{file}: pretraining.policies names '{policy}', which is not one of the experiment's policies {:?}",
                    c.policies
                );
            }
            if p.episodes == 0 || p.steps == 0 {
                bail!("{file}: pretraining.episodes and pretraining.steps must be at least 1");
            }
        }
        if c.controlled.is_some_and(|k| k.tokens_per_camera == 0) {
            bail!("{file}: controlled.tokens_per_camera must be at least 1");
        }
        if !(c.train.lr > 0.0 && c.train.lr.is_finite()) {
            bail!("{file}: train.lr must be positive, got {}", c.train.lr);
        }
        if !(0.0..1.0).contains(&c.train.proprio_dropout) {
            bail!(
                "{file}: train.proprio_dropout must be in [0, 1), got {}",
                c.train.proprio_dropout
            );
        }
        if !(c.train.proprio_noise >= 0.0 && c.train.proprio_noise.is_finite()) {
            bail!(
                "{file}: train.proprio_noise must be a finite number >= 0, got {}",
                c.train.proprio_noise
            );
        }
        if !(c.demos.reset_joint_noise >= 0.0 && c.demos.reset_joint_noise.is_finite()) {
            bail!(
                "{file}: demos.reset_joint_noise must be a finite number >= 0, got {}",
                c.demos.reset_joint_noise
            );
        }
        if let Some(cam) = &c.demos.high_camera {
            let finite = cam.pos.iter().chain(&cam.target).all(|v| v.is_finite());
            // look_at_xyaxes takes the world's z as up: a camera looking straight down has none.
            let sideways =
                (cam.target[0] - cam.pos[0]).abs() + (cam.target[1] - cam.pos[1]).abs() > 1e-6;
            if !(finite && sideways && cam.fovy > 0.0 && cam.fovy < 180.0) {
                bail!(
                    "{file}: demos.high_camera needs finite pos and target that differ in x or y and a fovy in (0, 180) degrees, got {cam:?}"
                );
            }
        }
        if !(0.0..1.0).contains(&c.train.first_frames) {
            bail!("{file}: train.first_frames must be in [0, 1), got {}", c.train.first_frames);
        }
        for (task, n) in &c.demos.task_episodes {
            if !c.tasks.contains(task) {
                bail!(
                    "{file}: demos.task_episodes names {task:?}, which is not one of the experiment's tasks {:?}",
                    c.tasks
                );
            }
            if *n == 0 {
                bail!("{file}: demos.task_episodes.{task:?} must be at least 1");
            }
        }
        for (task, w) in &c.train.task_weights {
            if !c.tasks.contains(task) {
                bail!(
                    "{file}: train.task_weights names {task:?}, which is not one of the experiment's tasks {:?}",
                    c.tasks
                );
            }
            if !(*w > 0.0 && w.is_finite()) {
                bail!("{file}: train.task_weights.{task:?} must be a finite number > 0, got {w}");
            }
        }
        if 2 * c.train.image_shift >= c.demos.image_size {
            bail!(
                "{file}: train.image_shift must be below half of demos.image_size ({}), got {}",
                c.demos.image_size,
                c.train.image_shift
            );
        }
        if c.train.shards == 0 || !c.train.batch_size.is_multiple_of(c.train.shards) {
            bail!(
                "{file}: train.shards must be at least 1 and divide train.batch_size ({}), got {}",
                c.train.batch_size,
                c.train.shards
            );
        }
        for (key, beta) in [("train.beta1", c.train.beta1), ("train.beta2", c.train.beta2)] {
            if !(0.0..1.0).contains(&beta) {
                bail!("{file}: {key} must be in [0, 1), got {beta}");
            }
        }
        if c.train.ema_power.is_some_and(|p| !(p > 0.0 && p.is_finite())) {
            bail!(
                "{file}: train.ema_power must be a finite number > 0, got {:?}",
                c.train.ema_power
            );
        }
        if !(0.0..1.0).contains(&c.train.ema_decay) {
            bail!("{file}: train.ema_decay must be in [0, 1), got {}", c.train.ema_decay);
        }
        if let Some(p) = &c.model_profile
            && !profiles::PROFILES.contains(&p.as_str())
        {
            bail!("{file}: model_profile '{p}' is not one of {:?}", profiles::PROFILES);
        }
        if let Some(policy) = c.model.keys().find(|p| !c.policies.contains(p)) {
            bail!(
                "{file}: [model.{policy}] is not one of the experiment's policies {:?}",
                c.policies
            );
        }
        // Every policy's configuration is read here, once: a model built for other images would
        // fail at its first training step, after the demos.
        for policy in &c.policies {
            let table = if c.model.contains_key(policy) {
                format!("[model.{policy}]")
            } else {
                format!("policy {policy}")
            };
            let cfg = self.policy_config(policy).with_context(|| format!("{file}: {table}"))?;
            if let Some(size) = cfg.image_size()
                && size != c.demos.image_size
            {
                bail!(
                    "{file}: {policy} is built for {size}x{size} images (configs/policies/{policy}.toml [{}] image_size, \
                     or [model.{policy}]), demos.image_size is {}",
                    self.model_profile(),
                    c.demos.image_size
                );
            }
        }
        Ok(())
    }

    /// `policy`'s model configuration: its profile's, with this experiment's `[model.<policy>]`
    /// changes.
    pub fn policy_config(&self, policy: &str) -> Result<PolicyConfig> {
        let cfg = profiles::policy_config(policy, self.model_profile())?;
        match self.config.model.get(policy) {
            Some(over) => profiles::overlay(&cfg, &serde_json::to_value(over)?),
            None => Ok(cfg),
        }
    }

    /// The table of `configs/policies/<policy>.toml` this experiment's models use.
    pub fn model_profile(&self) -> &str {
        self.config.model_profile.as_deref().unwrap_or(&self.profile)
    }
}

/// One experiment file on its own; every key has a default, so this checks each file of a
/// chain alone (toml's message names the key and shows the offending line).
fn parse_file(text: &str, path: &Path) -> Result<ExperimentConfig> {
    toml::from_str(text).with_context(|| format!("{}: invalid experiment config", path.display()))
}

/// `path`'s values over those of the files it extends, as JSON, and the files read, the
/// deepest base first.
fn read_extended(path: &Path) -> Result<(serde_json::Value, Vec<PathBuf>)> {
    let mut chain: Vec<(PathBuf, toml::Table)> = Vec::new();
    let mut next = Some(path.to_path_buf());
    while let Some(file) = next {
        let by =
            chain.last().map_or(String::new(), |(p, _)| format!(", which {} extends", p.display()));
        let text = std::fs::read_to_string(&file)
            .with_context(|| format!("reading experiment config {}{by}", file.display()))?;
        let config = parse_file(&text, &file)?;
        let mut own: toml::Table = toml::from_str(&text)
            .with_context(|| format!("{}: invalid experiment config", file.display()))?;
        own.remove("extends");
        next = config.extends.map(|base| file.parent().unwrap_or(Path::new(".")).join(base));
        chain.push((file, own));
        if let Some(base) = &next
            && chain.iter().any(|(p, _)| same_file(p, base))
        {
            bail!(
                "{}: extends {}, which is already in its chain",
                chain[chain.len() - 1].0.display(),
                base.display()
            );
        }
    }
    let mut merged = serde_json::json!({});
    for (file, own) in chain.iter().rev() {
        profiles::merge(&mut merged, &serde_json::to_value(own)?, "", profiles::NewKeys::Add)
            .with_context(|| file.display().to_string())?;
    }
    Ok((merged, chain.into_iter().rev().map(|(p, _)| p).collect()))
}

fn same_file(a: &Path, b: &Path) -> bool {
    matches!((std::fs::canonicalize(a), std::fs::canonicalize(b)), (Ok(a), Ok(b)) if a == b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_experiments_load() {
        for p in profiles::PROFILES {
            let exp = Experiment::load(p).unwrap();
            assert_eq!(exp.model_profile(), p);
            assert!(exp.config.train.warmup_steps < exp.config.train.steps, "{p}");
        }
        let ablations = profiles::configs_dir().join("experiment/ablations");
        for entry in std::fs::read_dir(&ablations).unwrap() {
            let path = entry.unwrap().path();
            let exp = Experiment::from_file(&path).unwrap();
            assert!(profiles::PROFILES.contains(&exp.model_profile()), "{}", path.display());
        }
        // The pretraining comparison's scratch row is the quick profile's Tenma.
        let quick = Experiment::load("quick").unwrap().config;
        let tenma_alone = ExperimentConfig { policies: vec!["tenma".into()], ..quick.clone() };
        let mut pretraining =
            Experiment::from_file(&ablations.join("quick_pretraining.toml")).unwrap().config;
        assert!(pretraining.pretraining.take().is_some());
        assert_eq!(pretraining.model_profile.take().as_deref(), Some("quick"));
        assert_eq!(pretraining, tenma_alone);
        // The second training seed changes the seed and nothing else.
        let mut seed1 = Experiment::from_file(&ablations.join("quick_seed1.toml")).unwrap().config;
        assert_eq!((seed1.seed, seed1.model_profile.take().as_deref()), (1, Some("quick")));
        seed1.seed = 0;
        assert_eq!(seed1, tenma_alone);
        // The projector variant's comparison: the pretraining one with a projector set per
        // embodiment the harness numbers.
        let projectors = Experiment::from_file(&ablations.join("quick_projectors.toml")).unwrap();
        let PolicyConfig::Tenma(tenma) = projectors.policy_config("tenma").unwrap() else {
            panic!("tenma's config is Tenma's")
        };
        assert_eq!(tenma.embodiment_projectors, crate::train::embodiment::ids().len());
        let mut without = projectors.config.clone();
        without.model.get_mut("tenma").unwrap().remove("embodiment_projectors");
        without.model.retain(|_, table| !table.is_empty());
        assert_eq!(
            without,
            Experiment::from_file(&ablations.join("quick_pretraining.toml")).unwrap().config
        );
    }

    /// The paper profile trains each baseline with its authors' recipe (the `[paper.train]`
    /// table of its policy file), Tenma with the experiment's `[train]`; a controlled comparison
    /// gives every policy the experiment's `[train]`.
    #[test]
    fn the_paper_profile_resolves_each_policys_own_recipe() {
        let paper = Experiment::load("paper").unwrap();
        let t = |p: &str| paper.train_config(p).unwrap();
        assert_eq!(t("tenma"), paper.config.train);
        let dit = t("dit_policy");
        assert_eq!(
            (dit.lr, dit.beta1, dit.beta2, dit.weight_decay, dit.warmup_steps, dit.ema_decay),
            (3e-4, 0.95, 0.999, 1e-6, 2000, 0.0)
        );
        assert_eq!(
            (dit.lr_schedule, dit.batch_size, dit.steps),
            (LrSchedule::Cosine, 150, paper.config.train.steps)
        );
        let dp = t("diffusion_policy");
        assert_eq!(
            (dp.lr, dp.beta1, dp.beta2, dp.weight_decay, dp.warmup_steps),
            (1e-4, 0.9, 0.95, 1e-3, 500)
        );
        assert_eq!((dp.ema_decay, dp.ema_power, dp.batch_size), (0.9999, Some(0.75), 64));
        let octo = t("octo");
        assert_eq!(
            (octo.lr, octo.weight_decay, octo.grad_clip, octo.warmup_steps, octo.ema_decay),
            (3e-4, 0.01, Some(1.0), 2000, 0.0)
        );
        assert_eq!(octo.batch_size, 256);
        let quick = Experiment::load("quick").unwrap();
        assert!(quick.config.controlled.is_some());
        for p in policies::zoo::POLICIES {
            assert_eq!(quick.train_config(p).unwrap(), quick.config.train, "{p}");
        }
    }

    /// A temporary folder holding the given experiment files.
    fn experiment_files(name: &str, files: &[(&str, &str)]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tenma-extends-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        for (file, text) in files {
            std::fs::write(dir.join(file), text).unwrap();
        }
        dir
    }

    #[test]
    fn an_extending_file_changes_only_what_it_sets() {
        let base = "tasks = [\"pick_cup\", \"pour\"]\nseed = 3\n[demos]\nper_task = 7\ntask_episodes = { pick_cup = 9 }\n[train]\nsteps = 500\nlr = 0.01\n[model.tenma]\nnoise_samples = 2\n";
        let child = "extends = \"../base.toml\"\nmodel_profile = \"quick\"\n[train]\nsteps = 800\n[pretraining]\npolicies = [\"tenma\"]\n";
        let dir = experiment_files("merge", &[("base.toml", base), ("sub/child.toml", child)]);
        let exp = Experiment::from_file(&dir.join("sub/child.toml")).unwrap();
        assert_eq!(exp.sources, vec![dir.join("sub/../base.toml"), dir.join("sub/child.toml")]);
        let c = &exp.config;
        assert_eq!(
            (
                c.seed,
                c.demos.per_task,
                c.demos.episodes(TaskName::PickCup),
                c.demos.episodes(TaskName::Pour)
            ),
            (3, 7, 9, 7)
        );
        assert_eq!((c.train.steps, c.train.lr), (800, 0.01));
        assert_eq!(c.model["tenma"]["noise_samples"].as_integer(), Some(2));
        assert_eq!(
            c.pretraining.as_ref().map(|p| p.policies.clone()),
            Some(vec!["tenma".to_string()])
        );
        assert_eq!(exp.profile, "child");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_bad_chain_names_the_file_at_fault() {
        let cases: [(&[(&str, &str)], &str); 3] = [
            (&[("a.toml", "extends = \"b.toml\"\n"), ("b.toml", "[train]\nstepz = 1\n")], "b.toml"),
            (&[("a.toml", "extends = \"missing.toml\"\n")], "missing.toml, which"),
            (
                &[("a.toml", "extends = \"b.toml\"\n"), ("b.toml", "extends = \"a.toml\"\n")],
                "already in its chain",
            ),
        ];
        for (k, (files, want)) in cases.into_iter().enumerate() {
            let dir = experiment_files(&format!("bad{k}"), files);
            let err = Experiment::from_file(&dir.join("a.toml")).unwrap_err();
            assert!(format!("{err:#}").contains(want), "{err:#}");
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }

    #[test]
    fn defaults_fill_missing_keys() {
        let exp =
            Experiment::parse("[train]\nsteps = 7\n", Path::new("smoke.toml"), "smoke").unwrap();
        assert_eq!(exp.config.train.steps, 7);
        assert_eq!(exp.config.train.lr, 1e-4);
        assert_eq!(exp.config.tasks, TaskName::ALL.to_vec());
        assert_eq!(exp.model_profile(), "smoke");
        assert_eq!(exp.config.controlled, None);
        assert_eq!(
            exp.config.demos.env().initial_joint_noise,
            EnvConfig::default().initial_joint_noise
        );
        let jittered = Experiment::parse(
            "[demos]\nimage_size = 32\nreset_joint_noise = 0.03\n",
            Path::new("smoke.toml"),
            "smoke",
        )
        .unwrap();
        let env = jittered.config.demos.env();
        assert_eq!((env.image_width, env.image_height, env.initial_joint_noise), (32, 32, 0.03));
        assert_eq!(env.scene.high_camera, tasks::SceneParams::default().high_camera);
        let zoomed =
            "[demos.high_camera]\npos = [-0.3, 0.0, 1.9]\ntarget = [0.0, 0.0, 0.75]\nfovy = 30.0\n";
        let zoomed = Experiment::parse(zoomed, Path::new("smoke.toml"), "smoke").unwrap();
        assert_eq!(
            zoomed.config.demos.env().scene.high_camera,
            CameraPose { pos: [-0.3, 0.0, 1.9], target: [0.0, 0.0, 0.75], fovy: 30.0 }
        );
        let controlled = Experiment::parse(
            "[controlled]\ntokens_per_camera = 4\n",
            Path::new("smoke.toml"),
            "smoke",
        )
        .unwrap();
        assert_eq!(controlled.config.controlled.map(|c| c.tokens_per_camera), Some(4));
    }

    #[test]
    fn a_model_table_changes_only_its_keys_of_the_profile() {
        let text = "model_profile = \"quick\"\n[model.tenma]\nnoise_samples = 1\n";
        let exp = Experiment::parse(text, Path::new("e.toml"), "e").unwrap();
        let (PolicyConfig::Tenma(got), PolicyConfig::Tenma(mut want)) = (
            exp.policy_config("tenma").unwrap(),
            profiles::policy_config("tenma", "quick").unwrap(),
        ) else {
            panic!("tenma's config")
        };
        assert_ne!(want.noise_samples, 1, "the profile must differ for this test to mean anything");
        want.noise_samples = 1;
        assert_eq!(got, want);
    }

    #[test]
    fn a_policy_built_for_other_images_is_refused_at_load() {
        // Octo's smoke stem is built for 32x32 images.
        let octo = |size: usize| {
            format!(
                "model_profile = \"smoke\"\npolicies = [\"octo\"]\n[demos]\nimage_size = {size}\n"
            )
        };
        assert!(Experiment::parse(&octo(32), Path::new("e.toml"), "e").is_ok());
        let err = Experiment::parse(&octo(48), Path::new("e.toml"), "e").unwrap_err();
        let msg = format!("{err:#}");
        assert!(
            msg.contains("e.toml: octo is built for 32x32 images")
                && msg.contains("demos.image_size is 48"),
            "{msg}"
        );
    }

    #[test]
    fn a_misspelt_key_names_the_file_and_key() {
        for (text, key) in [
            ("[train]\nstepz = 3\n", "stepz"),
            ("seeed = 1\n", "seeed"),
            ("[eval]\nepisodes = 3\n", "episodes"),
            ("tasks = [\"pick_cups\"]\n", "pick_cups"),
            ("[controlled]\ntokens = 4\n", "tokens"),
            ("[controlled]\ntokens_per_camera = 0\n", "controlled.tokens_per_camera"),
            ("[controlled]\ntokens_per_camera = 4\nencoder = \"dinov3\"\n", "dinov3"),
            ("[train]\nproprio_dropout = 1.0\n", "train.proprio_dropout"),
            ("[train]\nfirst_frames = -0.1\n", "train.first_frames"),
            ("[train]\ntask_weights = { pick_cup = 0.0 }\n", "train.task_weights"),
            ("[demos]\ntask_episodes = { pick_cup = 0 }\n", "demos.task_episodes"),
            (
                "tasks = [\"pour\"]\n[demos]\ntask_episodes = { pick_cup = 5 }\n",
                "demos.task_episodes",
            ),
            (
                "tasks = [\"pour\"]\n[train]\ntask_weights = { pick_cup = 2.0 }\n",
                "train.task_weights",
            ),
            ("[train]\ntask_weights = { juggle = 2.0 }\n", "juggle"),
            ("[pretraining]\npolicies = [\"octo\"]\n", "pretraining.policies"),
            ("[pretraining]\nsteps = 0\n", "pretraining.steps"),
            ("[pretraining]\nepisode = 3\n", "episode"),
            ("[train]\nimage_shift = 48\n", "train.image_shift"),
            ("[train]\nproprio_noise = -1.0\n", "train.proprio_noise"),
            ("[demos]\nreset_joint_noise = -0.01\n", "demos.reset_joint_noise"),
            (
                "[demos.high_camera]\npos = [0.0, 0.0, 2.0]\ntarget = [0.0, 0.0, 0.75]\nfovy = 30.0\n",
                "demos.high_camera",
            ),
            (
                "[demos.high_camera]\npos = [-0.3, 0.0, 2.0]\ntarget = [0.0, 0.0, 0.75]\nfovy = 0.0\n",
                "demos.high_camera",
            ),
            (
                "[demos.high_camera]\npos = [-0.3, 0.0, 2.0]\ntarget = [0.0, 0.0, 0.75]\nfov = 30.0\n",
                "fov",
            ),
            ("[train]\nbatch_size = 16\nshards = 3\n", "train.shards"),
            ("model_profile = \"quick\"\n[model.tenma]\nnoise_sample = 1\n", "noise_sample"),
            ("model_profile = \"quick\"\n[model.octo]\nnoise_samples = 1\n", "model.octo"),
        ] {
            let err =
                Experiment::parse(text, Path::new("configs/experiment/x.toml"), "x").unwrap_err();
            let msg = format!("{err:#}");
            assert!(msg.contains("configs/experiment/x.toml") && msg.contains(key), "{msg}");
        }
        let err =
            Experiment::parse("[train]\nbatch_size = 0\n", Path::new("x.toml"), "x").unwrap_err();
        assert!(format!("{err:#}").contains("x.toml: train.batch_size"), "{err:#}");
    }
}
