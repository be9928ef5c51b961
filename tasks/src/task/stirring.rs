//! stirring: grasp a spoon, lower its tip into a bowl and stir; success when the tip has gone
//! at least twice around the bowl's axis while inside the bowl, below its rim, with the spoon
//! held. The longest task.
//!
//! The spoon lies with its handle end propped on a small block, so the jaw can close around the
//! handle from above; the expert then turns the tool to point the spoon down into the bowl,
//! while the other arm steadies the bowl by pressing on its far rim.

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::expert::{ArmTarget, Plan, jaw_across, offset, steady_bowl};
use super::objects::{Spoon, Vessel};
use super::{Draw, Progress, Task, TaskName, TaskSpec};
use crate::arm::Side;
use crate::error::Result;
use crate::rotation::{
    axis_angle, column, cross, from_columns, mul, mul_vec, normalize, sub, to_quat, transpose,
};
use crate::scene::{SceneXml, TABLE_HEIGHT};
use crate::sim::{Pose, Sim};

/// Revolutions of the tip about the bowl's axis needed for success.
pub const REVOLUTIONS: f64 = 2.0;
/// Where along the handle (fraction of its length from the tip) the jaw closes.
const GRIP_AT: f64 = 0.7;
/// Height of the block the handle rests on.
const PROP_HEIGHT: f64 = 0.04;

const SPEC: TaskSpec = TaskSpec {
    name: TaskName::Stirring,
    prompts: [
        "stir the bowl with the spoon",
        "pick up the spoon and stir",
        "use the spoon to stir in the bowl",
        "grab the spoon and stir the bowl twice",
        "stir inside the bowl",
        "take the spoon, put it in the bowl and stir",
        "mix the bowl with the spoon",
        "stir the contents of the bowl",
        "hold the spoon in the bowl and stir around",
        "pick up the utensil and stir in the bowl",
    ],
    max_steps: 220,
    stages: &["grasp", "tip_in_bowl", "stir_once", "stirred"],
};

#[derive(Default)]
pub struct Stirring {
    spoon: Option<Spoon>,
    bowl: Option<Vessel>,
    side: Option<Side>,
    spoon_body: usize,
    bowl_body: usize,
    tip_site: usize,
    revolutions: RevolutionCounter,
    stages: [bool; 4],
}

/// Accumulates the signed angle a point sweeps about the z axis, only while it counts
/// (inside the bowl, spoon held); leaving pauses the count without losing it.
#[derive(Clone, Debug, Default)]
pub struct RevolutionCounter {
    swept: f64,
    last_angle: Option<f64>,
}

impl RevolutionCounter {
    pub fn update(&mut self, point: [f64; 3], counts: bool) {
        if !counts {
            self.last_angle = None;
            return;
        }
        let angle = point[1].atan2(point[0]);
        if let Some(last) = self.last_angle {
            // The shortest signed difference: steps are far below half a turn.
            self.swept += (angle - last + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
        }
        self.last_angle = Some(angle);
    }

    /// Whole and partial turns, in either direction.
    pub fn revolutions(&self) -> f64 {
        self.swept.abs() / std::f64::consts::TAU
    }
}

impl Stirring {
    fn side(&self) -> Side {
        self.side.expect("build() runs before bind()")
    }
    fn spoon(&self) -> &Spoon {
        self.spoon.as_ref().expect("build() runs before bind()")
    }
    fn bowl(&self) -> &Vessel {
        self.bowl.as_ref().expect("build() runs before bind()")
    }

    /// Revolutions counted so far.
    pub fn revolutions(&self) -> f64 {
        self.revolutions.revolutions()
    }

    /// The tip's position in the bowl's frame (origin at the bowl's base centre).
    fn tip_in_bowl_frame(&self, sim: &Sim) -> [f64; 3] {
        let bowl = sim.body_pose(self.bowl_body);
        let tip = sim.data().site_xpos()[self.tip_site];
        mul_vec(&transpose(&bowl.rot), sub(tip, bowl.pos))
    }
}

impl Task for Stirring {
    fn spec(&self) -> &'static TaskSpec {
        &SPEC
    }

    fn build(&mut self, scene: &mut SceneXml, d: &mut Draw<'_>) {
        let spoon = d.instance(|c| &c.spoon);
        let bowl = d.instance(|c| &c.bowl);
        let (side, sign) = d.side();
        let o = d.layout_offset();
        // The spoon lies along x with its tip toward the far side and its head flat on the
        // table; the handle rises by `slope` to rest on the prop at 0.9 of its length.
        let tip = [
            d.uniform(0.02..0.08) + o[0],
            sign * d.uniform(0.12..0.17) + o[1],
            TABLE_HEIGHT + 0.0045,
        ];
        let slope = (PROP_HEIGHT / (0.9 * spoon.length)).asin();
        let handle = [-slope.cos(), 0.0, slope.sin()];
        let width = [0.0, 1.0, 0.0];
        let quat = to_quat(&from_columns(width, cross(handle, width), handle));
        let prop_half = (PROP_HEIGHT + 0.0045 - spoon.radius) / 2.0;
        scene.add_body(format!(
            "\n    <geom name=\"prop\" type=\"box\" size=\"0.012 0.03 {prop_half}\" pos=\"{} {} {}\" rgba=\"0.3 0.3 0.3 1\"/>",
            tip[0] - 0.9 * spoon.length * slope.cos(),
            tip[1],
            TABLE_HEIGHT + prop_half,
        ));
        scene.add_body(spoon.mjcf("spoon", tip, quat));
        let bowl_pos =
            [d.uniform(0.1..0.15) + o[0], -sign * d.uniform(0.0..0.05) + o[1], TABLE_HEIGHT];
        scene.add_body(bowl.mjcf("bowl", bowl_pos, true));
        self.spoon = Some(spoon);
        self.bowl = Some(bowl);
        self.side = Some(side);
    }

    fn bind(&mut self, sim: &Sim) -> Result<()> {
        self.spoon_body = sim.id(MjtObjBase::mjOBJ_BODY, "body", "spoon")?;
        self.bowl_body = sim.id(MjtObjBase::mjOBJ_BODY, "body", "bowl")?;
        self.tip_site = sim.id(MjtObjBase::mjOBJ_SITE, "site", "spoon_tip")?;
        self.revolutions = RevolutionCounter::default();
        self.stages = [false; 4];
        Ok(())
    }

    fn update(&mut self, sim: &Sim) -> Progress {
        let held = sim.pads_touch(self.side(), self.spoon_body);
        let tip = self.tip_in_bowl_frame(sim);
        let inside = self.bowl().contains(tip);
        let stirring = held && inside;
        self.revolutions.update(tip, stirring);
        let now = [held, stirring, self.revolutions() >= 1.0, self.revolutions() >= REVOLUTIONS];
        Progress::latch(&mut self.stages, now)
    }

    fn expert_plan(&self, sim: &Sim) -> Plan {
        let side = self.side();
        let spoon = self.spoon();
        let bowl = self.bowl();
        let pose = sim.body_pose(self.spoon_body);
        let tip = sim.data().site_xpos()[self.tip_site];
        let bowl_pos = sim.body_pose(self.bowl_body).pos;
        let axis = column(&pose.rot, 2);
        let mut plan = Plan::from_current(sim);
        let home = plan.start[side.index()].pose;
        let grip = offset(tip, axis.map(|a| a * GRIP_AT * spoon.length));
        let heading = axis[1].atan2(axis[0]);
        let rot =
            jaw_across(heading + std::f64::consts::FRAC_PI_2, std::f64::consts::PI, &home.rot);
        let at = |p, rot, gripper| ArmTarget { pose: Pose { pos: p, rot }, gripper };
        let lift = offset(grip, [0.0, 0.0, 0.12]);
        // Turn about the jaw axis until the handle points straight up: the tip then hangs below
        // the tool. Choose the turn's sign by where it sends the tip.
        let jaw = column(&rot, 1);
        let tip_from_grip = sub(tip, grip);
        let down = |angle: f64| mul_vec(&axis_angle(jaw, angle), normalize(tip_from_grip))[2];
        let tilt = std::f64::consts::FRAC_PI_2 - (normalize(tip_from_grip)[2]).asin().abs();
        let tilt = if down(tilt) < down(-tilt) { tilt } else { -tilt };
        let turned = mul(&axis_angle(jaw, tilt), &rot);
        let hang = mul_vec(&axis_angle(jaw, tilt), tip_from_grip);
        // Stir the tip on a circle inside the bowl, 1.5 cm above its floor.
        let radius = (bowl.inner() - spoon.head_half_size[0] - 0.02).max(0.015);
        let tip_z = bowl_pos[2] + bowl.wall + 0.015;
        let tool_at =
            |tip_xy: [f64; 2], z: f64| [tip_xy[0] - hang[0], tip_xy[1] - hang[1], z - hang[2]];
        let start_xy = [bowl_pos[0] + radius, bowl_pos[1]];
        steady_bowl(&mut plan, side.other(), bowl_pos, bowl);
        plan.arm(side, at(offset(grip, [0.0, 0.0, 0.08]), rot, 1.0), 14, "approach")
            .arm(side, at(grip, rot, 1.0), 10, "descend")
            .grip(side, 0.0, 6, "close")
            .arm(side, at(lift, rot, 0.0), 10, "lift")
            .arm(side, at(lift, turned, 0.0), 14, "turn")
            .arm(side, at(tool_at(start_xy, tip_z + bowl.height + 0.04), turned, 0.0), 16, "carry")
            .arm(side, at(tool_at(start_xy, tip_z), turned, 0.0), 10, "dip");
        let per_rev = 16;
        let revolutions = 3.0;
        for k in 1..=(per_rev as f64 * revolutions) as usize {
            let a = k as f64 * std::f64::consts::TAU / per_rev as f64;
            let xy = [bowl_pos[0] + radius * a.cos(), bowl_pos[1] + radius * a.sin()];
            plan.arm(side, at(tool_at(xy, tip_z), turned, 0.0), 2, "stir");
        }
        plan
    }

    fn measures(&self) -> Vec<(&'static str, f64)> {
        vec![("revolutions", self.revolutions())]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::Catalog;

    fn circle(counter: &mut RevolutionCounter, turns: f64, radius: f64, z: f64, bowl: &Vessel) {
        let n = (turns * 24.0) as usize;
        for k in 0..=n {
            let a = k as f64 * std::f64::consts::TAU / 24.0;
            let p = [radius * a.cos(), radius * a.sin(), z];
            counter.update(p, bowl.contains(p));
        }
    }

    #[test]
    fn revolutions_count_inside_the_bowl_only() {
        let bowl = Catalog::builtin().bowl.in_distribution[0].clone();
        let mut inside = RevolutionCounter::default();
        circle(&mut inside, 2.25, 0.5 * bowl.inner(), 0.5 * bowl.height, &bowl);
        assert!((inside.revolutions() - 2.25).abs() < 1e-9, "{}", inside.revolutions());

        let mut above_rim = RevolutionCounter::default();
        circle(&mut above_rim, 3.0, 0.5 * bowl.inner(), bowl.height + 0.02, &bowl);
        assert_eq!(above_rim.revolutions(), 0.0);

        let mut outside_wall = RevolutionCounter::default();
        circle(&mut outside_wall, 3.0, bowl.radius + 0.02, 0.5 * bowl.height, &bowl);
        assert_eq!(outside_wall.revolutions(), 0.0);

        // Back and forth does not add up to turns.
        let mut wiggle = RevolutionCounter::default();
        for k in 0..200 {
            let a = 0.5 * (k as f64 * 0.3).sin();
            let p = [0.03 * a.cos(), 0.03 * a.sin(), 0.02];
            wiggle.update(p, true);
        }
        assert!(wiggle.revolutions() < 0.1);
    }
}
