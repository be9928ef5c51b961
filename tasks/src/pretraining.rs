//! Tabletop pretraining tasks on the other embodiments (`embodiment`), each with its scripted
//! expert, success read from the simulator. So far `reach`: bring the tool to a red marker
//! somewhere over the table.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::CameraRig;
use crate::embodiment::{CONTROL_HZ, Robot, RobotSim, robots_dir};
use crate::record::{EpisodeMeta, EpisodeRecord, Frame};
use crate::error::{Result, SimError};
use crate::ik::{Goal, IkParams};
use crate::rotation::{norm, sub};

/// The pretraining tasks, as episodes name them (`EpisodeMeta::task`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PretrainingTask {
    Reach,
}

impl PretrainingTask {
    pub const ALL: [PretrainingTask; 1] = [PretrainingTask::Reach];

    pub fn name(self) -> &'static str {
        match self {
            PretrainingTask::Reach => "reach",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == s)
    }

    /// The task's ten instructions.
    pub fn prompts(self) -> [&'static str; 10] {
        match self {
            PretrainingTask::Reach => REACH_PROMPTS,
        }
    }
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

/// How one episode ended.
#[derive(Clone, Debug, PartialEq)]
pub struct ReachOutcome {
    pub success: bool,
    /// The tool's distance from the marker at the end (metres).
    pub distance: f64,
}

/// Reach with a single-arm embodiment's arm 0.
pub struct Reach {
    sim: RobotSim,
    marker: [f64; 3],
    /// Arm 0's joint angles that put the tool at the marker, found when the marker was drawn.
    goal: Vec<f64>,
}

impl Reach {
    /// Fails for an embodiment whose arm 0 has no tool site or whose model cannot be built.
    pub fn new(robot: Robot) -> Result<Self> {
        if robot.spec().arms[0].tcp_site.is_none() {
            return Err(SimError::MissingElement { kind: "tool site", name: format!("{} arm 0", robot.id()) });
        }
        let sim = RobotSim::new(robot, &robots_dir())?;
        Ok(Reach { sim, marker: [0.0; 3], goal: Vec::new() })
    }

    pub fn sim(&self) -> &RobotSim {
        &self.sim
    }

    pub fn sim_mut(&mut self) -> &mut RobotSim {
        &mut self.sim
    }

    pub fn marker(&self) -> [f64; 3] {
        self.marker
    }

    /// The arms at home, grippers open, and a marker drawn from `seed` where the arm can put its
    /// tool (a draw that position-only IK from home cannot reach is drawn again).
    pub fn reset(&mut self, seed: u64) -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.sim.reset_home();
        let home = self.sim.spec().arms[0].home.clone();
        for _ in 0..50 {
            let [x, y, z] = MARKER_BOX.map(|[lo, hi]| rng.random_range(lo..hi));
            let [ox, oy, oz] = self.sim.spec().task_origin;
            let marker = [ox + x, oy + y, oz + z];
            let target = crate::sim::Pose { pos: marker, rot: self.sim.tool_pose(0).expect("checked in new").rot };
            let solution = self.sim.solve_ik(0, Goal::Position, &target, &home, &IkParams::default()).expect("checked in new");
            if solution.converged {
                (self.marker, self.goal) = (marker, solution.q);
                return self.sim.set_target(marker);
            }
        }
        Err(SimError::Config(format!("{}: no reachable marker in 50 draws of seed {seed} (reach's marker box is out of this arm's reach)", self.sim.spec().robot.id())))
    }

    /// One control step towards arm 0's joint targets `q` with the gripper open.
    pub fn step(&mut self, q: &[f64]) {
        let (targets, open) = self.commands(q);
        self.sim.step_toward(&targets, &open);
    }

    /// Every arm's joint targets and openings: arm 0 to `q`, any other held where it is.
    fn commands(&self, q: &[f64]) -> (Vec<Vec<f64>>, Vec<f64>) {
        let mut targets: Vec<Vec<f64>> = (0..self.sim.spec().arms.len()).map(|a| self.sim.arm_q(a)).collect();
        targets[0] = q.to_vec();
        let open = vec![1.0; targets.len()];
        (targets, open)
    }

    pub fn outcome(&self) -> ReachOutcome {
        let distance = norm(sub(self.sim.tool_pose(0).expect("checked in new").pos, self.marker));
        ReachOutcome { success: distance < REACH_TOLERANCE, distance }
    }

    /// The scripted expert's joint targets, one per control step from reset: the position-only
    /// IK solution for the marker (found at reset), reached along a minimum-jerk path in joint
    /// space, then held.
    pub fn expert_plan(&self) -> Vec<Vec<f64>> {
        let (start, goal) = (self.sim.arm_q(0), &self.goal);
        (1..=REACH_STEPS)
            .map(|t| {
                let s = (t as f64 / EXPERT_MOVE_STEPS as f64).min(1.0);
                let blend = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
                start.iter().zip(goal).map(|(a, b)| a + blend * (b - a)).collect()
            })
            .collect()
    }

    /// The expert's episode of `seed` as a demonstration: per control step the cameras of `rig`
    /// (made by `self.sim().camera_rig`), the proprioception, and the action in the
    /// embodiment's own action space.
    pub fn record(&mut self, seed: u64, rig: &mut CameraRig) -> Result<EpisodeRecord> {
        self.reset(seed)?;
        let mut frames = Vec::with_capacity(REACH_STEPS);
        for q in self.expert_plan() {
            let (targets, open) = self.commands(&q);
            let images = rig.render(self.sim.data_mut())?;
            let action = self.sim.action_for(&targets, &open);
            frames.push(Frame { time: self.sim.data().time(), images, proprio: self.sim.proprio(), action });
            self.sim.step_toward(&targets, &open);
        }
        let spec = self.sim.spec();
        let meta = EpisodeMeta {
            task: PretrainingTask::Reach.name().into(),
            variant: "in_distribution".into(),
            seed,
            embodiment: spec.robot.id().into(),
            prompt: REACH_PROMPTS[(seed % REACH_PROMPTS.len() as u64) as usize].into(),
            control_hz: CONTROL_HZ,
            action_mode: spec.action_mode.name().into(),
            cameras: spec.cameras.clone(),
            proprio_names: spec.proprio_names(),
            action_names: spec.action_names(),
            success: self.outcome().success,
        };
        Ok(EpisodeRecord { meta, frames })
    }

    /// Resets to `seed` and runs the expert to the episode's end.
    pub fn run_expert(&mut self, seed: u64) -> Result<ReachOutcome> {
        self.reset(seed)?;
        for q in self.expert_plan() {
            self.step(&q);
        }
        Ok(self.outcome())
    }
}
