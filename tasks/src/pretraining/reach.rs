//! Reach: bring the tool of arm 0 within [`REACH_TOLERANCE`] of a red marker drawn over the
//! table.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{Command, Outcome, PretrainingTask, TabletopTask, draw_near_origin, min_jerk};
use crate::embodiment::RobotSim;
use crate::error::{Result, SimError};
use crate::ik::{Goal, IkParams};
use crate::rotation::{norm, sub};
use crate::sim::Pose;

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
#[derive(Default)]
pub struct Reach {
    marker: [f64; 3],
    /// Arm 0's joint angles at reset, and those that put the tool at the marker (found when the
    /// marker was drawn).
    start: Vec<f64>,
    goal: Vec<f64>,
}

impl TabletopTask for Reach {
    fn task(&self) -> PretrainingTask {
        PretrainingTask::Reach
    }

    /// A marker drawn from `seed` where the arm can put its tool (a draw that position-only IK
    /// from home cannot reach is drawn again).
    fn reset(&mut self, sim: &mut RobotSim, seed: u64) -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        sim.reset_home();
        let home = sim.spec().arms[0].home.clone();
        for _ in 0..50 {
            let marker = draw_near_origin(sim, &mut rng, MARKER_BOX);
            let target =
                Pose { pos: marker, rot: sim.tool_pose(0).expect("checked at creation").rot };
            let solution = sim
                .solve_ik(0, Goal::Position, &target, &home, &IkParams::default())
                .expect("checked at creation");
            if solution.converged {
                (self.marker, self.start, self.goal) = (marker, home, solution.q);
                sim.set_target(marker);
                return Ok(());
            }
        }
        Err(SimError::Config(format!(
            "{}: no reachable marker in 50 draws of seed {seed} (reach's marker box is out of this arm's reach)",
            sim.spec().robot.id()
        )))
    }

    /// The position-only IK solution for the marker (found at reset), reached along a
    /// minimum-jerk path in joint space with the gripper open, then held.
    fn expert_command(&mut self, _sim: &mut RobotSim, t: usize) -> Command {
        let blend = min_jerk(t + 1, EXPERT_MOVE_STEPS);
        (self.start.iter().zip(&self.goal).map(|(a, b)| a + blend * (b - a)).collect(), 1.0)
    }

    fn outcome(&self, sim: &RobotSim) -> Outcome {
        let distance = norm(sub(sim.tool_pose(0).expect("checked at creation").pos, self.marker));
        Outcome { success: distance < REACH_TOLERANCE, distance }
    }
}
