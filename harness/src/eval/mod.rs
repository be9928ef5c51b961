//! The eval stage: every policy of the experiment, and the `expert` and `noop` bounds, on every
//! (task, variant, seed) cell, in MuJoCo, one row per episode into the journal.
//!
//! One worker per rayon thread, each with its own environments and its own copy of each
//! policy, pulls episodes from a shared list; an episode's result depends only on its seed
//! (the policy's noise is reseeded from it), not on which worker ran it or what ran before.
//! Episodes already in the journal are not run again.

pub mod controller;
pub mod journal;
pub mod probe;
pub mod readout;
pub mod recording;

use std::collections::hash_map::Entry;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use policies::standardizer::{EmbodimentStats, Standardizer};
use policies::zoo::{BoxedPolicy, PolicyConfig, checkpoint_config};
use rayon::prelude::*;
use tasks::StepType;
use tasks::task::{Catalog, TaskEnv, TaskName, Variant};

use crate::experiment::Experiment;
use crate::experiment::model::{frozen_encoder_of, inputs_of};
use crate::features::{self, EncoderSpec, FrozenImageEncoder};
use crate::provenance::ModelProvenance;
use crate::train::checkpoint;
use crate::train::embodiment::EMBODIMENT;
use crate::train::language::{self, PromptEncoder};
use controller::{Controller, EXPERT, ExpertController, NOOP, NoopController, PolicyController};
use journal::{EpisodeRow, Journal};
use recording::{Summary, Trace};

/// One episode to run.
#[derive(Debug, Clone, PartialEq)]
pub struct Job {
    pub policy: String,
    pub task: TaskName,
    pub variant: Variant,
    pub seed: u64,
}

impl Job {
    fn key(&self) -> journal::Key {
        (self.policy.clone(), self.task.name().into(), self.variant.name().into(), self.seed)
    }
}

/// Every episode of the experiment's eval for the given policies, then (with `bounds`) the
/// scripted expert and no-op bounds.
pub fn jobs(exp: &Experiment, policies: &[String], bounds: bool) -> Vec<Job> {
    let e = &exp.config.eval;
    let bound_names: &[&str] = if bounds { &[EXPERT, NOOP] } else { &[] };
    let names = policies.iter().map(String::as_str).chain(bound_names.iter().copied());
    names
        .flat_map(|policy| {
            exp.config.tasks.iter().flat_map(move |&task| {
                e.variants.iter().flat_map(move |&variant| {
                    (e.seed_start..e.seed_start + e.episodes_per_cell).map(move |seed| Job {
                        policy: policy.to_string(),
                        task,
                        variant,
                        seed,
                    })
                })
            })
        })
        .collect()
}

/// A trained policy's checkpoint, read once and shared by the workers (each loads its own
/// copy of the weights).
pub struct Checkpoint {
    pub name: String,
    pub dir: PathBuf,
    config: PolicyConfig,
    standardizer: Standardizer,
    prompts: PromptEncoder,
    /// The frozen image encoder of a policy trained on its tokens.
    encoder: Option<Arc<dyn FrozenImageEncoder>>,
    /// `config` differs from the checkpoint's own by [`Checkpoint::with_override`].
    overridden: bool,
    /// What produced the weights, written into every episode row.
    pub provenance: ModelProvenance,
}

impl Checkpoint {
    /// The EMA weights in `dir` (a training run's `final/`) under the configuration they were
    /// trained with (its config.json), not configs/policies/ as it reads now: a policy file
    /// edited while a run trains does not change what that run evaluates.
    pub fn open(name: &str, dir: &Path) -> Result<Self> {
        let config = checkpoint_config(dir)
            .with_context(|| format!("opening the checkpoint {}", dir.display()))?;
        if config.name() != crate::experiment::config::base_policy(name) {
            bail!("{}: holds a {} checkpoint, not {name}", dir.display(), config.name());
        }
        // Fails early, naming the file, if the weights do not fit the configuration.
        let params = config
            .load(dir, &Device::Cpu)
            .with_context(|| format!("loading {}", dir.display()))?
            .num_params();
        let standardizer = checkpoint::read(dir)?.standardizer;
        let (language, _) = inputs_of(&config);
        let prompts = PromptEncoder::for_model(language, &Device::Cpu)?;
        if !language::read_spec(dir)?.same_encoding(prompts.spec()) {
            bail!(
                "{}: the prompts were encoded differently in training (language.json)",
                dir.display()
            );
        }
        let encoder: Option<Arc<dyn FrozenImageEncoder>> =
            frozen_encoder_of(&config)?.map(Arc::from);
        let trained = EncoderSpec::read(dir)?;
        if trained.as_ref() != encoder.as_ref().map(|e| e.spec()) {
            bail!(
                "{}: trained on the tokens of {:?}, but this evaluation would use {:?} ({})",
                dir.display(),
                trained,
                encoder.as_ref().map(|e| e.spec()),
                features::FILE
            );
        }
        let seed = config.config_json()["seed"]
            .as_u64()
            .with_context(|| format!("{}: the config has no seed", dir.display()))?;
        let provenance = ModelProvenance::of_checkpoint(dir, seed, params)?;
        Ok(Self {
            name: name.into(),
            dir: dir.to_path_buf(),
            config,
            standardizer,
            prompts,
            encoder,
            overridden: false,
            provenance,
        })
    }

    /// The statistics the policy reads and writes `task`'s states and actions in.
    pub fn stats(&self, task: TaskName) -> Result<&EmbodimentStats> {
        self.standardizer
            .for_task(EMBODIMENT, task.name())
            .with_context(|| format!("{}: statistics for {}", self.dir.display(), task.name()))
    }

    /// The same weights under a configuration with `over`'s keys changed, for settings that
    /// only matter at inference (the sampler's spacing or step count); a change the weights do
    /// not fit fails here, naming the checkpoint.
    pub fn with_override(mut self, over: &serde_json::Value) -> Result<Self> {
        self.config = crate::profiles::overlay(&self.config, over).with_context(|| {
            format!("{}: overriding its config with {over}", self.dir.display())
        })?;
        self.overridden = true;
        self.load().with_context(|| format!("loading {} with {over}", self.dir.display()))?;
        Ok(self)
    }

    fn load(&self) -> Result<BoxedPolicy> {
        Ok(if self.overridden {
            self.config.load_weights_of(&self.dir, &Device::Cpu)?
        } else {
            self.config.load(&self.dir, &Device::Cpu)?
        })
    }
}

/// Runs every episode of the checkpoints' policies (and with `bounds` the expert's and no-op's)
/// on the experiment's tasks, variants and seeds that is not yet in `out`'s journal, each row
/// naming `revision` as the code that ran it; returns all rows of these episodes.
pub fn run(
    exp: &Experiment,
    checkpoints: &[Checkpoint],
    bounds: bool,
    out: &Path,
    revision: &str,
) -> Result<Vec<EpisodeRow>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let names: Vec<String> = checkpoints.iter().map(|c| c.name.clone()).collect();
    let all = jobs(exp, &names, bounds);
    let (journal, done) = Journal::open(out)?;
    let done: HashMap<journal::Key, EpisodeRow> = done.into_iter().map(|r| (r.key(), r)).collect();
    let todo: Vec<&Job> = all.iter().filter(|j| !done.contains_key(&j.key())).collect();
    for job in &todo {
        if job.policy != EXPERT
            && job.policy != NOOP
            && !checkpoints.iter().any(|c| c.name == job.policy)
        {
            bail!("no checkpoint given for policy '{}'", job.policy);
        }
    }
    tracing::info!(
        "eval: {} episodes, {} already in {}",
        all.len(),
        all.len() - todo.len(),
        out.join(journal::FILE).display()
    );

    let bar = ProgressBar::new(all.len() as u64).with_style(
        ProgressStyle::with_template("eval [{bar:30}] {pos}/{len} {elapsed} eta {eta} {msg}")
            .expect("valid template"),
    );
    bar.set_position((all.len() - todo.len()) as u64);
    let journal = Mutex::new(journal);
    let (next, failed) = (AtomicUsize::new(0), AtomicBool::new(false));
    let successes: Mutex<BTreeMap<String, (usize, usize)>> = Mutex::new(BTreeMap::new());
    let workers = rayon::current_num_threads().min(todo.len()).max(1);
    (0..workers).into_par_iter().try_for_each(|_| -> Result<()> {
        let mut worker = Worker::new(exp, checkpoints, revision);
        while !failed.load(Ordering::Relaxed) {
            let Some(job) = todo.get(next.fetch_add(1, Ordering::Relaxed)) else { break };
            let row = worker.episode(job, out).with_context(|| {
                format!(
                    "{} on {} / {} seed {}",
                    job.policy,
                    job.task.name(),
                    job.variant.name(),
                    job.seed
                )
            });
            let row = row.inspect_err(|_| failed.store(true, Ordering::Relaxed))?;
            journal.lock().expect("journal lock").append(&row)?;
            let mut s = successes.lock().expect("tally lock");
            let t = s.entry(row.policy.clone()).or_default();
            *t = (t.0 + row.success as usize, t.1 + 1);
            bar.set_message(
                s.iter().map(|(p, (k, n))| format!("{p} {k}/{n}")).collect::<Vec<_>>().join(" "),
            );
            bar.inc(1);
            // Without a terminal the bar is hidden: say where the eval is every tenth.
            let tenth = (all.len() as u64 / 10).max(1);
            if bar.is_hidden() && bar.position().is_multiple_of(tenth) {
                tracing::info!(
                    "eval {}/{} episodes ({:.0?}); successes this run: {}",
                    bar.position(),
                    all.len(),
                    bar.elapsed(),
                    bar.message()
                );
            }
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    let (rows, _) = journal::read_rows(&out.join(journal::FILE))?;
    let wanted: std::collections::HashSet<journal::Key> = all.iter().map(Job::key).collect();
    Ok(rows.into_iter().filter(|r| wanted.contains(&r.key())).collect())
}

/// One rayon thread's environments and policy copies.
struct Worker<'a> {
    exp: &'a Experiment,
    revision: &'a str,
    checkpoints: &'a [Checkpoint],
    catalog: Catalog,
    /// Keyed by (task, variant, rendered?).
    envs: HashMap<(TaskName, Variant, bool), TaskEnv>,
    models: HashMap<String, BoxedPolicy>,
}

impl<'a> Worker<'a> {
    fn new(exp: &'a Experiment, checkpoints: &'a [Checkpoint], revision: &'a str) -> Self {
        Self {
            exp,
            revision,
            checkpoints,
            catalog: Catalog::builtin(),
            envs: HashMap::new(),
            models: HashMap::new(),
        }
    }

    fn episode(&mut self, job: &Job, out: &Path) -> Result<EpisodeRow> {
        let (exp, checkpoints) = (self.exp, self.checkpoints);
        let checkpoint = checkpoints.iter().find(|c| c.name == job.policy);
        if let Some(c) = checkpoint
            && !self.models.contains_key(&c.name)
        {
            self.models.insert(c.name.clone(), c.load()?);
        }
        let mut ctl: Box<dyn Controller + '_> = match (checkpoint, job.policy.as_str()) {
            (Some(c), _) => {
                let model = self.models[&c.name].as_ref();
                let encoder = c.encoder.as_deref();
                Box::new(PolicyController::new(
                    model,
                    c.stats(job.task)?,
                    &c.prompts,
                    encoder,
                    c.config.obs_horizon(),
                    exp.config.eval.execute_steps,
                ))
            }
            (None, EXPERT) => Box::new(ExpertController::default()),
            (None, _) => Box::new(NoopController::default()),
        };
        // The bounds never look, so they run without cameras (drawing is a large part of an episode's
        // time). A failed expert episode runs again with them for its recording: the same seed
        // and actions give the same physics. noop's failures are not recorded.
        let looks = checkpoint.is_some();
        let env = task_env(&mut self.envs, &self.catalog, exp, job, looks)?;
        let mut trace = looks.then(Trace::default);
        let start = Instant::now();
        let ended = rollout(env, ctl.as_mut(), job.seed, trace.as_mut())?;
        let wall_s = start.elapsed().as_secs_f64();
        let (act_seconds, calls) = ctl.inference();
        let mut row = EpisodeRow {
            policy: job.policy.clone(),
            task: job.task.name().into(),
            variant: job.variant.name().into(),
            seed: job.seed,
            success: ended.success,
            steps: ended.steps,
            failed_stage: ended.failure.clone(),
            wall_s,
            act_s: (calls > 0).then(|| act_seconds / calls as f64),
            rrd: None,
            revision: self.revision.to_string(),
            model: checkpoint.map(|c| c.provenance.clone()),
        };
        if let Some(failure) = &ended.failure
            && job.policy != NOOP
        {
            let env = task_env(&mut self.envs, &self.catalog, exp, job, true)?;
            let trace = match trace {
                Some(trace) => trace,
                None => {
                    let mut trace = Trace::default();
                    let again = rollout(env, ctl.as_mut(), job.seed, Some(&mut trace))?;
                    if (again.steps, &again.failure) != (ended.steps, &ended.failure) {
                        bail!(
                            "replaying with cameras ended after {} steps at {:?}, not {} at {failure:?}",
                            again.steps,
                            again.failure,
                            ended.steps
                        );
                    }
                    trace
                }
            };
            let rel = format!(
                "rrd/{}/{}_{}_{:06}.rrd",
                job.policy,
                job.task.name(),
                job.variant.name(),
                job.seed
            );
            let title = format!(
                "{} on {} / {} seed {} ({})",
                job.policy,
                job.task.name(),
                job.variant.name(),
                job.seed,
                ended.prompt
            );
            let cameras = env.env().config().cameras.clone();
            let reason =
                format!("failed after {} steps: stage '{failure}' not reached", ended.steps);
            recording::write(
                &out.join(&rel),
                &trace,
                &Summary { title, cameras: &cameras, failure: reason },
            )?;
            row.rrd = Some(rel);
        }
        Ok(row)
    }
}

/// The worker's environment for `job`'s (task, variant), with the experiment's cameras or none.
fn task_env<'e>(
    envs: &'e mut HashMap<(TaskName, Variant, bool), TaskEnv>,
    catalog: &Catalog,
    exp: &Experiment,
    job: &Job,
    rendered: bool,
) -> Result<&'e mut TaskEnv> {
    let key = (job.task, job.variant, rendered);
    Ok(match envs.entry(key) {
        Entry::Occupied(e) => e.into_mut(),
        Entry::Vacant(e) => {
            let mut cfg = exp.config.demos.env();
            if !rendered {
                cfg.cameras.clear();
            }
            e.insert(TaskEnv::new(job.task, job.variant, cfg, catalog.clone())?)
        }
    })
}

/// How a rollout ended.
pub struct Ended {
    pub success: bool,
    pub steps: usize,
    /// The first stage not reached, or "physics diverged".
    pub failure: Option<String>,
    pub prompt: &'static str,
}

/// Runs one episode of `seed` under `ctl` until success or the task's step limit.
pub fn rollout(
    env: &mut TaskEnv,
    ctl: &mut dyn Controller,
    seed: u64,
    mut trace: Option<&mut Trace>,
) -> Result<Ended> {
    let (mut ts, prompt) = env.reset(seed)?;
    ctl.reset(env, prompt, seed)?;
    let names = env.task().stages();
    let mut reached = env.progress().stages.clone();
    let mut steps = 0;
    while ts.step_type != StepType::Last {
        let action = ctl.act(env, &ts)?;
        if let Some(t) = trace.as_deref_mut() {
            if let Some(chunk) = ctl.take_plan() {
                t.plan(chunk);
            }
            t.step(&ts, &action);
        }
        ts = env.step(&action)?;
        steps += 1;
        for (i, (&now, was)) in env.progress().stages.iter().zip(reached.iter_mut()).enumerate() {
            if now && !*was {
                *was = true;
                if let Some(t) = trace.as_deref_mut() {
                    t.stage(names[i]);
                }
            }
        }
    }
    let failure = if ts.success {
        None
    } else if ts.info.diverged {
        Some("physics diverged".to_string())
    } else {
        env.progress().failed_stage(names).map(str::to_string)
    };
    Ok(Ended { success: ts.success, steps, failure, prompt })
}
