//! The four bimanual tasks, each one readable unit: its objects, its reset, its success check
//! from simulator state, and its scripted expert.
//!
//! [`TaskEnv`] runs a task in an [`Env`]: every episode is rebuilt from (task, variant, seed).

pub mod expert;
pub mod objects;
pub mod pick_cup;
pub mod place_pan;
pub mod pour;
pub mod stirring;
pub mod variant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::arm::Side;
use crate::env::{Env, EnvConfig, StepType, TimeStep};
use crate::error::Result;
use crate::rotation::Vec3;
use crate::scene::{SceneXml, TABLE_HEIGHT};
use crate::sim::Sim;
pub use expert::{Plan, ScriptedExpert};
pub use variant::{Catalog, Family, Variant};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum TaskName {
    PickCup,
    Pour,
    PlacePan,
    Stirring,
}

impl TaskName {
    pub const ALL: [TaskName; 4] =
        [TaskName::PickCup, TaskName::Pour, TaskName::PlacePan, TaskName::Stirring];

    pub fn name(self) -> &'static str {
        match self {
            TaskName::PickCup => "pick_cup",
            TaskName::Pour => "pour",
            TaskName::PlacePan => "place_pan",
            TaskName::Stirring => "stirring",
        }
    }

    pub fn parse(s: &str) -> Option<TaskName> {
        TaskName::ALL.into_iter().find(|t| t.name() == s)
    }

    pub fn create(self) -> Box<dyn Task> {
        match self {
            TaskName::PickCup => Box::new(pick_cup::PickCup::default()),
            TaskName::Pour => Box::new(pour::Pour::default()),
            TaskName::PlacePan => Box::new(place_pan::PlacePan::default()),
            TaskName::Stirring => Box::new(stirring::Stirring::default()),
        }
    }
}

/// Stage flags of an episode so far, in the task's stage order, and whether it succeeded.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Progress {
    /// `stages[i]` is true once stage i has been reached at some step.
    pub stages: Vec<bool>,
    pub success: bool,
}

impl Progress {
    /// Latches this step's instantaneous flags into the episode's stage flags; the last stage
    /// is the success condition.
    pub fn latch<const N: usize>(stages: &mut [bool; N], now: [bool; N]) -> Progress {
        for (s, n) in stages.iter_mut().zip(now) {
            *s |= n;
        }
        Progress { stages: stages.to_vec(), success: stages[N - 1] }
    }

    /// The first stage not reached: the failure reason of an unsuccessful episode.
    pub fn failed_stage<'a>(&self, names: &[&'a str]) -> Option<&'a str> {
        if self.success {
            return None;
        }
        Some(self.stages.iter().position(|&s| !s).map_or("success", |i| names[i]))
    }
}

/// What a task is apart from any episode.
pub struct TaskSpec {
    pub name: TaskName,
    /// Ten paraphrases of the instruction; one is sampled per episode or training window.
    pub prompts: [&'static str; 10],
    /// Control steps before the episode is cut off.
    pub max_steps: usize,
    /// Names of the stages, in order; the last is the success condition itself.
    pub stages: &'static [&'static str],
}

pub trait Task {
    fn spec(&self) -> &'static TaskSpec;
    fn name(&self) -> TaskName {
        self.spec().name
    }
    fn prompts(&self) -> [&'static str; 10] {
        self.spec().prompts
    }
    fn max_steps(&self) -> usize {
        self.spec().max_steps
    }
    fn stages(&self) -> &'static [&'static str] {
        self.spec().stages
    }
    /// Samples this episode's objects and layout (from the variant's instances) into the scene.
    fn build(&mut self, scene: &mut SceneXml, draw: &mut Draw<'_>);
    /// Called on the compiled, reset scene: look up ids, clear timers and counters.
    fn bind(&mut self, sim: &Sim) -> Result<()>;
    /// Checks the simulator state after a control step and updates the stage flags.
    fn update(&mut self, sim: &Sim) -> Progress;
    /// The scripted expert's plan for this episode, from privileged state at reset.
    fn expert_plan(&self, sim: &Sim) -> Plan;
    /// Named quantities of the episode so far that say how near it came to success where the
    /// stages cannot (stirring: revolutions swept), for `tenma probe`; none by default.
    fn measures(&self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
}

/// Per-(task, variant) seed stream, so seed 0 of two tasks gives unrelated episodes.
fn episode_rng(task: TaskName, variant: Variant, seed: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream((task as u64) << 8 | variant as u64);
    rng
}

pub struct TaskEnv {
    env: Env,
    task: Box<dyn Task>,
    catalog: Catalog,
    variant: Variant,
    progress: Progress,
}

impl TaskEnv {
    pub fn new(task: TaskName, variant: Variant, cfg: EnvConfig, catalog: Catalog) -> Result<Self> {
        let task = task.create();
        let cfg = EnvConfig { max_steps: task.max_steps(), ..cfg };
        let env = Env::new(cfg)?;
        Ok(TaskEnv { env, task, catalog, variant, progress: Progress::default() })
    }

    pub fn env(&self) -> &Env {
        &self.env
    }
    pub fn env_mut(&mut self) -> &mut Env {
        &mut self.env
    }
    pub fn task(&self) -> &dyn Task {
        self.task.as_ref()
    }
    pub fn variant(&self) -> Variant {
        self.variant
    }
    pub fn progress(&self) -> &Progress {
        &self.progress
    }

    /// Builds and resets the episode of `seed`; returns the first time step and the prompt.
    pub fn reset(&mut self, seed: u64) -> Result<(TimeStep, &'static str)> {
        let mut rng = episode_rng(self.task.name(), self.variant, seed);
        let cfg = self.env.config();
        let params = self.catalog.scene(self.variant, &cfg.scene, &mut rng);
        let mut scene = SceneXml::new(params, [cfg.image_width, cfg.image_height]);
        scene.add_body(self.catalog.distractors(self.variant, &mut rng));
        let mut draw = Draw { catalog: &self.catalog, variant: self.variant, rng: &mut rng };
        self.task.build(&mut scene, &mut draw);
        self.env.load_scene(&scene)?;
        let ts = self.env.reset(seed)?;
        self.task.bind(self.env.sim())?;
        self.progress = self.task.update(self.env.sim());
        let prompts = self.task.prompts();
        let prompt = prompts[(seed % prompts.len() as u64) as usize];
        Ok((ts, prompt))
    }

    /// Steps the env and the task's checks; the episode ends on success or at max steps.
    pub fn step(&mut self, action: &[f32]) -> Result<TimeStep> {
        let mut ts = self.env.step(action)?;
        self.progress = self.task.update(self.env.sim());
        ts.success = self.progress.success;
        ts.reward = if ts.success { 1.0 } else { 0.0 };
        if ts.success {
            ts.step_type = StepType::Last;
        }
        Ok(ts)
    }

    pub fn expert(&self) -> ScriptedExpert {
        ScriptedExpert::new(self.task.expert_plan(self.env.sim()))
    }

    /// Runs the scripted expert on the episode of `seed` until success or the step limit.
    /// `on_step(observation time step, action)` sees every observation with the action taken
    /// from it, which is what a demonstration records.
    pub fn run_expert(
        &mut self,
        seed: u64,
        mut on_step: impl FnMut(&TimeStep, &[f32]),
    ) -> Result<Outcome> {
        let (mut ts, prompt) = self.reset(seed)?;
        let mut expert = self.expert();
        let mut steps = 0;
        while ts.step_type != StepType::Last {
            let action = expert.act();
            on_step(&ts, &action);
            ts = self.step(&action)?;
            steps += 1;
        }
        Ok(Outcome {
            success: ts.success,
            steps,
            failed_stage: self.progress.failed_stage(self.task.stages()),
            prompt,
        })
    }
}

/// How an episode ended.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub success: bool,
    pub steps: usize,
    /// The first stage not reached, for a failed episode.
    pub failed_stage: Option<&'static str>,
    pub prompt: &'static str,
}

/// One episode's random draws for a task's `build`, taken in the order it asks for them (that
/// order is part of what a seed means).
pub struct Draw<'a> {
    pub catalog: &'a Catalog,
    variant: Variant,
    rng: &'a mut ChaCha8Rng,
}

impl Draw<'_> {
    /// One of the variant's instances of a catalog family (`|c| &c.cup`).
    pub fn instance<T: Clone>(&mut self, family: impl FnOnce(&Catalog) -> &Family<T>) -> T {
        family(self.catalog).sample(self.variant, self.rng).clone()
    }

    /// The arm that does this episode's task, and the sign of y on its half of the table.
    pub fn side(&mut self) -> (Side, f64) {
        if self.rng.random_bool(0.5) { (Side::Left, 1.0) } else { (Side::Right, -1.0) }
    }

    /// How far the scene shift moves the whole layout (zero in the other variants).
    pub fn layout_offset(&mut self) -> Vec3 {
        self.catalog.layout_offset(self.variant, self.rng)
    }

    /// A uniform draw from `range`.
    pub fn uniform(&mut self, range: std::ops::Range<f64>) -> f64 {
        self.rng.random_range(range)
    }
}

/// Height of a point above the table top.
pub fn above_table(z: f64) -> f64 {
    z - TABLE_HEIGHT
}
