//! Tabletop pretraining tasks on the other embodiments (`embodiment`), each one readable unit
//! (scene, reset, success from the simulator, scripted expert) behind [`TabletopTask`], which
//! recording and the expert check use: `reach` (bring the tool to a red marker over the table)
//! and `push` (slide a blue cube along the table onto a red marker). Arm 0 does the task; any
//! other arm holds home.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::CameraRig;
use crate::embodiment::{CONTROL_HZ, OBJECT_HALF, Robot, RobotSim, robots_dir};
use crate::record::{EpisodeMeta, EpisodeRecord, Frame};
use crate::error::{Result, SimError};
use crate::ik::{Goal, IkParams};
use crate::rotation::{Mat3, norm, sub};
use crate::sim::Pose;

/// The pretraining tasks, as episodes name them (`EpisodeMeta::task`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PretrainingTask {
    Reach,
    Push,
}

impl PretrainingTask {
    pub const ALL: [PretrainingTask; 2] = [PretrainingTask::Reach, PretrainingTask::Push];

    pub fn name(self) -> &'static str {
        match self {
            PretrainingTask::Reach => "reach",
            PretrainingTask::Push => "push",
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
        }
    }

    /// Control steps per episode.
    pub fn steps(self) -> usize {
        match self {
            PretrainingTask::Reach => REACH_STEPS,
            PretrainingTask::Push => PUSH_STEPS,
        }
    }

    /// Whether `robot`'s scripted expert does this task well enough (at least 90% of seeds) for
    /// the corpus. Push on the Jaco: 28/40 (its long fingers meet the cube high and tip it off
    /// the line), so its corpus has reach only.
    pub fn supports(self, robot: Robot) -> bool {
        !(self == PretrainingTask::Push && robot == Robot::KinovaJaco)
    }

    /// The task on `robot`; fails for an embodiment whose arm 0 has no tool site or whose model
    /// cannot be built.
    pub fn create(self, robot: Robot) -> Result<Box<dyn TabletopTask>> {
        if robot.spec().arms[0].tcp_site.is_none() {
            return Err(SimError::MissingElement { kind: "tool site", name: format!("{} arm 0", robot.id()) });
        }
        Ok(match self {
            PretrainingTask::Reach => {
                Box::new(Reach { sim: RobotSim::new(robot, &robots_dir())?, marker: [0.0; 3], start: Vec::new(), goal: Vec::new() })
            }
            PretrainingTask::Push => Box::new(Push {
                sim: RobotSim::with_object(robot, &robots_dir())?,
                goal: [0.0; 3],
                plan: Vec::new(),
                aim: [0.0; 3],
                q: Vec::new(),
                rot: [0.0; 9],
                arrived: false,
            }),
        })
    }
}

/// Every (embodiment, task) of the corpus, embodiment by embodiment.
pub fn corpus() -> impl Iterator<Item = (Robot, PretrainingTask)> {
    Robot::ALL.into_iter().flat_map(|robot| PretrainingTask::ALL.into_iter().filter(move |t| t.supports(robot)).map(move |t| (robot, t)))
}

/// How one episode ended.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub success: bool,
    /// What success is judged on at the end (metres): the tool's distance from the marker
    /// (reach), the cube's (push).
    pub distance: f64,
}

/// One command of arm 0: joint targets and gripper opening (0 closed, 1 open).
pub type Command = (Vec<f64>, f64);

/// A pretraining task on one embodiment.
pub trait TabletopTask {
    fn task(&self) -> PretrainingTask;
    fn sim(&self) -> &RobotSim;
    fn sim_mut(&mut self) -> &mut RobotSim;
    /// The arms at home, grippers open, and the scene drawn from `seed`.
    fn reset(&mut self, seed: u64) -> Result<()>;
    /// The scripted expert's command at control step `t` of the episode (called once per step,
    /// in order, from reset).
    fn expert_command(&mut self, t: usize) -> Command;
    fn outcome(&self) -> Outcome;

    /// One control step towards arm 0's `command`, any other arm held where it is.
    fn step(&mut self, command: &Command) {
        let (targets, open) = commands(self.sim(), command);
        self.sim_mut().step_toward(&targets, &open);
    }

    /// Resets to `seed` and runs the expert to the episode's end.
    fn run_expert(&mut self, seed: u64) -> Result<Outcome> {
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
    fn record(&mut self, seed: u64, rig: &mut CameraRig) -> Result<EpisodeRecord> {
        self.reset(seed)?;
        let steps = self.task().steps();
        let mut frames = Vec::with_capacity(steps);
        for t in 0..steps {
            let command = self.expert_command(t);
            let (targets, open) = commands(self.sim(), &command);
            let sim = self.sim_mut();
            let images = rig.render(sim.data_mut())?;
            let action = sim.action_for(&targets, &open);
            frames.push(Frame { time: sim.data().time(), images, proprio: sim.proprio(), action });
            sim.step_toward(&targets, &open);
        }
        let (task, spec) = (self.task(), self.sim().spec());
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
fn min_jerk(t: usize, n: usize) -> f64 {
    let s = (t as f64 / n as f64).min(1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// A draw of `seed`'s generator inside `[lo, hi)` per axis, relative to the embodiment's task
/// origin (`RobotSpec::task_origin`).
fn draw_near_origin<const N: usize>(sim: &RobotSim, rng: &mut ChaCha8Rng, bounds: [[f64; 2]; N]) -> [f64; 3] {
    let mut p = sim.spec().task_origin;
    for (k, [lo, hi]) in bounds.into_iter().enumerate() {
        p[k] += rng.random_range(lo..hi);
    }
    p
}

/// Reach succeeds with the tool site this close to the marker at the episode's end (metres).
pub const REACH_TOLERANCE: f64 = 0.02;
/// Control steps of a reach episode: 3 s.
pub const REACH_STEPS: usize = 60;
/// Control steps the expert takes to get there (2 s), holding still after.
const EXPERT_MOVE_STEPS: usize = 40;
/// Where markers go, relative to the embodiment's `task_origin` (x forward, z up from the table
/// top): in front of the arm, between a hand's width and a forearm's height above the table.
const MARKER_BOX: [[f64; 2]; 3] = [[0.3, 0.6], [-0.25, 0.25], [0.08, 0.3]];

/// Reach's instructions; an episode's is drawn by its seed.
pub const REACH_PROMPTS: [&str; 10] = [
    "reach the red ball",
    "move the gripper to the red sphere",
    "touch the red marker",
    "put your hand on the red ball",
    "go to the red dot",
    "bring the tool to the red sphere",
    "reach for the red target",
    "move the gripper onto the red ball",
    "place the end effector at the red marker",
    "reach out to the red sphere",
];

/// Reach with arm 0.
pub struct Reach {
    sim: RobotSim,
    marker: [f64; 3],
    /// Arm 0's joint angles at reset, and those that put the tool at the marker (found when the
    /// marker was drawn).
    start: Vec<f64>,
    goal: Vec<f64>,
}

impl Reach {
    pub fn marker(&self) -> [f64; 3] {
        self.marker
    }
}

impl TabletopTask for Reach {
    fn task(&self) -> PretrainingTask {
        PretrainingTask::Reach
    }

    fn sim(&self) -> &RobotSim {
        &self.sim
    }

    fn sim_mut(&mut self) -> &mut RobotSim {
        &mut self.sim
    }

    /// A marker drawn from `seed` where the arm can put its tool (a draw that position-only IK
    /// from home cannot reach is drawn again).
    fn reset(&mut self, seed: u64) -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.sim.reset_home();
        let home = self.sim.spec().arms[0].home.clone();
        for _ in 0..50 {
            let marker = draw_near_origin(&self.sim, &mut rng, MARKER_BOX);
            let target = Pose { pos: marker, rot: self.sim.tool_pose(0).expect("checked at creation").rot };
            let solution = self.sim.solve_ik(0, Goal::Position, &target, &home, &IkParams::default()).expect("checked at creation");
            if solution.converged {
                (self.marker, self.start, self.goal) = (marker, home, solution.q);
                self.sim.set_target(marker);
                return Ok(());
            }
        }
        Err(SimError::Config(format!("{}: no reachable marker in 50 draws of seed {seed} (reach's marker box is out of this arm's reach)", self.sim.spec().robot.id())))
    }

    /// The position-only IK solution for the marker (found at reset), reached along a
    /// minimum-jerk path in joint space with the gripper open, then held.
    fn expert_command(&mut self, t: usize) -> Command {
        let blend = min_jerk(t + 1, EXPERT_MOVE_STEPS);
        (self.start.iter().zip(&self.goal).map(|(a, b)| a + blend * (b - a)).collect(), 1.0)
    }

    fn outcome(&self) -> Outcome {
        let distance = norm(sub(self.sim.tool_pose(0).expect("checked at creation").pos, self.marker));
        Outcome { success: distance < REACH_TOLERANCE, distance }
    }
}

/// Push succeeds with the cube's centre this close to the marker in the table's plane, still
/// resting on the table (metres).
pub const PUSH_TOLERANCE: f64 = 0.03;
/// Control steps of a push episode: 8 s.
pub const PUSH_STEPS: usize = 160;
/// How far the cube is to go, straight ahead of the arm (metres).
const PUSH_DISTANCE: f64 = 0.12;
/// Where the cube starts, relative to the embodiment's `task_origin` (x forward, y left).
const CUBE_BOX: [[f64; 2]; 2] = [[0.3, 0.45], [-0.15, 0.15]];
/// The tool centre's distance behind the cube's centre when the push starts: half the cube and
/// a finger's clearance.
const STANDOFF: f64 = OBJECT_HALF + 0.035;
/// The expert's planned segments (control steps): over the standoff point, then down to the
/// push height; the push itself follows the cube (`Push::expert_command`).
const PUSH_SEGMENTS: [usize; 2] = [30, 20];
/// The tool centre's height above the cube's centre during the push: tools whose fingers reach
/// below their tool site (the 2F-85's) still meet the cube's side, not the table.
const PUSH_LIFT: f64 = 0.008;
/// The push moves the tool's aim forward this far per control step (metres: 0.05 m/s), whatever
/// the cube does: the controller's lag behind the aim is what pushes, so a weak arm lags more
/// and pushes harder instead of stalling.
const PUSH_SPEED: f64 = 0.0025;
/// Sideways, the aim sits off the cube's centre by this many times the cube's drift off the push
/// line, towards the line (a negative gain on the drift): pushed off-centre, the cube turns and
/// slides back to the line. Expert check runs while tuning: a gain of 0 (behind the centre) kept
/// ALOHA 10/20 and Panda 7/20, +1 (away from the line) ALOHA 3/10 and Panda 0/10, -3 ALOHA, Panda,
/// UR5e and FR5 at 39-40 of 40.
const STEER: f64 = -3.0;
/// The expert stops pushing once the cube's centre is this close to the marker along the push
/// (metres).
const ARRIVED: f64 = 0.005;
/// Once the cube has arrived the tool backs off this far (metres).
const BACK_OFF: f64 = 0.03;

/// Instructions of push; an episode's is drawn by its seed.
pub const PUSH_PROMPTS: [&str; 10] = [
    "push the blue cube to the red ball",
    "slide the blue block onto the red marker",
    "push the cube forward to the red dot",
    "move the blue cube to the red target by pushing it",
    "shove the block over to the red sphere",
    "push the blue box until it reaches the red ball",
    "slide the cube along the table to the red marker",
    "nudge the blue cube onto the red dot",
    "push the block to the red target",
    "drive the blue cube forward to the red sphere",
];

/// Push with arm 0: the cube goes [`PUSH_DISTANCE`] straight ahead, onto the marker.
pub struct Push {
    sim: RobotSim,
    /// Where the cube should end: the marker's position.
    goal: [f64; 3],
    /// Arm 0's joint targets over and down to the standoff point, planned at reset.
    plan: Vec<Vec<f64>>,
    /// During the push: where the tool aims and the joint targets that put it there; after
    /// arrival, the joint angles it holds.
    aim: [f64; 3],
    q: Vec<f64>,
    /// The tool's orientation at the end of the plan, held during the push.
    rot: Mat3,
    arrived: bool,
}

impl Push {
    /// Arm 0's joint targets that move the tool along the straight line from `from` to `to` in
    /// `n` steps (minimum-jerk in time), each solved by IK of `goal` from the last (the whole
    /// pose: the tool's orientation at home); `None` if one does not converge.
    fn line(&mut self, goal: Goal, from: [f64; 3], to: [f64; 3], n: usize, q: &mut Vec<f64>) -> Option<Vec<Vec<f64>>> {
        let rot = self.sim.tool_pose(0)?.rot;
        (1..=n)
            .map(|t| {
                let s = min_jerk(t, n);
                let pos = [0, 1, 2].map(|k| from[k] + s * (to[k] - from[k]));
                let solution = self.sim.solve_ik(0, goal, &Pose { pos, rot }, q, &IkParams::default())?;
                solution.converged.then(|| {
                    *q = solution.q;
                    q.clone()
                })
            })
            .collect()
    }
}

impl TabletopTask for Push {
    fn task(&self) -> PretrainingTask {
        PretrainingTask::Push
    }

    fn sim(&self) -> &RobotSim {
        &self.sim
    }

    fn sim_mut(&mut self) -> &mut RobotSim {
        &mut self.sim
    }

    /// The cube at rest where `seed` draws it in front of the arm, the marker [`PUSH_DISTANCE`]
    /// beyond it on the table, and the expert's path planned with the tool kept as it is at home
    /// or, where it cannot be, by position only (the 2F-85 on the UR5e pushed the cube down and
    /// rode over it when its orientation was left free); a draw neither can follow is drawn
    /// again.
    fn reset(&mut self, seed: u64) -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for _ in 0..50 {
            self.sim.reset_home();
            let mut cube = draw_near_origin(&self.sim, &mut rng, CUBE_BOX);
            cube[2] += OBJECT_HALF;
            self.sim.place_object(cube)?;
            self.goal = [cube[0] + PUSH_DISTANCE, cube[1], cube[2]];
            self.sim.set_target(self.goal);
            let start = [cube[0] - STANDOFF, cube[1], cube[2] + PUSH_LIFT];
            let above = [start[0], start[1], start[2] + 0.1];
            let home = self.sim.tool_pose(0).expect("checked at creation").pos;
            let [approach, lower] = PUSH_SEGMENTS;
            for goal in [Goal::Pose, Goal::Position] {
                let mut q = self.sim.arm_q(0);
                let plan = [(home, above, approach), (above, start, lower)]
                    .into_iter()
                    .map(|(from, to, n)| self.line(goal, from, to, n, &mut q))
                    .collect::<Option<Vec<_>>>();
                if let Some(plan) = plan {
                    self.rot = self.sim.tool_pose_at(0, &q).expect("checked at creation").rot;
                    (self.plan, self.aim, self.q, self.arrived) = (plan.into_iter().flatten().collect(), start, q, false);
                    return Ok(());
                }
            }
        }
        Err(SimError::Config(format!("{}: no pushable cube in 50 draws of seed {seed}", self.sim.spec().robot.id())))
    }

    /// Over the point behind the cube and down to the push height with the gripper closed
    /// (planned), then forward at [`PUSH_SPEED`], steered sideways by the cube's drift
    /// ([`STEER`]), the tool held in the orientation it arrived in, until the cube has arrived;
    /// then backing off and holding still.
    fn expert_command(&mut self, t: usize) -> Command {
        if let Some(q) = self.plan.get(t) {
            return (q.clone(), 0.0);
        }
        let cube = self.sim.object_pos().expect("push's world has its cube");
        if self.arrived || cube[0] > self.goal[0] - ARRIVED {
            if !self.arrived {
                self.arrived = true;
                // Back off from the cube, so the tool does not keep pressing on it.
                let tool = self.sim.tool_pose(0).expect("checked at creation").pos;
                let back = Pose { pos: [tool[0] - BACK_OFF, tool[1], tool[2]], rot: self.rot };
                let q = self.sim.arm_q(0);
                self.q = [Goal::Pose, Goal::Position]
                    .into_iter()
                    .filter_map(|goal| self.sim.solve_ik(0, goal, &back, &q, &IkParams::default()))
                    .find(|s| s.converged)
                    .map_or(q, |s| s.q);
            }
            return (self.q.clone(), 0.0);
        }
        self.aim = [self.aim[0] + PUSH_SPEED, cube[1] + STEER * (cube[1] - self.goal[1]), self.aim[2]];
        let pose = Pose { pos: self.aim, rot: self.rot };
        let params = IkParams::default();
        let solution = [Goal::Pose, Goal::Position]
            .into_iter()
            .filter_map(|goal| self.sim.solve_ik(0, goal, &pose, &self.q, &params))
            .find(|s| s.converged);
        if let Some(solution) = solution {
            self.q = solution.q;
        }
        (self.q.clone(), 0.0)
    }

    fn outcome(&self) -> Outcome {
        let cube = self.sim.object_pos().expect("push's world has its cube");
        let distance = ((cube[0] - self.goal[0]).powi(2) + (cube[1] - self.goal[1]).powi(2)).sqrt();
        let resting = (cube[2] - self.goal[2]).abs() < 0.01;
        Outcome { success: distance < PUSH_TOLERANCE && resting, distance }
    }
}
