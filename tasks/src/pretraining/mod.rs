//! Tabletop pretraining tasks on the other embodiments (`embodiment`), each one readable unit
//! (scene, reset, success from the simulator, scripted expert) behind [`TabletopTask`], run on its world by
//! [`Tabletop`], which recording and the expert check use: `reach` (bring the tool to a red marker over the table),
//! `push` (slide a blue cube along the table onto a red marker), `pick` (lift the cube) and
//! `place` (put it on a red marker on the table). Arm 0 does the task; any other arm holds home.

mod carry;
mod push;
mod reach;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::camera::CameraRig;
use crate::embodiment::{CONTROL_HZ, Robot, RobotSim, robots_dir};
use crate::error::{Result, SimError};
use crate::ik::{Goal, IkParams};
use crate::record::{EpisodeMeta, EpisodeRecord, Frame};
use crate::rotation::{self, Mat3};
use crate::sim::Pose;

pub use carry::{
    Carry, PICK_HEIGHT, PICK_PROMPTS, PICK_STEPS, PLACE_PROMPTS, PLACE_STEPS, PLACE_TOLERANCE,
};
pub use push::{PUSH_PROMPTS, PUSH_STEPS, PUSH_TOLERANCE, Push};
pub use reach::{REACH_PROMPTS, REACH_STEPS, REACH_TOLERANCE, Reach};

/// The pretraining tasks, as episodes name them (`EpisodeMeta::task`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PretrainingTask {
    Reach,
    Push,
    Pick,
    Place,
}

impl PretrainingTask {
    pub const ALL: [PretrainingTask; 4] = [
        PretrainingTask::Reach,
        PretrainingTask::Push,
        PretrainingTask::Pick,
        PretrainingTask::Place,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PretrainingTask::Reach => "reach",
            PretrainingTask::Push => "push",
            PretrainingTask::Pick => "pick",
            PretrainingTask::Place => "place",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == s)
    }

    /// The task's ten instructions.
    pub fn prompts(self) -> [&'static str; 10] {
        match self {
            PretrainingTask::Reach => REACH_PROMPTS,
            PretrainingTask::Push => PUSH_PROMPTS,
            PretrainingTask::Pick => PICK_PROMPTS,
            PretrainingTask::Place => PLACE_PROMPTS,
        }
    }

    /// Control steps per episode.
    pub fn steps(self) -> usize {
        match self {
            PretrainingTask::Reach => REACH_STEPS,
            PretrainingTask::Push => PUSH_STEPS,
            PretrainingTask::Pick => PICK_STEPS,
            PretrainingTask::Place => PLACE_STEPS,
        }
    }

    /// The task on `robot`, with its world; fails for an embodiment whose arm 0 has no tool site
    /// or whose model cannot be built.
    pub fn create(self, robot: Robot) -> Result<Tabletop> {
        if robot.spec().arms[0].tcp_site.is_none() {
            return Err(SimError::MissingElement {
                kind: "tool site",
                name: format!("{} arm 0", robot.id()),
            });
        }
        let (sim, task): (_, Box<dyn TabletopTask>) = match self {
            PretrainingTask::Reach => {
                (RobotSim::new(robot, &robots_dir())?, Box::new(Reach::default()))
            }
            PretrainingTask::Push => {
                (RobotSim::with_object(robot, &robots_dir())?, Box::new(Push::default()))
            }
            task @ (PretrainingTask::Pick | PretrainingTask::Place) => {
                (RobotSim::with_object(robot, &robots_dir())?, Box::new(Carry::new(task)))
            }
        };
        Ok(Tabletop { sim, task })
    }
}

/// Every (embodiment, task) of the corpus, embodiment by embodiment: each expert succeeds on at
/// least 90% of seeds (`tenma expert-check --pretraining`, results/pretraining/README.md).
pub fn corpus() -> impl Iterator<Item = (Robot, PretrainingTask)> {
    Robot::ALL
        .into_iter()
        .flat_map(|robot| PretrainingTask::ALL.into_iter().map(move |t| (robot, t)))
}

/// Where the cube starts, relative to the embodiment's `task_origin` (x forward, y left).
const CUBE_BOX: [[f64; 2]; 2] = [[0.3, 0.45], [-0.15, 0.15]];

/// The arms at home and the cube at rest on the table where the next draw of `rng` puts it in
/// [`CUBE_BOX`]; returns the cube's centre.
pub(crate) fn reset_with_cube(sim: &mut RobotSim, rng: &mut ChaCha8Rng) -> Result<[f64; 3]> {
    sim.reset_home();
    let mut cube = draw_near_origin(sim, rng, CUBE_BOX);
    cube[2] += crate::embodiment::OBJECT_HALF;
    sim.place_object(cube)?;
    Ok(cube)
}

/// How one episode ended.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub success: bool,
    /// What success is judged on at the end (metres): the tool's distance from the marker
    /// (reach), the cube's (push, place), how far short of the expert's lift the cube is (pick).
    pub distance: f64,
}

/// One command of arm 0: joint targets and gripper opening (0 closed, 1 open).
pub type Command = (Vec<f64>, f64);

/// A pretraining task on one embodiment: its draws, success check and scripted expert, on the
/// world it is handed (as a `Task` is on its `Sim`).
pub trait TabletopTask {
    fn task(&self) -> PretrainingTask;
    /// The arms at home, grippers open, and the scene drawn from `seed`.
    fn reset(&mut self, sim: &mut RobotSim, seed: u64) -> Result<()>;
    /// The scripted expert's command at control step `t` of the episode (called once per step,
    /// in order, from reset).
    fn expert_command(&mut self, sim: &mut RobotSim, t: usize) -> Command;
    fn outcome(&self, sim: &RobotSim) -> Outcome;
}

/// A pretraining task with its world, as `TaskEnv` holds a task with its env.
pub struct Tabletop {
    sim: RobotSim,
    task: Box<dyn TabletopTask>,
}

impl Tabletop {
    pub fn task(&self) -> PretrainingTask {
        self.task.task()
    }

    pub fn sim(&self) -> &RobotSim {
        &self.sim
    }

    pub fn sim_mut(&mut self) -> &mut RobotSim {
        &mut self.sim
    }

    /// The arms at home, grippers open, and the scene drawn from `seed`.
    pub fn reset(&mut self, seed: u64) -> Result<()> {
        self.task.reset(&mut self.sim, seed)
    }

    /// The scripted expert's command at control step `t` (once per step, in order, from reset).
    pub fn expert_command(&mut self, t: usize) -> Command {
        self.task.expert_command(&mut self.sim, t)
    }

    pub fn outcome(&self) -> Outcome {
        self.task.outcome(&self.sim)
    }

    /// One control step towards arm 0's `command`, any other arm held where it is.
    pub fn step(&mut self, command: &Command) {
        let (targets, open) = commands(&self.sim, command);
        self.sim.step_toward(&targets, &open);
    }

    /// Resets to `seed` and runs the expert to the episode's end.
    pub fn run_expert(&mut self, seed: u64) -> Result<Outcome> {
        self.reset(seed)?;
        for t in 0..self.task().steps() {
            let command = self.expert_command(t);
            self.step(&command);
        }
        Ok(self.outcome())
    }

    /// The expert's episode of `seed` as a demonstration: per control step the cameras of `rig`
    /// (made by `self.sim().camera_rig`), the proprioception, and the action in the
    /// embodiment's own action space.
    pub fn record(&mut self, seed: u64, rig: &mut CameraRig) -> Result<EpisodeRecord> {
        self.reset(seed)?;
        let steps = self.task().steps();
        let mut frames = Vec::with_capacity(steps);
        for t in 0..steps {
            let command = self.expert_command(t);
            let (targets, open) = commands(&self.sim, &command);
            let sim = &mut self.sim;
            let images = rig.render(sim.data_mut())?;
            let action = sim.action_for(&targets, &open);
            frames.push(Frame { time: sim.data().time(), images, proprio: sim.proprio(), action });
            sim.step_toward(&targets, &open);
        }
        let (task, spec) = (self.task(), self.sim.spec());
        let meta = EpisodeMeta {
            task: task.name().into(),
            variant: "in_distribution".into(),
            seed,
            embodiment: spec.robot.id().into(),
            prompt: task.prompts()[(seed % 10) as usize].into(),
            control_hz: CONTROL_HZ,
            action_mode: spec.action_mode.name().into(),
            cameras: spec.cameras.clone(),
            proprio_names: spec.proprio_names(),
            action_names: spec.action_names(),
            success: self.outcome().success,
        };
        Ok(EpisodeRecord { meta, frames })
    }
}

/// Every arm's joint targets and openings: arm 0's from `command`, any other held where it is
/// with its gripper open.
fn commands(sim: &RobotSim, (q, opening): &Command) -> (Vec<Vec<f64>>, Vec<f64>) {
    let mut targets: Vec<Vec<f64>> = (0..sim.spec().arms.len()).map(|a| sim.arm_q(a)).collect();
    targets[0] = q.clone();
    let mut open = vec![1.0; targets.len()];
    open[0] = *opening;
    (targets, open)
}

/// Minimum-jerk progress in [0, 1] at step `t` of `n`.
pub(crate) fn min_jerk(t: usize, n: usize) -> f64 {
    let s = (t as f64 / n as f64).min(1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// A draw of `seed`'s generator inside `[lo, hi)` per axis, relative to the embodiment's task
/// origin (`RobotSpec::task_origin`).
pub(crate) fn draw_near_origin<const N: usize>(
    sim: &RobotSim,
    rng: &mut ChaCha8Rng,
    bounds: [[f64; 2]; N],
) -> [f64; 3] {
    let mut p = sim.spec().task_origin;
    for (k, [lo, hi]) in bounds.into_iter().enumerate() {
        p[k] += rng.random_range(lo..hi);
    }
    p
}

/// Arm 0's joint targets that move the tool along the straight line `(from, to)` in `n` steps
/// (minimum-jerk in time), each solved by IK of `goal` from the last for the tool at orientation
/// `rot` tipped down by an angle going from `tips.0` to `tips.1` on the same schedule
/// (`Goal::Position` ignores the orientation); `None` if one does not converge. `q` ends at the
/// last solution.
pub(crate) fn line(
    sim: &mut RobotSim,
    goal: Goal,
    rot: &Mat3,
    tips: (f64, f64),
    (from, to): ([f64; 3], [f64; 3]),
    n: usize,
    q: &mut Vec<f64>,
) -> Option<Vec<Vec<f64>>> {
    (1..=n)
        .map(|t| {
            let s = min_jerk(t, n);
            let pos = [0, 1, 2].map(|k| from[k] + s * (to[k] - from[k]));
            let rot = rotation::mul(
                &rotation::axis_angle([0.0, 1.0, 0.0], tips.0 + s * (tips.1 - tips.0)),
                rot,
            );
            let solution = sim.solve_ik(0, goal, &Pose { pos, rot }, q, &IkParams::default())?;
            solution.converged.then(|| {
                *q = solution.q;
                q.clone()
            })
        })
        .collect()
}

/// Arm 0's joint targets through the straight segments `(to, steps)` from the tool's current
/// position, with the tool at its current orientation tipped down by `tip` (radians about the
/// world's y axis, reached along the first segment: every embodiment faces +x, so this turns
/// the tool's forward direction towards the table) where IK can, else by position only; and
/// the orientation the tool ends in. `None` if neither converges along the way.
pub(crate) fn plan_segments(
    sim: &mut RobotSim,
    segments: &[([f64; 3], usize)],
    tip: f64,
) -> Option<(Vec<Vec<f64>>, Mat3)> {
    let start = sim.tool_pose(0)?;
    [Goal::Pose, Goal::Position].into_iter().find_map(|goal| {
        let (mut q, mut from, mut plan) = (sim.arm_q(0), start.pos, Vec::new());
        for (k, &(to, n)) in segments.iter().enumerate() {
            let tips = if k == 0 { (0.0, tip) } else { (tip, tip) };
            plan.extend(line(sim, goal, &start.rot, tips, (from, to), n, &mut q)?);
            from = to;
        }
        Some((plan, sim.tool_pose_at(0, &q)?.rot))
    })
}

/// Arm 0's joint angles that put the tool at `pos` with orientation `rot`, or at `pos` alone
/// where the whole pose does not converge, from `q`; `None` if neither does.
pub(crate) fn solve(sim: &mut RobotSim, pos: [f64; 3], rot: &Mat3, q: &[f64]) -> Option<Vec<f64>> {
    let pose = Pose { pos, rot: *rot };
    [Goal::Pose, Goal::Position]
        .into_iter()
        .filter_map(|goal| sim.solve_ik(0, goal, &pose, q, &IkParams::default()))
        .find(|s| s.converged)
        .map(|s| s.q)
}
