//! The experiment file's tables, `configs/experiment/<profile>.toml`: what a run trains on and
//! how (tasks, demonstrations, schedule) and how the later eval stage scores it.
//!
//! Every key has a default (the paper's value where the paper gives one), so a profile lists
//! only what differs; unknown keys are rejected.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::PathBuf;

use policies::diffusion::DiffusionRecipe;
use policies::inputs::FrozenEncoder;
use policies::standardizer::{ActionFrame, StatsScope};
use serde::{Deserialize, Serialize};
use tasks::EnvConfig;
use tasks::scene::CameraPose;
use tasks::task::{TaskName, Variant};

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
    /// (`augment::hide_proprio`); 0 = never (the paper).
    pub proprio_dropout: f64,
    /// Initial-state noise augmentation (`augment::jitter_proprio`): each training window's
    /// proprioception moves by Gaussian noise of this many times the spread of the episodes'
    /// first states, per slot; 0 = none (the paper). Why: the seeded reset noise makes each
    /// episode's state a fingerprint of its scene (a joint the experts never move spans [-1, 1]
    /// after min-max scaling on its reset noise alone), and a model can memorise which arm goes
    /// from that fingerprint instead of reading the cameras
    /// (`results/ablations/pick_cup_fingerprint/`).
    pub proprio_noise: f64,
    /// Random-shift augmentation: each training window's camera images move by up to this many
    /// pixels in x and y (`augment::shift_images`); 0 = none (the paper).
    pub image_shift: usize,
    /// Colour, shift and erasing augmentation of the camera images, before a frozen image
    /// encoder as well as for pixel inputs (`train::image_augment`); off by default (the paper).
    pub image_augment: ImageAugmentConfig,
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
    /// Where action chunks' end-effector positions are measured from: `absolute` (world
    /// coordinates, the paper) or `relative` (from the tool centre point at the observation
    /// the chunk is predicted from; `policies::standardizer::ActionFrame` says why), in the
    /// pretraining corpus as in the demos (joint-space actions have no positions to move).
    pub action_frame: ActionFrame,
    /// Each step's batch is split into this many equal parts whose forward and backward passes
    /// run in parallel, one per core, and whose gradients are averaged (`Trainer::
    /// sharded_gradients`); 1 = one pass over the whole batch. A fixed number rather than the
    /// core count, so a run's result does not depend on the machine.
    pub shards: usize,
    /// A checkpoint every this many steps (and always at the last step).
    pub checkpoint_every: usize,
}

/// `[train.image_augment]`: K augmented copies of every recorded frame beside the frame itself.
/// The scene-shift eval changes colours, lighting, the camera and adds distractors, none of which
/// frozen-encoder tokens of the recorded frames ever show; these are generic image-space ranges,
/// not the eval's. Every range is a maximum; each copy of each camera of an episode takes one draw
/// of them, the same at every frame (`train::image_augment` says how it is drawn and applied).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageAugmentConfig {
    /// K: augmented copies per recorded frame, each training window showing one of the K + 1
    /// (the recorded frames included) drawn uniformly. With frozen-encoder tokens each copy is
    /// encoded once into the feature cache (K + 1 times the fill's time and the tokens' memory);
    /// with pixel inputs a window drawn as a copy gets a fresh draw instead. 0 = off.
    pub copies: usize,
    /// The image times a factor from [1 - x, 1 + x] (torchvision `ColorJitter`); x in [0, 1].
    pub brightness: f64,
    /// The image blended with its mean grey level by a factor from [1 - x, 1 + x]; x in [0, 1].
    pub contrast: f64,
    /// Each pixel blended with its own grey level by a factor from [1 - x, 1 + x] (0 = grey);
    /// x in [0, 1].
    pub saturation: f64,
    /// The hue turned by a shift from [-x, x], as a fraction of the hue circle; x in [0, 0.5].
    pub hue: f64,
    /// Translation by up to this many pixels in x and in y, the edge pixels repeated into the
    /// gap (DrQ; Diffusion Policy's random crop); below half the image size.
    pub shift: usize,
    /// Probability that a copy's camera has a rectangle erased (random erasing) and filled
    /// with one random colour: a stand-in for distractors and occlusion; in [0, 1].
    pub erase_prob: f64,
    /// [min, max]: the erased rectangle's area as a fraction of the image, drawn uniformly
    /// (its aspect ratio log-uniformly from [1/3, 3]); 0 < min <= max <= 1.
    pub erase_area: [f64; 2],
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
            image_augment: ImageAugmentConfig::default(),
            first_frames: 0.0,
            task_weights: BTreeMap::new(),
            stats_scope: StatsScope::Embodiment,
            action_frame: ActionFrame::Absolute,
            shards: 1,
            checkpoint_every: 5_000,
        }
    }
}

impl Default for ImageAugmentConfig {
    /// Off, with torchvision `RandomErasing`'s area range for when erasing is turned on.
    fn default() -> Self {
        Self {
            copies: 0,
            brightness: 0.0,
            contrast: 0.0,
            saturation: 0.0,
            hue: 0.0,
            shift: 0,
            erase_prob: 0.0,
            erase_area: [0.02, 0.33],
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
