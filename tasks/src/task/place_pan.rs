//! place_pan: grasp a pan by its handle and set it on a rack; success when it rests on the rack
//! (centre over the rack top, upright, released, still) for 1 s.

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::expert::{ArmTarget, Plan, jaw_across, offset};
use super::objects::{Pan, Rack};
use super::{Draw, Progress, Task, TaskName, TaskSpec, above_table};
use crate::arm::Side;
use crate::error::Result;
use crate::rotation::{column, mul_vec, norm, sub};
use crate::scene::{SceneXml, TABLE_HEIGHT};
use crate::sim::{Pose, Sim};

pub const HOLD_STEPS: usize = 10;
/// The pan's base may sit this far from the rack top (it rests on the rim of its dish).
const HEIGHT_TOLERANCE: f64 = 0.015;
/// Upright within this angle (radians).
const TILT_TOLERANCE: f64 = 0.2;
/// "Still": the pan's centre moved less than this in one control step (metres).
const STILL: f64 = 0.002;

const SPEC: TaskSpec = TaskSpec {
    name: TaskName::PlacePan,
    prompts: [
        "place the pan on the rack",
        "put the pan onto the rack",
        "pick up the pan by its handle and set it on the rack",
        "move the frying pan to the rack",
        "set the pan down on the rack",
        "grab the pan handle and place the pan on the rack",
        "lift the pan and put it on the dish rack",
        "transfer the pan to the rack",
        "put the skillet on the rack",
        "take the pan and rest it on the rack",
    ],
    max_steps: 150,
    stages: &["grasp", "lift", "over_rack", "placed"],
};

#[derive(Default)]
pub struct PlacePan {
    pan: Option<Pan>,
    rack: Option<Rack>,
    yaw: f64,
    side: Option<Side>,
    pan_body: usize,
    rack_body: usize,
    last_pos: Option<[f64; 3]>,
    stages: [bool; 4],
    rested_for: usize,
}

impl PlacePan {
    fn side(&self) -> Side {
        self.side.expect("build() runs before bind()")
    }
    fn pan(&self) -> &Pan {
        self.pan.as_ref().expect("build() runs before bind()")
    }
    fn rack(&self) -> &Rack {
        self.rack.as_ref().expect("build() runs before bind()")
    }

    /// Whether the pan's centre is over the rack's top, at any height.
    fn over_rack(&self, sim: &Sim) -> bool {
        let pan = sim.body_pose(self.pan_body).pos;
        let rack = sim.body_pose(self.rack_body).pos;
        let [hx, hy] = self.rack().half_size;
        (pan[0] - rack[0]).abs() < hx && (pan[1] - rack[1]).abs() < hy
    }

    /// Whether the pan's centre is over the rack top and its base at the rack's height.
    pub fn on_rack(&self, sim: &Sim) -> bool {
        let height = sim.body_pose(self.pan_body).pos[2]
            - (sim.body_pose(self.rack_body).pos[2] + self.rack().top());
        self.over_rack(sim) && height > -0.005 && height < HEIGHT_TOLERANCE
    }
}

impl Task for PlacePan {
    fn spec(&self) -> &'static TaskSpec {
        &SPEC
    }

    fn build(&mut self, scene: &mut SceneXml, d: &mut Draw<'_>) {
        let pan = d.instance(|c| &c.pan);
        let rack = d.instance(|c| &c.rack);
        let (side, sign) = d.side();
        let o = d.layout_offset();
        // The handle points toward the operator (-x), turned a little, so it is in easy reach.
        self.yaw = std::f64::consts::PI + d.uniform(-0.35..0.35);
        let pan_pos =
            [d.uniform(0.02..0.1) + o[0], sign * d.uniform(0.12..0.17) + o[1], TABLE_HEIGHT];
        let rack_pos =
            [d.uniform(0.05..0.12) + o[0], -sign * d.uniform(0.1..0.15) + o[1], TABLE_HEIGHT];
        scene.add_body(rack.mjcf("rack", rack_pos));
        scene.add_body(pan.mjcf("pan", pan_pos, self.yaw));
        self.pan = Some(pan);
        self.rack = Some(rack);
        self.side = Some(side);
    }

    fn bind(&mut self, sim: &Sim) -> Result<()> {
        self.pan_body = sim.id(MjtObjBase::mjOBJ_BODY, "body", "pan")?;
        self.rack_body = sim.id(MjtObjBase::mjOBJ_BODY, "body", "rack")?;
        self.stages = [false; 4];
        self.rested_for = 0;
        self.last_pos = None;
        Ok(())
    }

    fn update(&mut self, sim: &Sim) -> Progress {
        let pan = sim.body_pose(self.pan_body);
        let grasped = sim.pads_touch(self.side(), self.pan_body);
        let lifted = grasped && above_table(pan.pos[2]) > self.rack().top() + 0.02;
        let on_rack = self.on_rack(sim);
        let upright = column(&pan.rot, 2)[2] > TILT_TOLERANCE.cos();
        let released = Side::BOTH.iter().all(|&s| !sim.pads_touch(s, self.pan_body));
        let still = self.last_pos.is_some_and(|p| norm(sub(pan.pos, p)) < STILL);
        self.last_pos = Some(pan.pos);
        self.rested_for =
            if on_rack && upright && released && still { self.rested_for + 1 } else { 0 };
        let now = [grasped, lifted, lifted && self.over_rack(sim), self.rested_for >= HOLD_STEPS];
        Progress::latch(&mut self.stages, now)
    }

    fn expert_plan(&self, sim: &Sim) -> Plan {
        let side = self.side();
        let pan = self.pan();
        let pan_pose = sim.body_pose(self.pan_body);
        let rack_pos = sim.body_pose(self.rack_body).pos;
        let mut plan = Plan::from_current(sim);
        let home = plan.start[side.index()].pose;
        // Grip the handle near the dish, where the pan's weight has the shortest lever.
        let handle = pan.handle_centre();
        let grip_local = [pan.radius + 0.035, 0.0, handle[2]];
        let grip = offset(pan_pose.pos, mul_vec(&pan_pose.rot, grip_local));
        let rot =
            jaw_across(self.yaw + std::f64::consts::FRAC_PI_2, std::f64::consts::PI, &home.rot);
        let at = |p, gripper| ArmTarget { pose: Pose { pos: p, rot }, gripper };
        // Carry the pan without turning it: the grip keeps its offset from the pan's centre.
        let grip_offset = sub(grip, pan_pose.pos);
        let place = [
            rack_pos[0] + grip_offset[0],
            rack_pos[1] + grip_offset[1],
            rack_pos[2] + self.rack().top() + grip_local[2] + 0.004,
        ];
        let lift_z = rack_pos[2] + self.rack().top() + grip_local[2] + 0.09;
        plan.arm(side, at(offset(grip, [0.0, 0.0, 0.08]), 1.0), 14, "approach")
            .arm(side, at(grip, 1.0), 10, "descend")
            .grip(side, 0.0, 6, "close")
            .arm(side, at([grip[0], grip[1], lift_z], 0.0), 12, "lift")
            .arm(side, at([place[0], place[1], lift_z], 0.0), 18, "carry")
            .arm(side, at(place, 0.0), 10, "lower")
            .grip(side, 1.0, 6, "release")
            .arm(side, at(offset(place, [0.0, 0.0, 0.08]), 1.0), 10, "retreat")
            .arm(side, at(offset(place, [0.0, 0.0, 0.08]), 1.0), 14, "wait");
        plan
    }
}
