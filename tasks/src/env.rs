//! The dm_env-style environment: `reset(seed)` and `step(action)` return a [`TimeStep`].
//!
//! An action is held for one control period (1 / control_hz): the joint targets it implies are
//! ramped linearly over the period's physics steps so the servos never see a step input.
//! Everything about an episode follows from the config and the seed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::arm::{self, DOF, Side};
use crate::camera::CameraRig;
use crate::error::{Result, SimError};
use crate::ik::IkParams;
use crate::image::Image;
use crate::layout::{self, ActionMode, ArraySpec, PROPRIO_DIM};
use crate::rotation::{from_rot6d, to_rot6d};
use crate::scene::{CAMERAS, SceneParams, SceneXml};
use crate::sim::{Pose, Sim};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    pub image_width: usize,
    pub image_height: usize,
    /// Cameras to render, from `scene::CAMERAS`; empty renders nothing (experts, benchmarks).
    pub cameras: Vec<String>,
    pub control_hz: f64,
    pub physics_dt: f64,
    pub action_mode: ActionMode,
    /// The episode ends (step type `Last`) after this many control steps.
    pub max_steps: usize,
    /// Uniform noise (radians) on the home joint angles at reset. Small: every camera sees the
    /// arms, so a larger jitter (0.03 rad per joint moves a wrist camera by centimetres) names
    /// each scene in the images, and a policy trained on a hundred scenes memorised that instead
    /// of reading where the object stands (results/ablations/pick_cup_small/).
    pub initial_joint_noise: f64,
    pub scene: SceneParams,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            image_width: 96,
            image_height: 96,
            cameras: CAMERAS.iter().map(|c| c.to_string()).collect(),
            control_hz: 10.0,
            physics_dt: 0.002,
            action_mode: ActionMode::EndEffector,
            max_steps: 400,
            initial_joint_noise: 0.005,
            scene: SceneParams::default(),
        }
    }
}

impl EnvConfig {
    /// The default environment with square camera images of `size` pixels.
    pub fn with_image_size(size: usize) -> Self {
        EnvConfig { image_width: size, image_height: size, ..EnvConfig::default() }
    }

    /// Physics steps per control step.
    pub fn substeps(&self) -> usize {
        (1.0 / (self.control_hz * self.physics_dt)).round() as usize
    }

    fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(SimError::Config(msg));
        if self.image_width == 0
            || self.image_height == 0
            || self.image_width > 4096
            || self.image_height > 4096
        {
            return bad(format!(
                "image size {}x{} must be within 1..=4096",
                self.image_width, self.image_height
            ));
        }
        if let Some(c) = self.cameras.iter().find(|c| !CAMERAS.contains(&c.as_str())) {
            return bad(format!("unknown camera '{c}' (cameras are {CAMERAS:?})"));
        }
        if !(self.physics_dt > 0.0 && self.control_hz > 0.0) || self.substeps() == 0 {
            return bad(format!(
                "control_hz = {} and physics_dt = {} give no physics step per control step",
                self.control_hz, self.physics_dt
            ));
        }
        if self.max_steps == 0 {
            return bad("max_steps must be at least 1".into());
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepType {
    First,
    Mid,
    Last,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// One image per configured camera, in config order.
    pub images: Vec<Image>,
    /// See `layout` for the order of the entries.
    pub proprio: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct StepInfo {
    pub step: usize,
    pub time: f64,
    /// Residual of the last IK solve per arm (metres, radians); zero in joint mode.
    pub ik_pos_error: [f64; 2],
    pub ik_rot_error: [f64; 2],
    /// True when the physics state stopped being finite; the episode ends then.
    pub diverged: bool,
}

#[derive(Clone, Debug, PartialEq)]
pub struct TimeStep {
    pub step_type: StepType,
    pub observation: Observation,
    pub reward: f32,
    pub success: bool,
    pub info: StepInfo,
}

/// One arm's share of an action.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ArmCommand {
    EndEffector { pose: Pose, gripper: f64 },
    Joint { q: [f64; DOF], gripper: f64 },
}

fn compile(scene: &SceneXml, physics_dt: f64) -> Result<Sim> {
    let mut sim = Sim::from_xml(&scene.to_xml())?;
    // SAFETY: the timestep is a scalar option; no size changes.
    unsafe { sim.data_mut().model_mut() }.opt_mut().timestep = physics_dt;
    Ok(sim)
}

pub struct Env {
    cfg: EnvConfig,
    sim: Sim,
    rig: Option<CameraRig>,
    ik: IkParams,
    /// The joint targets of the last action, per arm: where the next ramp starts.
    targets: [[f64; DOF]; 2],
    step: usize,
    running: bool,
}

impl Env {
    pub fn new(cfg: EnvConfig) -> Result<Self> {
        Self::with_scene(
            cfg.clone(),
            SceneXml::new(cfg.scene.clone(), [cfg.image_width, cfg.image_height]),
        )
    }

    /// An environment over a scene that a task has added objects to.
    pub fn with_scene(cfg: EnvConfig, scene: SceneXml) -> Result<Self> {
        cfg.validate()?;
        let sim = compile(&scene, cfg.physics_dt)?;
        let rig = if cfg.cameras.is_empty() {
            None
        } else {
            let names: Vec<&str> = cfg.cameras.iter().map(String::as_str).collect();
            Some(CameraRig::new(sim.model(), &names, cfg.image_width, cfg.image_height)?)
        };
        Ok(Env {
            cfg,
            sim,
            rig,
            ik: IkParams::default(),
            targets: [arm::HOME; 2],
            step: 0,
            running: false,
        })
    }

    /// Swaps in a new scene (a task's objects for the next episode), keeping the renderer.
    pub fn load_scene(&mut self, scene: &SceneXml) -> Result<()> {
        self.sim = compile(scene, self.cfg.physics_dt)?;
        self.running = false;
        Ok(())
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }
    pub fn sim(&self) -> &Sim {
        &self.sim
    }
    /// Direct access for tasks and tests (scene editing, privileged state).
    pub fn sim_mut(&mut self) -> &mut Sim {
        &mut self.sim
    }

    pub fn observation_spec(&self) -> Vec<ArraySpec> {
        let mut specs: Vec<ArraySpec> = self
            .cfg
            .cameras
            .iter()
            .map(|c| layout::image_spec(c, self.cfg.image_width, self.cfg.image_height))
            .collect();
        specs.push(layout::proprio_spec());
        specs
    }

    pub fn action_spec(&self) -> ArraySpec {
        layout::action_spec(self.cfg.action_mode)
    }

    pub fn reset(&mut self, seed: u64) -> Result<TimeStep> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.sim.reset();
        let noise = self.cfg.initial_joint_noise;
        for side in Side::BOTH {
            let q: [f64; DOF] =
                std::array::from_fn(|i| arm::HOME[i] + rng.random_range(-noise..=noise));
            self.sim.set_arm_qpos(side, &q);
            self.sim.place_gripper(side, 1.0);
            self.targets[side.index()] = q;
        }
        self.sim.forward();
        self.step = 0;
        self.running = true;
        self.time_step(StepType::First, [0.0; 2], [0.0; 2])
    }

    /// Decodes a flat action (see `layout`) into per-arm commands, checking its size and values.
    pub fn decode_action(&self, action: &[f32]) -> Result<[ArmCommand; 2]> {
        let mode = self.cfg.action_mode;
        if action.len() != mode.dim() {
            return Err(SimError::ActionSize {
                mode: mode.name(),
                expected: mode.dim(),
                got: action.len(),
            });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            let name = self.action_spec().element_names[index].clone();
            return Err(SimError::ActionNotFinite { index, name, value });
        }
        Ok(std::array::from_fn(|arm_index| {
            let a: Vec<f64> = action[arm_index * mode.per_arm()..(arm_index + 1) * mode.per_arm()]
                .iter()
                .map(|&v| v as f64)
                .collect();
            match mode {
                ActionMode::EndEffector => ArmCommand::EndEffector {
                    pose: Pose {
                        pos: std::array::from_fn(|i| {
                            a[i].clamp(layout::WORKSPACE_MIN[i], layout::WORKSPACE_MAX[i])
                        }),
                        rot: from_rot6d(&[a[3], a[4], a[5], a[6], a[7], a[8]]),
                    },
                    gripper: a[9],
                },
                ActionMode::Joint => {
                    ArmCommand::Joint { q: std::array::from_fn(|i| a[i]), gripper: a[DOF] }
                }
            }
        }))
    }

    pub fn step(&mut self, action: &[f32]) -> Result<TimeStep> {
        if !self.running {
            return Err(SimError::NeedsReset);
        }
        let commands = self.decode_action(action)?;
        let mut pos_err = [0.0; 2];
        let mut rot_err = [0.0; 2];
        let mut goals = self.targets;
        for side in Side::BOTH {
            let i = side.index();
            let (q, gripper) = match commands[i] {
                ArmCommand::EndEffector { pose, gripper } => {
                    let solution = self.sim.solve_ik(side, &pose, &self.targets[i], &self.ik);
                    pos_err[i] = solution.pos_error;
                    rot_err[i] = solution.rot_error;
                    (
                        solution
                            .q
                            .try_into()
                            .expect("a solution has an angle per joint of the arm"),
                        gripper,
                    )
                }
                ArmCommand::Joint { q, gripper } => {
                    let range = self.sim.arm(side).range;
                    (std::array::from_fn(|j| q[j].clamp(range[j][0], range[j][1])), gripper)
                }
            };
            goals[i] = q;
            self.sim.set_gripper_ctrl(side, gripper);
        }
        let n = self.cfg.substeps();
        for k in 1..=n {
            let f = k as f64 / n as f64;
            for side in Side::BOTH {
                let (from, to) = (self.targets[side.index()], goals[side.index()]);
                let q: [f64; DOF] = std::array::from_fn(|j| from[j] + f * (to[j] - from[j]));
                self.sim.set_arm_ctrl(side, &q);
            }
            self.sim.step();
        }
        self.targets = goals;
        self.step += 1;
        let diverged = !self.sim.state_is_finite();
        let last = diverged || self.step >= self.cfg.max_steps;
        if last {
            self.running = false;
        }
        let mut ts =
            self.time_step(if last { StepType::Last } else { StepType::Mid }, pos_err, rot_err)?;
        ts.info.diverged = diverged;
        Ok(ts)
    }

    /// Proprioception at the current state, in `layout` order.
    pub fn proprio(&self) -> Vec<f32> {
        let mut p = Vec::with_capacity(PROPRIO_DIM);
        for side in Side::BOTH {
            p.extend(self.sim.arm_qpos(side).iter().map(|&v| v as f32));
            p.extend(self.sim.arm_qvel(side).iter().map(|&v| v as f32));
            p.push(self.sim.gripper_opening(side) as f32);
            let pose = self.sim.tcp_pose(side);
            p.extend(pose.pos.iter().map(|&v| v as f32));
            p.extend(to_rot6d(&pose.rot).iter().map(|&v| v as f32));
        }
        p
    }

    /// Renders the configured cameras at the current state.
    pub fn render(&mut self) -> Result<Vec<Image>> {
        match &mut self.rig {
            Some(rig) => rig.render(self.sim.data_mut()),
            None => Ok(Vec::new()),
        }
    }

    fn time_step(
        &mut self,
        step_type: StepType,
        ik_pos_error: [f64; 2],
        ik_rot_error: [f64; 2],
    ) -> Result<TimeStep> {
        let images = self.render()?;
        Ok(TimeStep {
            step_type,
            observation: Observation { images, proprio: self.proprio() },
            reward: 0.0,
            success: false,
            info: StepInfo {
                step: self.step,
                time: self.sim.data().time(),
                ik_pos_error,
                ik_rot_error,
                diverged: false,
            },
        })
    }
}
