//! pour: grasp a container holding beans, carry it over a bowl and tilt it; success when at least
//! 60% of the beans rest inside the bowl.
//!
//! The container stands on the arm's own side near the operator, the bowl further out near the
//! middle; the arm on the container's side pours. (Steadying the bowl with the other arm, as in
//! stirring, was tried: its arm got in the way of the tipping container and the expert's success
//! fell to 73-90%.)

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::expert::{ArmTarget, Plan, jaw_across, offset};
use super::objects::Vessel;
use super::variant::Beans;
use super::{Draw, Progress, Task, TaskName, TaskSpec, above_table};
use crate::arm::Side;
use crate::error::Result;
use crate::rotation::{axis_angle, column, cross, dot, mul, mul_vec, normalize, sub, transpose};
use crate::scene::{SceneXml, TABLE_HEIGHT};
use crate::sim::{Pose, Sim};

/// Fraction of the beans that must end inside the bowl.
pub const SUCCESS_FRACTION: f64 = 0.6;
/// Control steps the beans must stay in the bowl (they roll and bounce when they land).
pub const SETTLE_STEPS: usize = 5;
/// How far the expert tips the container (radians): well past horizontal so beans slide out.
const TILT: f64 = 2.5;

const SPEC: TaskSpec = TaskSpec {
    name: TaskName::Pour,
    prompts: [
        "pour the beans into the bowl",
        "empty the container into the bowl",
        "pour the contents of the tin into the bowl",
        "pick up the container and pour it into the bowl",
        "tip the beans into the bowl",
        "transfer the beans to the bowl by pouring",
        "pour everything from the cup into the bowl",
        "grab the container and empty it over the bowl",
        "fill the bowl with the beans from the container",
        "lift the tin and pour the beans into the bowl",
    ],
    max_steps: 170,
    stages: &["grasp", "lift", "tilt", "beans_in_bowl"],
};

#[derive(Default)]
pub struct Pour {
    container: Option<Vessel>,
    bowl: Option<Vessel>,
    beans: usize,
    side: Option<Side>,
    container_body: usize,
    bowl_body: usize,
    bean_bodies: Vec<usize>,
    stages: [bool; 4],
    settled_for: usize,
}

impl Pour {
    fn side(&self) -> Side {
        self.side.expect("build() runs before bind()")
    }
    fn container(&self) -> &Vessel {
        self.container.as_ref().expect("build() runs before bind()")
    }
    fn bowl(&self) -> &Vessel {
        self.bowl.as_ref().expect("build() runs before bind()")
    }

    /// Fraction of beans inside the bowl (between its walls, above its floor, below its rim).
    pub fn fraction_in_bowl(&self, sim: &Sim) -> f64 {
        let bowl = sim.body_pose(self.bowl_body);
        let inv = transpose(&bowl.rot);
        let inside = self
            .bean_bodies
            .iter()
            .filter(|&&b| {
                let d = sub(sim.body_pose(b).pos, bowl.pos);
                self.bowl().contains(mul_vec(&inv, d))
            })
            .count();
        inside as f64 / self.bean_bodies.len().max(1) as f64
    }

    /// The beans' starting positions inside a container at `base`: layers of four.
    fn bean_positions(container: &Vessel, beans: &Beans, base: [f64; 3]) -> Vec<[f64; 3]> {
        let pitch = 2.0 * beans.radius + 0.0015;
        let half = pitch / 2.0;
        (0..beans.count)
            .map(|k| {
                let (layer, slot) = (k / 4, k % 4);
                let (sx, sy) = [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)][slot];
                [
                    base[0] + sx * half,
                    base[1] + sy * half,
                    base[2] + container.wall + beans.radius + 0.001 + layer as f64 * pitch,
                ]
            })
            .collect()
    }
}

fn bean_mjcf(k: usize, beans: &Beans, pos: [f64; 3]) -> String {
    let c = beans.rgba;
    format!(
        "\n    <body name=\"bean_{k}\" pos=\"{} {} {}\">\n      <freejoint/>\n      <geom type=\"sphere\" size=\"{}\" mass=\"{}\" priority=\"1\" friction=\"{} 0.005 0.0001\" rgba=\"{} {} {} {}\"/>\n    </body>",
        pos[0], pos[1], pos[2], beans.radius, beans.mass, beans.friction, c[0], c[1], c[2], c[3]
    )
}

impl Task for Pour {
    fn spec(&self) -> &'static TaskSpec {
        &SPEC
    }

    fn build(&mut self, scene: &mut SceneXml, d: &mut Draw<'_>) {
        let container = d.instance(|c| &c.container);
        let bowl = d.instance(|c| &c.bowl);
        let (side, sign) = d.side();
        let o = d.layout_offset();
        let c_pos =
            [d.uniform(-0.14..-0.06) + o[0], sign * d.uniform(0.1..0.16) + o[1], TABLE_HEIGHT];
        let b_pos =
            [d.uniform(0.06..0.12) + o[0], sign * d.uniform(-0.04..0.04) + o[1], TABLE_HEIGHT];
        scene.add_body(container.mjcf("container", c_pos, true));
        scene.add_body(bowl.mjcf("bowl", b_pos, true));
        for (k, p) in
            Self::bean_positions(&container, &d.catalog.beans, c_pos).into_iter().enumerate()
        {
            scene.add_body(bean_mjcf(k, &d.catalog.beans, p));
        }
        self.beans = d.catalog.beans.count;
        self.container = Some(container);
        self.bowl = Some(bowl);
        self.side = Some(side);
    }

    fn bind(&mut self, sim: &Sim) -> Result<()> {
        let body = |n: &str| sim.id(MjtObjBase::mjOBJ_BODY, "body", n);
        self.container_body = body("container")?;
        self.bowl_body = body("bowl")?;
        self.bean_bodies =
            (0..self.beans).map(|k| body(&format!("bean_{k}"))).collect::<Result<_>>()?;
        self.stages = [false; 4];
        self.settled_for = 0;
        Ok(())
    }

    fn update(&mut self, sim: &Sim) -> Progress {
        let container = sim.body_pose(self.container_body);
        let grasped = sim.pads_touch(self.side(), self.container_body);
        let bowl_rim = above_table(sim.body_pose(self.bowl_body).pos[2]) + self.bowl().height;
        let lifted = grasped && above_table(container.pos[2]) > bowl_rim;
        // Tilted: the container's axis more than 90 degrees from upright.
        let tilted = grasped && column(&container.rot, 2)[2] < 0.0;
        let in_bowl = self.fraction_in_bowl(sim) >= SUCCESS_FRACTION;
        self.settled_for = if in_bowl { self.settled_for + 1 } else { 0 };
        let now = [grasped, lifted, tilted, self.settled_for >= SETTLE_STEPS];
        Progress::latch(&mut self.stages, now)
    }

    fn expert_plan(&self, sim: &Sim) -> Plan {
        let side = self.side();
        let (container, bowl) = (self.container(), self.bowl());
        let c_pos = sim.body_pose(self.container_body).pos;
        let b_pos = sim.body_pose(self.bowl_body).pos;
        let mut plan = Plan::from_current(sim);
        let home = plan.start[side.index()].pose;
        let rot = jaw_across(0.0, std::f64::consts::FRAC_PI_2, &home.rot);
        // Grip the upper part of the container's wall.
        let grasp = [c_pos[0], c_pos[1], c_pos[2] + 0.6 * container.height];
        let at = |p, rot, gripper| ArmTarget { pose: Pose { pos: p, rot }, gripper };
        let carry_z = b_pos[2] + bowl.height + 0.05 + 0.6 * container.height;
        // Tip about the jaw axis: the mouth then swings out past the palm's thin side, where no
        // finger blocks it (tipping the other way pours over a finger). The pads' patch
        // contacts hold the container against that torque. Pick the sign that swings the mouth
        // toward the bowl.
        let axis = column(&rot, 1);
        let swing = normalize(cross(axis, [0.0, 0.0, 1.0]));
        let toward = normalize([b_pos[0] - c_pos[0], b_pos[1] - c_pos[1], 0.0]);
        let tilt = if dot(swing, toward) >= 0.0 { TILT } else { -TILT };
        let tilted = mul(&axis_angle(axis, tilt), &rot);
        // Beans leave over the lowest point of the rim: the edge on the swing side, 0.4 of the
        // height above the grasp. Place the tool so that, once tipped, that edge is over the
        // bowl's centre.
        let side_sign = dot(swing, toward).signum();
        let lip = std::array::from_fn(|i| {
            side_sign * container.radius * swing[i]
                + if i == 2 { 0.4 * container.height } else { 0.0 }
        });
        let lip = mul_vec(&axis_angle(axis, tilt), lip);
        let pour = [b_pos[0] - lip[0], b_pos[1] - lip[1], carry_z];
        plan.arm(side, at(offset(grasp, [0.0, 0.0, 0.09]), rot, 1.0), 14, "approach")
            .arm(side, at(grasp, rot, 1.0), 10, "descend")
            .grip(side, 0.0, 6, "close")
            .arm(side, at([grasp[0], grasp[1], carry_z], rot, 0.0), 12, "lift")
            .arm(side, at(pour, rot, 0.0), 16, "carry")
            .arm(side, at(pour, tilted, 0.0), 16, "tilt")
            // Held tipped to the end: righting it again flings out the last beans.
            .arm(side, at(pour, tilted, 0.0), 30, "empty");
        plan
    }
}
