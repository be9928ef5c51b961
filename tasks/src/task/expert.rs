//! Scripted experts: privileged-state waypoints, joined by minimum-jerk interpolation, emitted
//! in the same end-effector action space the policies use, at the control rate.

use super::objects::Vessel;
use crate::arm::{Side, TCP_TO_PAD_TIP};
use crate::ik::tool_down;
use crate::layout::ActionMode;
use crate::rotation::{Mat3, Vec3, axis_angle, mul, norm, rotation_error, to_rot6d};
use crate::sim::{Pose, Sim};

/// Where one arm should be at the end of a segment.
#[derive(Clone, Copy, Debug)]
pub struct ArmTarget {
    pub pose: Pose,
    /// Jaw opening command in [0, 1].
    pub gripper: f64,
}

/// Move both arms to `to` over `steps` control steps.
#[derive(Clone, Debug)]
pub struct Segment {
    pub to: [ArmTarget; 2],
    pub steps: usize,
    /// Shown in replays and used as the expert's phase name.
    pub label: &'static str,
}

/// A plan: segments executed in order from the arms' poses at reset.
#[derive(Clone, Debug)]
pub struct Plan {
    pub start: [ArmTarget; 2],
    pub segments: Vec<Segment>,
}

impl Plan {
    /// A plan that starts where the arms are now, jaws open.
    pub fn from_current(sim: &Sim) -> Self {
        let start = Side::BOTH.map(|s| ArmTarget { pose: sim.tcp_pose(s), gripper: 1.0 });
        Plan { start, segments: Vec::new() }
    }

    /// The targets at the end of the plan so far (what the next segment starts from).
    pub fn last(&self) -> [ArmTarget; 2] {
        self.segments.last().map_or(self.start, |s| s.to)
    }

    /// Appends a segment that moves `side` to `target` and holds the other arm.
    pub fn arm(
        &mut self,
        side: Side,
        target: ArmTarget,
        steps: usize,
        label: &'static str,
    ) -> &mut Self {
        let mut to = self.last();
        to[side.index()] = target;
        self.segments.push(Segment { to, steps, label });
        self
    }

    /// Appends a segment that moves both arms.
    pub fn both(&mut self, to: [ArmTarget; 2], steps: usize, label: &'static str) -> &mut Self {
        self.segments.push(Segment { to, steps, label });
        self
    }

    /// Holds everything still, changing only `side`'s gripper.
    pub fn grip(
        &mut self,
        side: Side,
        gripper: f64,
        steps: usize,
        label: &'static str,
    ) -> &mut Self {
        let mut target = self.last()[side.index()];
        target.gripper = gripper;
        self.arm(side, target, steps, label)
    }

    pub fn total_steps(&self) -> usize {
        self.segments.iter().map(|s| s.steps).sum()
    }
}

/// 10 t^3 - 15 t^4 + 6 t^5: zero velocity and acceleration at both ends.
pub fn min_jerk(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
}

/// Pose on the geodesic from `a` to `b` at fraction `s`.
pub fn interpolate(a: &Pose, b: &Pose, s: f64) -> Pose {
    let pos = std::array::from_fn(|i| a.pos[i] + s * (b.pos[i] - a.pos[i]));
    let w = rotation_error(&b.rot, &a.rot);
    let angle = norm(w);
    let rot = if angle < 1e-12 { a.rot } else { mul(&axis_angle(w, s * angle), &a.rot) };
    Pose { pos, rot }
}

/// Runs a [`Plan`] one control step at a time.
pub struct ScriptedExpert {
    plan: Plan,
    step: usize,
}

impl ScriptedExpert {
    pub fn new(plan: Plan) -> Self {
        ScriptedExpert { plan, step: 0 }
    }

    pub fn is_done(&self) -> bool {
        self.step >= self.plan.total_steps()
    }

    /// Label of the segment the next action belongs to.
    pub fn phase(&self) -> &'static str {
        self.locate().map_or("done", |(i, _)| self.plan.segments[i].label)
    }

    fn locate(&self) -> Option<(usize, usize)> {
        let mut t = self.step;
        for (i, seg) in self.plan.segments.iter().enumerate() {
            if t < seg.steps {
                return Some((i, t));
            }
            t -= seg.steps;
        }
        None
    }

    /// The next end-effector action; after the plan ends it holds the final targets.
    pub fn act(&mut self) -> Vec<f32> {
        let targets = match self.locate() {
            Some((i, t)) => {
                let from = if i == 0 { self.plan.start } else { self.plan.segments[i - 1].to };
                let seg = &self.plan.segments[i];
                let s = min_jerk((t + 1) as f64 / seg.steps as f64);
                std::array::from_fn(|a| ArmTarget {
                    pose: interpolate(&from[a].pose, &seg.to[a].pose, s),
                    gripper: from[a].gripper + s * (seg.to[a].gripper - from[a].gripper),
                })
            }
            None => self.plan.last(),
        };
        self.step += 1;
        encode(&targets)
    }
}

/// The flat end-effector action of two arm targets (see `layout`).
pub fn encode(targets: &[ArmTarget; 2]) -> Vec<f32> {
    let mut a = Vec::with_capacity(ActionMode::EndEffector.dim());
    for t in targets {
        a.extend(t.pose.pos.iter().map(|&v| v as f32));
        a.extend(to_rot6d(&t.pose.rot).iter().map(|&v| v as f32));
        a.push(t.gripper as f32);
    }
    a
}

/// Yaw of a tool-down orientation (the angle of the tool's x axis in the table plane).
pub fn yaw_of(rot: &Mat3) -> f64 {
    rot[3].atan2(rot[0])
}

/// The tool-down orientation that closes the jaw along the horizontal direction `angle` (the
/// jaw's y axis points there), choosing among `angle + k * symmetry` the one closest to `near`'s
/// yaw so the wrist turns as little as possible.
pub fn jaw_across(angle: f64, symmetry: f64, near: &Mat3) -> Mat3 {
    // tool_down(yaw) has its y axis at yaw - pi/2.
    let base = angle + std::f64::consts::FRAC_PI_2;
    let current = yaw_of(near);
    let wrap = |a: f64| {
        (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
    };
    let k = (wrap(current - base) / symmetry).round();
    tool_down(base + k * symmetry)
}

pub fn offset(p: Vec3, d: Vec3) -> Vec3 {
    [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
}

/// How far below the rim top steadying fingertips are aimed: the servo's error presses them
/// down onto the rim.
const STEADY_PRESS: f64 = 0.002;

/// Appends the bimanual "steady the bowl" motion for `holder`: closed fingertips come down on
/// the bowl's rim on the holder's side and stay there, pressing. The jaw runs along the rim so
/// the palm stays clear of whatever the other arm does inside the bowl.
pub fn steady_bowl(plan: &mut Plan, holder: Side, bowl_pos: Vec3, bowl: &Vessel) {
    let toward_holder = if holder == Side::Left { 1.0 } else { -1.0 };
    let rim = [
        bowl_pos[0],
        bowl_pos[1] + toward_holder * (bowl.radius - bowl.wall / 2.0),
        bowl_pos[2] + bowl.height,
    ];
    let rot = jaw_across(0.0, std::f64::consts::PI, &plan.start[holder.index()].pose.rot);
    let press = offset(rim, [0.0, 0.0, TCP_TO_PAD_TIP - STEADY_PRESS]);
    let at = |pos| ArmTarget { pose: Pose { pos, rot }, gripper: 0.0 };
    plan.arm(holder, at(offset(press, [0.0, 0.0, 0.06])), 14, "steady").arm(
        holder,
        at(press),
        8,
        "steady",
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::{IDENTITY, angle_between};

    #[test]
    fn min_jerk_starts_and_ends_at_rest() {
        assert_eq!(min_jerk(0.0), 0.0);
        assert_eq!(min_jerk(1.0), 1.0);
        assert!((min_jerk(0.5) - 0.5).abs() < 1e-12);
        let h = 1e-6;
        assert!((min_jerk(h) - min_jerk(0.0)) / h < 1e-9);
        assert!((min_jerk(1.0) - min_jerk(1.0 - h)) / h < 1e-6);
    }

    #[test]
    fn interpolation_follows_the_geodesic() {
        let a = Pose { pos: [0.0; 3], rot: IDENTITY };
        let b = Pose { pos: [1.0, 2.0, 3.0], rot: axis_angle([0.0, 0.0, 1.0], 1.2) };
        let mid = interpolate(&a, &b, 0.5);
        assert_eq!(mid.pos, [0.5, 1.0, 1.5]);
        assert!(angle_between(&mid.rot, &axis_angle([0.0, 0.0, 1.0], 0.6)) < 1e-9);
        assert!(angle_between(&interpolate(&a, &b, 1.0).rot, &b.rot) < 1e-9);
    }

    #[test]
    fn jaw_closes_across_the_requested_direction() {
        let near = tool_down(0.3);
        let rot = jaw_across(1.0, std::f64::consts::PI, &near);
        let jaw = crate::rotation::column(&rot, 1);
        assert!(
            (jaw[0].abs() - 1f64.cos().abs()).abs() < 1e-9
                && (jaw[1].abs() - 1f64.sin().abs()).abs() < 1e-9
        );
    }
}
