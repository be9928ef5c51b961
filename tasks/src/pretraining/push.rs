//! Push: slide a cube along the table onto a red marker [`PUSH_DISTANCE`] straight ahead of it,
//! with arm 0's closed gripper.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{
    Command, Outcome, PretrainingTask, TabletopTask, plan_segments, reset_with_cube, solve,
};
use crate::embodiment::{OBJECT_HALF, RobotSim};
use crate::error::{Result, SimError};
use crate::rotation::Mat3;

/// Push succeeds with the cube's centre this close to the marker in the table's plane, still
/// resting on the table (metres).
pub const PUSH_TOLERANCE: f64 = 0.03;
/// Control steps of a push episode: 8 s.
pub const PUSH_STEPS: usize = 160;
/// How far the cube is to go, straight ahead of the arm (metres).
const PUSH_DISTANCE: f64 = 0.12;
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
/// ALOHA 10/20 and Panda 7/20, +1 (away from the line, at twice this speed) ALOHA 3/10 and Panda
/// 0/10, -3 (with the back-off below) ALOHA, Panda, UR5e and FR5 at 39-40 of 40.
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
#[derive(Default)]
pub struct Push {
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

impl TabletopTask for Push {
    fn task(&self) -> PretrainingTask {
        PretrainingTask::Push
    }

    /// The cube at rest where `seed` draws it in front of the arm, the marker [`PUSH_DISTANCE`]
    /// beyond it on the table, and the expert's path planned with the tool kept as it is at home
    /// or, where it cannot be, by position only (the 2F-85 on the UR5e pushed the cube down and
    /// rode over it when its orientation was left free); a draw neither can follow is drawn
    /// again.
    fn reset(&mut self, sim: &mut RobotSim, seed: u64) -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for _ in 0..50 {
            let cube = reset_with_cube(sim, &mut rng)?;
            self.goal = [cube[0] + PUSH_DISTANCE, cube[1], cube[2]];
            sim.set_target(self.goal);
            let start = [cube[0] - STANDOFF, cube[1], cube[2] + PUSH_LIFT];
            let above = [start[0], start[1], start[2] + 0.1];
            let [approach, lower] = PUSH_SEGMENTS;
            if let Some((plan, rot)) = plan_segments(sim, &[(above, approach), (start, lower)], 0.0)
            {
                self.q = plan.last().expect("segments of at least one step").clone();
                (self.plan, self.rot, self.aim, self.arrived) = (plan, rot, start, false);
                return Ok(());
            }
        }
        Err(SimError::Config(format!(
            "{}: no pushable cube in 50 draws of seed {seed}",
            sim.spec().robot.id()
        )))
    }

    /// Over the point behind the cube and down to the push height with the gripper closed
    /// (planned), then forward at [`PUSH_SPEED`], steered sideways by the cube's drift
    /// ([`STEER`]), the tool held in the orientation it arrived in, until the cube has arrived;
    /// then backing off and holding still.
    fn expert_command(&mut self, sim: &mut RobotSim, t: usize) -> Command {
        if let Some(q) = self.plan.get(t) {
            return (q.clone(), 0.0);
        }
        let cube = sim.object_pos().expect("push's world has its cube");
        if self.arrived || cube[0] > self.goal[0] - ARRIVED {
            if !self.arrived {
                self.arrived = true;
                // Back off from the cube, so the tool does not keep pressing on it.
                let tool = sim.tool_pose(0).expect("checked at creation").pos;
                let q = sim.arm_q(0);
                self.q =
                    solve(sim, [tool[0] - BACK_OFF, tool[1], tool[2]], &self.rot, &q).unwrap_or(q);
            }
            return (self.q.clone(), 0.0);
        }
        self.aim =
            [self.aim[0] + PUSH_SPEED, cube[1] + STEER * (cube[1] - self.goal[1]), self.aim[2]];
        if let Some(q) = solve(sim, self.aim, &self.rot, &self.q) {
            self.q = q;
        }
        (self.q.clone(), 0.0)
    }

    fn outcome(&self, sim: &RobotSim) -> Outcome {
        let cube = sim.object_pos().expect("push's world has its cube");
        let distance = ((cube[0] - self.goal[0]).powi(2) + (cube[1] - self.goal[1]).powi(2)).sqrt();
        let resting = (cube[2] - self.goal[2]).abs() < 0.01;
        Outcome { success: distance < PUSH_TOLERANCE && resting, distance }
    }
}
