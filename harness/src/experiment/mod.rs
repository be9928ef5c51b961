//! An experiment, `configs/experiment/<profile>.toml`: what a run trains on and how
//! (tasks, demonstrations, schedule) and how the later eval stage scores it.
//!
//! Every key has a default (the paper's value where the paper gives one), so a profile lists
//! only what differs; unknown keys are rejected, and every error names the file.
//!
//! Loading resolves the chain of files one extends, checks the values, and resolves each
//! policy's training recipe and model (`model`).

pub mod config;
pub mod model;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use policies::zoo::PolicyConfig;

use crate::{checkout, profiles};
use config::{ExperimentConfig, TrainConfig};

/// A loaded experiment: its profile name, file and values.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub profile: String,
    pub path: PathBuf,
    /// The files the configuration was read from: the ones `path` extends, then `path`.
    pub sources: Vec<PathBuf>,
    /// The command line's `--set` changes over those files, in the order given.
    pub overrides: Vec<Override>,
    pub config: ExperimentConfig,
}

/// One `--set KEY=VALUE`: a key of the experiment file, dotted for a table's key
/// (`train.steps`), and its new value in TOML (`800`, `"relative"`, `["stirring"]`); a value
/// that is not TOML is taken as a string, so `--set model_profile=quick` needs no quotes.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    pub key: Vec<String>,
    pub value: toml::Value,
}

impl Override {
    /// Parses `KEY=VALUE` (clap's value parser).
    pub fn parse(text: &str) -> Result<Self> {
        let Some((raw_key, value)) = text.split_once('=') else {
            bail!("--set must be KEY=VALUE (e.g. train.steps=800), got {text:?}");
        };
        let key: Vec<String> = raw_key.trim().split('.').map(|k| k.trim().to_string()).collect();
        let word =
            |k: &String| !k.is_empty() && k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !key.iter().all(word) {
            bail!(
                "--set's key must be dotted names of letters, digits and _ (e.g. train.image_augment.copies), got {raw_key:?}"
            );
        }
        if key[0] == "extends" {
            bail!("--set cannot change extends: pass the file to start from as --config");
        }
        let value = value.trim();
        let value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        Ok(Self { key, value })
    }

    /// `{"a": {"b": value}}` for the key `a.b`.
    fn as_json(&self) -> Result<serde_json::Value> {
        let mut doc = serde_json::to_value(&self.value)?;
        for k in self.key.iter().rev() {
            doc = serde_json::json!({ k.as_str(): doc });
        }
        Ok(doc)
    }
}

impl std::fmt::Display for Override {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}={}", self.key.join("."), self.value)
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
        Self::from_file(&shipped(profile)?)
    }

    /// `config` if given, else the profile's shipped file, with `overrides` over its values.
    pub fn resolve(profile: &str, config: Option<&Path>, overrides: &[Override]) -> Result<Self> {
        match config {
            Some(path) => Self::with_overrides(path, overrides),
            None => Self::with_overrides(&shipped(profile)?, overrides),
        }
    }

    /// Any experiment file; its stem is the profile name. With `extends`, the files it
    /// extends are read first and this one's values merged over theirs.
    pub fn from_file(path: &Path) -> Result<Self> {
        Self::with_overrides(path, &[])
    }

    /// [`Self::from_file`], then each of `overrides` over the result, in order.
    pub fn with_overrides(path: &Path, overrides: &[Override]) -> Result<Self> {
        let profile =
            path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let (mut merged, sources) = read_extended(path)?;
        let mut config: ExperimentConfig = serde_json::from_value(merged.clone())
            .with_context(|| format!("{}: invalid experiment config", path.display()))?;
        for o in overrides {
            profiles::merge(&mut merged, &o.as_json()?, "", profiles::NewKeys::Add)?;
            // Read after each one, so the error names the --set that broke it.
            config = serde_json::from_value(merged.clone()).with_context(|| {
                format!("{} with --set {o}: invalid experiment config", path.display())
            })?;
        }
        let exp = Self {
            profile,
            path: path.to_path_buf(),
            sources,
            overrides: overrides.to_vec(),
            config,
        };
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
            overrides: Vec::new(),
            config,
        };
        exp.validate()?;
        Ok(exp)
    }

    /// The file, and the `--set` changes over it, that an error about a value blames.
    fn origin(&self) -> String {
        let sets: String = self.overrides.iter().map(|o| format!(" --set {o}")).collect();
        match sets.is_empty() {
            true => self.path.display().to_string(),
            false => format!("{} with{sets}", self.path.display()),
        }
    }

    fn validate(&self) -> Result<()> {
        let (c, file) = (&self.config, self.origin());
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
        self.validate_image_augment()?;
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

    fn validate_image_augment(&self) -> Result<()> {
        let (a, file) = (&self.config.train.image_augment, self.origin());
        let key = "train.image_augment";
        for (name, x) in [
            ("brightness", a.brightness),
            ("contrast", a.contrast),
            ("saturation", a.saturation),
            ("erase_prob", a.erase_prob),
        ] {
            if !(0.0..=1.0).contains(&x) {
                bail!("{file}: {key}.{name} must be a number in [0, 1], got {x}");
            }
        }
        if !(0.0..=0.5).contains(&a.hue) {
            bail!(
                "{file}: {key}.hue must be a number in [0, 0.5] (a fraction of the hue circle), got {}",
                a.hue
            );
        }
        let size = self.config.demos.image_size;
        if 2 * a.shift >= size {
            bail!(
                "{file}: {key}.shift must be below half of demos.image_size ({size}), got {}",
                a.shift
            );
        }
        let [min, max] = a.erase_area;
        if !(min > 0.0 && min <= max && max <= 1.0) {
            bail!(
                "{file}: {key}.erase_area must be [min, max] fractions of the image with 0 < min <= max <= 1, got {:?}",
                a.erase_area
            );
        }
        let changes = a.brightness + a.contrast + a.saturation + a.hue + a.erase_prob;
        if a.copies > 0 && changes == 0.0 && a.shift == 0 {
            bail!(
                "{file}: {key}.copies is {}, but every augmentation is off (brightness, contrast, saturation, hue, shift and erase_prob are 0): set one, or copies = 0",
                a.copies
            );
        }
        Ok(())
    }

    /// The profile name and each `--set` change, as a folder name: `quick-seed1`,
    /// `quick-train.steps800`.
    pub fn run_name(&self) -> String {
        let mut name = self.profile.clone();
        for o in &self.overrides {
            let text = format!("{}{}", o.key.join("."), o.value);
            name.push('-');
            name.extend(text.chars().filter(|c| c.is_ascii_alphanumeric() || "._".contains(*c)));
        }
        name
    }

    /// The experiment as one file that needs no other: the files it was read from and the
    /// `--set` changes as comments, then every value (defaults included) as TOML.
    pub fn resolved_toml(&self) -> Result<String> {
        let mut out = String::new();
        for file in &self.sources {
            out += &format!("# read from {}\n", file.display());
        }
        for o in &self.overrides {
            out += &format!("# --set {o}\n");
        }
        out += &format!("# model profile: {}\n", self.model_profile());
        let mut config = self.config.clone();
        config.model_profile = Some(self.model_profile().to_string());
        let values = toml::to_string(&config).with_context(|| {
            format!("{}: writing the resolved config as TOML", self.path.display())
        })?;
        Ok(out + &values)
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

    /// The table of `configs/policies/<policy>.toml` this experiment's models use: the
    /// `model_profile` a file of the chain sets, else the profile of the file the chain starts
    /// from, so that a file extending another trains the same models.
    pub fn model_profile(&self) -> &str {
        let base = match self.sources.as_slice() {
            [first, _, ..] => first.file_stem().and_then(|s| s.to_str()),
            _ => None,
        };
        self.config.model_profile.as_deref().or(base).unwrap_or(&self.profile)
    }
}

/// `configs/experiment/<profile>.toml`.
fn shipped(profile: &str) -> Result<PathBuf> {
    Ok(checkout::configs()?.join("experiment").join(format!("{profile}.toml")))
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
mod tests;
