//! pick_cup: grasp a cup and lift it at least 10 cm above the table, held for 1 s.
//!
//! The cup stands on the left or right half of the table; the arm on that side picks it with a
//! top-down grasp around the cup's body while the other arm stays clear.

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::expert::{ArmTarget, Plan, jaw_across, offset, yaw_of};
use super::objects::{Cup, Profile};
use super::{Draw, Progress, Task, TaskName, TaskSpec, above_table};
use crate::arm::Side;
use crate::error::Result;
use crate::ik::tool_down;
use crate::scene::{SceneXml, TABLE_HEIGHT};
use crate::sim::{Pose, Sim};

/// How far the cup's bottom must rise above the table.
pub const LIFT_HEIGHT: f64 = 0.10;
/// Control steps (at 10 Hz) the lifted grasp must last.
pub const HOLD_STEPS: usize = 10;

const SPEC: TaskSpec = TaskSpec {
    name: TaskName::PickCup,
    prompts: [
        "pick up the cup",
        "grab the cup and lift it",
        "lift the cup off the table",
        "pick the mug up",
        "take the cup and raise it",
        "grasp the cup and hold it up",
        "pick up the mug from the table",
        "raise the cup above the table",
        "get the cup and lift it up",
        "hold the cup up in the air",
    ],
    max_steps: 120,
    stages: &["reach", "grasp", "lift", "hold"],
};

#[derive(Default)]
pub struct PickCup {
    cup: Option<Cup>,
    yaw: f64,
    side: Option<Side>,
    body: usize,
    stages: [bool; 4],
    held_for: usize,
}

impl PickCup {
    fn cup(&self) -> &Cup {
        self.cup.as_ref().expect("build() runs before bind()")
    }
    fn side(&self) -> Side {
        self.side.expect("build() runs before bind()")
    }

    /// Instantaneous checks: (tool at the cup, two-sided grasp, cup bottom high enough).
    fn check(&self, sim: &Sim) -> (bool, bool, bool) {
        let cup = sim.body_pose(self.body);
        let tcp = sim.tcp_pose(self.side()).pos;
        let dxy = ((tcp[0] - cup.pos[0]).powi(2) + (tcp[1] - cup.pos[1]).powi(2)).sqrt();
        let reached = dxy < 0.02 && (tcp[2] - cup.pos[2]).abs() < self.cup().half_height;
        let grasped = sim.pads_touch(self.side(), self.body);
        let bottom = above_table(cup.pos[2]) - self.cup().half_height;
        (reached, grasped, bottom >= LIFT_HEIGHT)
    }
}

impl Task for PickCup {
    fn spec(&self) -> &'static TaskSpec {
        &SPEC
    }

    fn build(&mut self, scene: &mut SceneXml, d: &mut Draw<'_>) {
        let cup = d.instance(|c| &c.cup);
        let (side, sign) = d.side();
        let offset = d.layout_offset();
        let pos = [
            d.uniform(-0.08..0.12) + offset[0],
            sign * d.uniform(0.06..0.17) + offset[1],
            TABLE_HEIGHT + cup.half_height,
        ];
        self.yaw = d.uniform(-std::f64::consts::PI..std::f64::consts::PI);
        scene.add_body(cup.mjcf("cup", pos, self.yaw));
        self.cup = Some(cup);
        self.side = Some(side);
    }

    fn bind(&mut self, sim: &Sim) -> Result<()> {
        self.body = sim.id(MjtObjBase::mjOBJ_BODY, "body", "cup")?;
        self.stages = [false; 4];
        self.held_for = 0;
        Ok(())
    }

    fn update(&mut self, sim: &Sim) -> Progress {
        let (reached, grasped, lifted) = self.check(sim);
        self.held_for = if grasped && lifted { self.held_for + 1 } else { 0 };
        let now = [reached, grasped, grasped && lifted, self.held_for >= HOLD_STEPS];
        Progress::latch(&mut self.stages, now)
    }

    fn expert_plan(&self, sim: &Sim) -> Plan {
        let side = self.side();
        let cup = self.cup();
        let pos = sim.body_pose(self.body).pos;
        let mut plan = Plan::from_current(sim);
        let home = plan.start[side.index()].pose;
        // A round cup looks the same at every yaw, so the wrist keeps its heading: turning it by
        // the cup's hidden yaw would put noise no camera shows into the demonstrations. A square
        // cup's jaw closes across its faces, whichever pair turns the wrist least.
        let rot = match cup.profile {
            Profile::Round => tool_down(yaw_of(&home.rot)),
            Profile::Square => jaw_across(self.yaw, std::f64::consts::FRAC_PI_2, &home.rot),
        };
        // Pads centred on the cup's body, but never lower than 3 cm above the table for the tips.
        let grasp_z = (pos[2]).max(TABLE_HEIGHT + 0.03);
        let grasp = [pos[0], pos[1], grasp_z];
        let above = offset(grasp, [0.0, 0.0, cup.half_height + 0.08]);
        let at = |p, gripper| ArmTarget { pose: Pose { pos: p, rot }, gripper };
        plan.arm(side, at(above, 1.0), 14, "approach")
            .arm(side, at(grasp, 1.0), 10, "descend")
            .grip(side, 0.0, 6, "close")
            .arm(side, at(offset(grasp, [0.0, 0.0, LIFT_HEIGHT + 0.08]), 0.0), 12, "lift")
            .arm(side, at(offset(grasp, [0.0, 0.0, LIFT_HEIGHT + 0.08]), 0.0), 16, "hold");
        plan
    }
}
