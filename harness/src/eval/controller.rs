//! What drives an eval episode: a trained policy under receding-horizon control, or one of the
//! two bounds that run beside it, the scripted expert (what the demonstrations did) and `noop`
//! (hold the reset pose: what doing nothing scores).
//!
//! The eval loop knows only [`Controller`]; a policy is reached through the `Policy` trait.

use std::collections::VecDeque;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use policies::policy::{Camera, ObsWindow, Policy, Prompt};
use policies::standardizer::{EmbodimentStats, NUM_SLOTS};
use tasks::TimeStep;
use tasks::arm::FINGER_TRAVEL;
use tasks::layout::PROPRIO_PER_ARM;
use tasks::task::{ScriptedExpert, TaskEnv};

use crate::features::{FrozenImageEncoder, encode_frames};
use crate::train::language::PromptEncoder;

/// The names of the two bound rows.
pub const EXPERT: &str = "expert";
pub const NOOP: &str = "noop";

pub trait Controller {
    /// Starts an episode: `env` has just been reset to `seed` and shows `prompt`.
    fn reset(&mut self, env: &TaskEnv, prompt: &str, seed: u64) -> Result<()>;
    /// The action to take from time step `ts`.
    fn act(&mut self, env: &TaskEnv, ts: &TimeStep) -> Result<Vec<f32>>;
    /// The chunk planned by the last `act`, in raw action units, if it replanned.
    fn take_plan(&mut self) -> Option<Vec<Vec<f32>>> {
        None
    }
    /// Seconds spent predicting chunks since `reset`, and how many were predicted.
    fn inference(&self) -> (f64, usize) {
        (0.0, 0)
    }
}

/// A trained policy: every `execute` steps it predicts a chunk of n actions from the last h
/// observations (the first repeated at the episode start, as in training) and executes the
/// first `execute` of them.
pub struct PolicyController<'a> {
    policy: &'a dyn Policy,
    stats: &'a EmbodimentStats,
    prompts: &'a PromptEncoder,
    /// Turns frames into tokens for a policy trained on a frozen encoder's tokens.
    encoder: Option<&'a dyn FrozenImageEncoder>,
    obs_horizon: usize,
    execute: usize,
    device: Device,
    prompt: Option<Prompt>,
    /// The last h observations: per camera [3, H, W] pixels or [N, D] tokens (`None`: a frame
    /// no chunk will be planned from), and standardized proprio.
    history: VecDeque<(Option<Vec<Tensor>>, Vec<f32>)>,
    /// The latest observation's raw proprio: what a relative chunk is measured from.
    state: Vec<f32>,
    queue: VecDeque<Vec<f32>>,
    plan: Option<Vec<Vec<f32>>>,
    seconds: f64,
    calls: usize,
}

impl<'a> PolicyController<'a> {
    pub fn new(
        policy: &'a dyn Policy,
        stats: &'a EmbodimentStats,
        prompts: &'a PromptEncoder,
        encoder: Option<&'a dyn FrozenImageEncoder>,
        obs_horizon: usize,
        execute: usize,
    ) -> Self {
        Self {
            policy,
            stats,
            prompts,
            encoder,
            obs_horizon,
            execute,
            device: Device::Cpu,
            prompt: None,
            history: VecDeque::new(),
            state: Vec::new(),
            queue: VecDeque::new(),
            plan: None,
            seconds: 0.0,
            calls: 0,
        }
    }

    /// Adds `ts` to the observation history without acting, as if the policy had been in
    /// control: a [`HandoverController`] keeps it watching while the expert drives.
    pub fn watch(&mut self, ts: &TimeStep) -> Result<()> {
        self.observe(ts)
    }

    fn observe(&mut self, ts: &TimeStep) -> Result<()> {
        let images = &ts.observation.images;
        // The next chunk is planned in `queue.len()` steps from the last h frames: a frame that
        // will not be among them is not worth a frozen-encoder pass.
        let needed = self.queue.len() < self.obs_horizon;
        let cameras: Option<Vec<Tensor>> = match self.encoder {
            // [1, cameras, N, D] -> one [N, D] per camera.
            Some(enc) if needed => Some(
                encode_frames(enc, std::slice::from_ref(images))?
                    .squeeze(0)?
                    .chunk(images.len(), 0)?
                    .into_iter()
                    .map(|t| t.squeeze(0))
                    .collect::<candle_core::Result<_>>()?,
            ),
            Some(_) => None,
            None => Some(
                images
                    .iter()
                    .map(|img| {
                        Ok(Tensor::from_vec(
                            img.to_chw(),
                            (3, img.height, img.width),
                            &self.device,
                        )?)
                    })
                    .collect::<Result<_>>()?,
            ),
        };
        let proprio = self.stats.state.standardize(&ts.observation.proprio)?;
        self.state.clone_from(&ts.observation.proprio);
        if self.history.is_empty() {
            for _ in 1..self.obs_horizon {
                self.history.push_back((cameras.clone(), proprio.clone()));
            }
        }
        self.history.push_back((cameras, proprio));
        while self.history.len() > self.obs_horizon {
            self.history.pop_front();
        }
        Ok(())
    }

    fn window(&self) -> Result<ObsWindow> {
        let (h, dev) = (self.obs_horizon, &self.device);
        let frames = self
            .history
            .iter()
            .map(|(cams, _)| cams.as_ref().context("a frame of the window was not encoded"))
            .collect::<Result<Vec<_>>>()?;
        let cameras = (0..frames[0].len())
            .map(|c| {
                let steps: Vec<&Tensor> = frames.iter().map(|cams| &cams[c]).collect();
                let window = Tensor::stack(&steps, 0)?.unsqueeze(0)?;
                Ok(if self.encoder.is_some() {
                    Camera::Tokens(window)
                } else {
                    Camera::Pixels(window)
                })
            })
            .collect::<Result<_>>()?;
        let proprio: Vec<f32> = self.history.iter().flat_map(|(_, p)| p.iter().copied()).collect();
        Ok(ObsWindow {
            cameras,
            proprio: Tensor::from_vec(proprio, (1, h, NUM_SLOTS), dev)?,
            proprio_mask: self.stats.state.mask_tensor(dev)?,
            embodiment: Some(crate::train::embodiment::MAIN_NUMBER),
        })
    }

    fn replan(&mut self, ts: &TimeStep) -> Result<()> {
        if ts.observation.images.is_empty() {
            bail!("the policy needs camera images; the eval env renders none");
        }
        let obs = self.window()?;
        let prompt = self.prompt.as_ref().context("reset before act")?;
        let start = Instant::now();
        let chunk = self.policy.act(&obs, prompt)?;
        self.seconds += start.elapsed().as_secs_f64();
        self.calls += 1;
        let rows = chunk.squeeze(0)?.to_vec2::<f32>()?;
        let actions = rows
            .iter()
            .map(|r| {
                Ok(self.stats.from_frame(&self.stats.action.destandardize(r)?, &self.state)?)
            })
            .collect::<Result<Vec<_>>>()?;
        if let Some((index, value)) =
            actions.iter().flatten().enumerate().find(|(_, v)| !v.is_finite())
        {
            bail!("the policy predicted a non-finite action ({value} at flat index {index})");
        }
        self.queue = actions.iter().take(self.execute).cloned().collect();
        self.plan = Some(actions);
        Ok(())
    }
}

impl Controller for PolicyController<'_> {
    fn reset(&mut self, _env: &TaskEnv, prompt: &str, seed: u64) -> Result<()> {
        self.prompt = Some(self.prompts.encode(&[prompt], &self.device)?);
        self.policy.reseed(seed);
        self.history.clear();
        self.queue.clear();
        self.plan = None;
        (self.seconds, self.calls) = (0.0, 0);
        Ok(())
    }

    fn act(&mut self, _env: &TaskEnv, ts: &TimeStep) -> Result<Vec<f32>> {
        self.observe(ts)?;
        if self.queue.is_empty() {
            self.replan(ts)?;
        }
        self.queue.pop_front().context("a chunk holds at least one action")
    }

    fn take_plan(&mut self) -> Option<Vec<Vec<f32>>> {
        self.plan.take()
    }

    fn inference(&self) -> (f64, usize) {
        (self.seconds, self.calls)
    }
}

/// The scripted expert that recorded the demonstrations.
#[derive(Default)]
pub struct ExpertController {
    expert: Option<ScriptedExpert>,
}

impl Controller for ExpertController {
    fn reset(&mut self, env: &TaskEnv, _prompt: &str, _seed: u64) -> Result<()> {
        self.expert = Some(env.expert());
        Ok(())
    }

    fn act(&mut self, _env: &TaskEnv, _ts: &TimeStep) -> Result<Vec<f32>> {
        Ok(self.expert.as_mut().context("reset before act")?.act())
    }
}

/// The scripted expert until the episode first reaches stage `stage` of its task, then the
/// policy, which has watched every frame: the policy's part is measured from states the
/// demonstrations pass through (`tenma probe --handover`), apart from how it gets there.
pub struct HandoverController<'a> {
    expert: ExpertController,
    policy: PolicyController<'a>,
    stage: usize,
    steps: usize,
    /// The step the policy took over at, once it has.
    pub handed_at: Option<usize>,
}

impl<'a> HandoverController<'a> {
    pub fn new(policy: PolicyController<'a>, stage: usize) -> Self {
        Self { expert: ExpertController::default(), policy, stage, steps: 0, handed_at: None }
    }
}

impl Controller for HandoverController<'_> {
    fn reset(&mut self, env: &TaskEnv, prompt: &str, seed: u64) -> Result<()> {
        (self.steps, self.handed_at) = (0, None);
        self.expert.reset(env, prompt, seed)?;
        self.policy.reset(env, prompt, seed)
    }

    fn act(&mut self, env: &TaskEnv, ts: &TimeStep) -> Result<Vec<f32>> {
        if self.handed_at.is_none() && env.progress().stages[self.stage] {
            self.handed_at = Some(self.steps);
        }
        self.steps += 1;
        if self.handed_at.is_some() {
            return self.policy.act(env, ts);
        }
        self.policy.watch(ts)?;
        self.expert.act(env, ts)
    }

    fn take_plan(&mut self) -> Option<Vec<Vec<f32>>> {
        self.policy.take_plan()
    }

    fn inference(&self) -> (f64, usize) {
        self.policy.inference()
    }
}

/// Holds both arms at their reset pose with the grippers as they were.
#[derive(Default)]
pub struct NoopController {
    hold: Vec<f32>,
}

impl Controller for NoopController {
    fn reset(&mut self, env: &TaskEnv, _prompt: &str, _seed: u64) -> Result<()> {
        self.hold = hold_action(&env.env().proprio());
        Ok(())
    }

    fn act(&mut self, _env: &TaskEnv, _ts: &TimeStep) -> Result<Vec<f32>> {
        Ok(self.hold.clone())
    }
}

/// The end-effector action that commands the pose and gripper opening in `proprio`.
fn hold_action(proprio: &[f32]) -> Vec<f32> {
    proprio
        .chunks_exact(PROPRIO_PER_ARM)
        .flat_map(|arm| {
            // [joint_pos 6, joint_vel 6, gripper, ee_pos 3, ee_rot6d 6] -> [ee_pos, ee_rot6d, gripper].
            let opening = (arm[12] as f64 / (2.0 * FINGER_TRAVEL)).clamp(0.0, 1.0) as f32;
            arm[13..22].iter().copied().chain([opening]).collect::<Vec<_>>()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::rollout;
    use tasks::EnvConfig;
    use tasks::task::{Catalog, TaskName, Variant};

    fn blind_env(task: TaskName) -> TaskEnv {
        let cfg = EnvConfig { cameras: vec![], ..EnvConfig::default() };
        TaskEnv::new(task, Variant::InDistribution, cfg, Catalog::builtin()).unwrap()
    }

    #[test]
    fn the_bounds_bracket_the_task() -> Result<()> {
        let mut env = blind_env(TaskName::PickCup);
        // The expert through the eval loop does what it does when recording demonstrations.
        let expert = rollout(&mut env, &mut ExpertController::default(), 3, None)?;
        let recorded = env.run_expert(3, |_, _| {})?;
        assert!(expert.success && recorded.success);
        assert_eq!(expert.steps, recorded.steps);

        // noop holds the reset pose: the tool centre points stay put and the task fails.
        let mut noop = NoopController::default();
        env.reset(3)?;
        let start = env.env().proprio();
        let ended = rollout(&mut env, &mut noop, 3, None)?;
        let end = env.env().proprio();
        assert!(!ended.success && ended.steps == env.task().max_steps(), "{:?}", ended.failure);
        assert_eq!(ended.failure.as_deref(), Some(env.task().stages()[0]));
        for arm in 0..2 {
            let tcp = |p: &[f32]| p[arm * PROPRIO_PER_ARM + 13..][..3].to_vec();
            let moved: f32 =
                tcp(&start).iter().zip(tcp(&end)).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
            assert!(moved < 0.01, "arm {arm} drifted {moved} m under noop");
        }
        Ok(())
    }

    /// The eval runs the expert without cameras and replays a failed episode with them for its
    /// recording; that replay must be the same episode.
    #[test]
    fn the_expert_does_the_same_with_and_without_cameras() -> Result<()> {
        // pour: twelve beans tumbling out of a tipped container, the most contact-rich task.
        let mut blind = blind_env(TaskName::Pour);
        let mut seen = TaskEnv::new(
            TaskName::Pour,
            Variant::InDistribution,
            EnvConfig::with_image_size(32),
            Catalog::builtin(),
        )?;
        let a = rollout(&mut blind, &mut ExpertController::default(), 5, None)?;
        let b = rollout(&mut seen, &mut ExpertController::default(), 5, None)?;
        assert_eq!((a.success, a.steps), (b.success, b.steps));
        assert_eq!(blind.env().proprio(), seen.env().proprio());
        Ok(())
    }
}
