//! The observation and action layouts shared with the policies (through the harness).
//!
//! Per arm, proprioception is `[joint_pos(6), joint_vel(6), gripper(1), ee_pos(3), ee_rot6d(6)]`
//! and an end-effector action is `[ee_pos(3), ee_rot6d(6), gripper(1)]`; a joint action is
//! `[joint_pos(6), gripper(1)]`. Arms are concatenated left then right.

use serde::{Deserialize, Serialize};

use crate::arm::{self, DOF, Side};
use crate::scene::{TABLE_HALF, TABLE_HEIGHT};

pub const PROPRIO_PER_ARM: usize = DOF + DOF + 1 + 3 + 6;
pub const PROPRIO_DIM: usize = 2 * PROPRIO_PER_ARM;
/// Joint speeds beyond this (rad/s) are outside the proprio spec's bounds.
pub const MAX_JOINT_SPEED: f32 = 6.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionMode {
    /// Per arm: tool-centre-point target position, 6-D rotation, gripper opening in [0, 1].
    EndEffector,
    /// Per arm: joint position targets, gripper opening in [0, 1].
    Joint,
}

impl ActionMode {
    pub fn per_arm(self) -> usize {
        match self {
            ActionMode::EndEffector => 3 + 6 + 1,
            ActionMode::Joint => DOF + 1,
        }
    }
    pub fn dim(self) -> usize {
        2 * self.per_arm()
    }
    pub fn name(self) -> &'static str {
        match self {
            ActionMode::EndEffector => "end_effector",
            ActionMode::Joint => "joint",
        }
    }
}

/// Where end-effector targets may go: the table's footprint, from just above its top to 0.75 m
/// over it. Targets outside are clamped into it.
pub const WORKSPACE_MIN: [f64; 3] = [-TABLE_HALF[0], -TABLE_HALF[1], TABLE_HEIGHT + 0.005];
pub const WORKSPACE_MAX: [f64; 3] = [TABLE_HALF[0], TABLE_HALF[1], TABLE_HEIGHT + 0.75];

/// Shape, dtype, bounds and element names of one array, in the dm_env spirit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArraySpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: String,
    /// Per-element bounds (empty for images, whose bounds are the dtype's: 0..=255).
    pub minimum: Vec<f32>,
    pub maximum: Vec<f32>,
    pub element_names: Vec<String>,
}

struct SpecBuilder {
    min: Vec<f32>,
    max: Vec<f32>,
    names: Vec<String>,
}

impl SpecBuilder {
    fn new() -> Self {
        SpecBuilder { min: vec![], max: vec![], names: vec![] }
    }
    fn push(&mut self, name: String, lo: f32, hi: f32) {
        self.names.push(name);
        self.min.push(lo);
        self.max.push(hi);
    }
    fn push_xyz(&mut self, prefix: &str, lo: [f64; 3], hi: [f64; 3]) {
        for (i, axis) in ["x", "y", "z"].iter().enumerate() {
            self.push(format!("{prefix}.{axis}"), lo[i] as f32, hi[i] as f32);
        }
    }
    fn push_rot6d(&mut self, prefix: &str) {
        for i in 0..6 {
            self.push(format!("{prefix}.{i}"), -1.0, 1.0);
        }
    }
    fn build(self, name: &str) -> ArraySpec {
        ArraySpec {
            name: name.to_string(),
            shape: vec![self.names.len()],
            dtype: "float32".into(),
            minimum: self.min,
            maximum: self.max,
            element_names: self.names,
        }
    }
}

pub fn proprio_spec() -> ArraySpec {
    let mut b = SpecBuilder::new();
    for side in Side::BOTH {
        let s = side.name();
        for (i, j) in arm::JOINTS.iter().enumerate() {
            b.push(
                format!("{s}.joint_pos.{j}"),
                arm::JOINT_RANGE[i][0] as f32,
                arm::JOINT_RANGE[i][1] as f32,
            );
        }
        for j in arm::JOINTS {
            b.push(format!("{s}.joint_vel.{j}"), -MAX_JOINT_SPEED, MAX_JOINT_SPEED);
        }
        b.push(format!("{s}.gripper"), 0.0, (2.0 * arm::FINGER_TRAVEL) as f32);
        b.push_xyz(&format!("{s}.ee_pos"), WORKSPACE_MIN, WORKSPACE_MAX);
        b.push_rot6d(&format!("{s}.ee_rot6d"));
    }
    b.build("proprio")
}

pub fn action_spec(mode: ActionMode) -> ArraySpec {
    let mut b = SpecBuilder::new();
    for side in Side::BOTH {
        let s = side.name();
        match mode {
            ActionMode::EndEffector => {
                b.push_xyz(&format!("{s}.ee_pos"), WORKSPACE_MIN, WORKSPACE_MAX);
                b.push_rot6d(&format!("{s}.ee_rot6d"));
            }
            ActionMode::Joint => {
                for (i, j) in arm::JOINTS.iter().enumerate() {
                    b.push(
                        format!("{s}.joint_pos.{j}"),
                        arm::JOINT_RANGE[i][0] as f32,
                        arm::JOINT_RANGE[i][1] as f32,
                    );
                }
            }
        }
        b.push(format!("{s}.gripper"), 0.0, 1.0);
    }
    b.build(&format!("action_{}", mode.name()))
}

pub fn image_spec(camera: &str, width: usize, height: usize) -> ArraySpec {
    ArraySpec {
        name: format!("image.{camera}"),
        shape: vec![height, width, 3],
        dtype: "uint8".into(),
        minimum: vec![],
        maximum: vec![],
        element_names: vec![],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_agree_with_layout_constants() {
        assert_eq!(proprio_spec().element_names.len(), PROPRIO_DIM);
        assert_eq!(action_spec(ActionMode::EndEffector).shape, vec![20]);
        assert_eq!(action_spec(ActionMode::Joint).shape, vec![14]);
        let spec = proprio_spec();
        assert_eq!(spec.element_names[PROPRIO_PER_ARM], "right.joint_pos.shoulder_pan");
        assert!(spec.minimum.iter().zip(&spec.maximum).all(|(lo, hi)| lo < hi));
    }
}
