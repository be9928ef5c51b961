//! Pick (grasp the cube with arm 0's gripper and lift it [`LIFT`] off the table) and place (the
//! same, then carry it onto a red marker on the table and let go): one scripted expert, a
//! planned sequence of straight tool segments, each with the gripper open or closed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Command, Outcome, PretrainingTask, TabletopTask, plan_segments, reset_with_cube};
use crate::embodiment::RobotSim;
use crate::error::{Result, SimError};

/// Pick succeeds with the cube's centre at least this far above where it started at the
/// episode's end (metres).
pub const PICK_HEIGHT: f64 = 0.05;
/// Place succeeds with the cube's centre this close to the marker in the table's plane, resting
/// on the table, at the episode's end (metres).
pub const PLACE_TOLERANCE: f64 = 0.03;
/// Control steps of a pick episode (6 s) and of a place episode (9 s).
pub const PICK_STEPS: usize = 120;
pub const PLACE_STEPS: usize = 180;
/// How high the expert lifts the cube (metres).
const LIFT: f64 = 0.1;
/// The tool's height over the cube's centre before it goes down to grasp (metres).
const ABOVE: f64 = 0.12;
/// Where place's marker goes relative to the cube: this far ahead (metres) ...
const PLACE_AHEAD: [f64; 2] = [0.0, 0.08];
/// ... and this far to either side.
const PLACE_SIDE: [f64; 2] = [0.08, 0.15];

/// Pick's instructions; an episode's is drawn by its seed.
pub const PICK_PROMPTS: [&str; 10] = [
    "pick up the blue cube",
    "grasp the blue block and lift it",
    "lift the cube off the table",
    "pick the blue box up",
    "grab the blue cube and raise it",
    "take the block off the table",
    "lift up the blue cube",
    "pick up the block in front of you",
    "grasp the cube and hold it up",
    "raise the blue block from the table",
];

/// Place's instructions.
pub const PLACE_PROMPTS: [&str; 10] = [
    "put the blue cube on the red dot",
    "place the blue block on the red marker",
    "move the cube onto the red target",
    "pick up the blue cube and set it down on the red ball",
    "carry the block to the red marker",
    "put the blue box down on the red dot",
    "place the cube at the red target",
    "set the blue block on the red sphere",
    "move the blue cube over to the red marker and let go",
    "transfer the block onto the red dot",
];

/// Pick or place with arm 0.
pub struct Carry {
    task: PretrainingTask,
    /// The cube's centre at reset, and where place puts it (pick: where the lift ends).
    start: [f64; 3],
    goal: [f64; 3],
    /// Per control step of the expert's segments, planned at reset: arm 0's joint targets and
    /// the gripper opening.
    plan: Vec<Command>,
}

impl Carry {
    /// `task` is `Pick` or `Place`.
    pub fn new(task: PretrainingTask) -> Self {
        Carry { task, start: [0.0; 3], goal: [0.0; 3], plan: Vec::new() }
    }

    /// The expert's segments for a cube at `cube` and a goal at `goal`: (tool position, control
    /// steps, gripper opening).
    fn segments(
        &self,
        sim: &RobotSim,
        cube: [f64; 3],
        goal: [f64; 3],
    ) -> Vec<([f64; 3], usize, f64)> {
        let up = |p: [f64; 3], h: f64| [p[0], p[1], p[2] + h];
        let grasp = up(cube, -sim.spec().robot.grasp_depth());
        let mut s = vec![
            (up(cube, ABOVE), 30, 1.0),
            (grasp, 20, 1.0),
            (grasp, 15, 0.0),
            (up(cube, LIFT), 25, 0.0),
        ];
        if self.task == PretrainingTask::Place {
            s.extend([
                (up(goal, LIFT), 30, 0.0),
                (goal, 20, 0.0),
                (goal, 10, 1.0),
                (up(goal, ABOVE), 15, 1.0),
            ]);
        }
        s
    }
}

impl TabletopTask for Carry {
    fn task(&self) -> PretrainingTask {
        self.task
    }

    /// The cube at rest where `seed` draws it in front of the arm (for place, the marker beside
    /// it on the table; for pick, where the lift ends), and the expert's path planned with the
    /// tool kept as it is at home, tipped down by the embodiment's `grasp_tip`, where IK can,
    /// else by position only (a draw neither can follow is drawn again).
    fn reset(&mut self, sim: &mut RobotSim, seed: u64) -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let tip = sim.spec().robot.grasp_tip();
        for _ in 0..50 {
            let cube = reset_with_cube(sim, &mut rng)?;
            let goal = match self.task {
                PretrainingTask::Place => {
                    let side = rng.random_range(PLACE_SIDE[0]..PLACE_SIDE[1])
                        * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                    [
                        cube[0] + rng.random_range(PLACE_AHEAD[0]..PLACE_AHEAD[1]),
                        cube[1] + side,
                        cube[2],
                    ]
                }
                _ => [cube[0], cube[1], cube[2] + LIFT],
            };
            sim.set_target(goal);
            let segments = self.segments(sim, cube, goal);
            let lines: Vec<_> = segments.iter().map(|&(to, n, _)| (to, n)).collect();
            if let Some((plan, _)) = plan_segments(sim, &lines, tip) {
                let openings =
                    segments.iter().flat_map(|&(_, n, open)| std::iter::repeat_n(open, n));
                (self.start, self.goal, self.plan) =
                    (cube, goal, plan.into_iter().zip(openings).collect());
                return Ok(());
            }
        }
        Err(SimError::Config(format!(
            "{}: no cube to {} in 50 draws of seed {seed}",
            sim.spec().robot.id(),
            self.task.name()
        )))
    }

    /// The planned step; after the plan, its last one held.
    fn expert_command(&mut self, _sim: &mut RobotSim, t: usize) -> Command {
        self.plan.get(t).or(self.plan.last()).expect("a plan from reset").clone()
    }

    fn outcome(&self, sim: &RobotSim) -> Outcome {
        let cube = sim.object_pos().expect("the cube's world has its cube");
        if self.task == PretrainingTask::Place {
            let distance =
                ((cube[0] - self.goal[0]).powi(2) + (cube[1] - self.goal[1]).powi(2)).sqrt();
            let resting = (cube[2] - self.goal[2]).abs() < 0.01;
            return Outcome { success: distance < PLACE_TOLERANCE && resting, distance };
        }
        let rise = cube[2] - self.start[2];
        Outcome { success: rise > PICK_HEIGHT, distance: (LIFT - rise).abs() }
    }
}
