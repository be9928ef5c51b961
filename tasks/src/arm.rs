//! The main embodiment's arm: a 6-DOF UR/FR5-class arm with a parallel-jaw gripper, built from
//! primitive geoms so that software rendering stays cheap.
//!
//! Link lengths follow the Fairino FR5 (shoulder 0.152 m, upper arm 0.425 m, forearm 0.395 m,
//! wrist offsets 0.102 m), which gives the ~0.92 m reach the paper's robot has. The joint layout
//! is UR-style: pan (z), lift, elbow, wrist 1 (parallel pitch axes), wrist 2 (about the wrist
//! link), wrist 3 (about the tool axis). Zero joint angles stand the arm straight up.

use serde::{Deserialize, Serialize};

/// Which arm of the bimanual robot. "Left" is the arm at +y, on the left of the `high` camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    Left,
    Right,
}

impl Side {
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn other(self) -> Side {
        match self {
            Side::Left => Side::Right,
            Side::Right => Side::Left,
        }
    }
}

pub const JOINTS: [&str; 6] =
    ["shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3"];
pub const DOF: usize = JOINTS.len();

/// Each finger slides this far from the centre line: the jaw opens to twice this.
pub const FINGER_TRAVEL: f64 = 0.05;
/// A closed-jaw command aims this far past the centre line, so the servo squeezes whatever the
/// jaw holds with a force that does not vanish for thin objects (kp x (width/2 + SQUEEZE)).
pub const SQUEEZE: f64 = 0.02;

const SHOULDER_HEIGHT: f64 = 0.152;
const UPPER_ARM: f64 = 0.425;
const FOREARM: f64 = 0.395;
const WRIST_1: f64 = 0.102;
const WRIST_2: f64 = 0.102;
const PALM: f64 = 0.05;
const FINGER: f64 = 0.065;
/// The tool centre point sits between the finger pads, this far from the palm.
pub const TCP_OFFSET: f64 = PALM + FINGER - TCP_TO_PAD_TIP;
/// The pads' tips reach this far past the tool centre point along the tool axis.
pub const TCP_TO_PAD_TIP: f64 = 0.015;

/// Joint limits in radians, per joint (UR-style +-2 pi would only invite wrap-around solutions).
pub const JOINT_RANGE: [[f64; 2]; DOF] =
    [[-3.0, 3.0], [-2.0, 2.0], [-2.8, 2.8], [-3.0, 3.0], [-3.0, 3.0], [-3.0, 3.0]];

/// The home configuration: wrist link level, tool pointing straight down about 0.29 m above the
/// table and 0.44 m in front of the base (lift + elbow + wrist 1 = pi/2 keeps the tool vertical).
pub const HOME: [f64; DOF] = [0.0, -0.3, 2.3, -0.43, 0.0, 0.0];

pub fn joint_name(side: Side, joint: &str) -> String {
    format!("{}_{joint}", side.name())
}
pub fn tcp_site(side: Side) -> String {
    format!("{}_tcp", side.name())
}
pub fn finger_joint(side: Side, finger: usize) -> String {
    format!("{}_finger_{finger}", side.name())
}
pub fn gripper_actuator(side: Side, finger: usize) -> String {
    format!("{}_grip_{finger}", side.name())
}
pub fn wrist_camera(side: Side) -> String {
    format!("{}_wrist", side.name())
}

/// MJCF of one arm mounted at `base_pos` with yaw `base_yaw` in radians (its +x faces the
/// workspace). Angles in the scene are radians throughout: joint ranges and ctrlranges too.
/// Arm links collide with the world (contype 2, conaffinity 1) but not with each other.
pub fn mjcf(
    side: Side,
    base_pos: [f64; 3],
    base_yaw: f64,
    link_rgba: &str,
    joint_rgba: &str,
) -> String {
    let s = side.name();
    let j = |name: &str| joint_name(side, name);
    let [bx, by, bz] = base_pos;
    format!(
        r#"
    <body gravcomp="1" name="{s}_base" pos="{bx} {by} {bz}" euler="0 0 {base_yaw}" childclass="arm">
      <geom type="cylinder" size="0.07 0.03" pos="0 0 0.03" rgba="{joint_rgba}"/>
      <body gravcomp="1" name="{s}_shoulder" pos="0 0 {SHOULDER_HEIGHT}">
        <joint name="{pan}" axis="0 0 1" range="{r0}"/>
        <geom type="cylinder" size="0.055 0.06" pos="0 0 -0.06" rgba="{joint_rgba}"/>
        <body gravcomp="1" name="{s}_upper_arm">
          <joint name="{lift}" axis="0 1 0" range="{r1}"/>
          <geom type="capsule" fromto="0 0 0 0 0 {UPPER_ARM}" size="0.045" rgba="{link_rgba}"/>
          <body gravcomp="1" name="{s}_forearm" pos="0 0 {UPPER_ARM}">
            <joint name="{elbow}" axis="0 1 0" range="{r2}"/>
            <geom type="capsule" fromto="0 0 0 0 0 {FOREARM}" size="0.038" rgba="{link_rgba}"/>
            <body gravcomp="1" name="{s}_wrist_1_link" pos="0 0 {FOREARM}">
              <joint name="{w1}" axis="0 1 0" range="{r3}"/>
              <geom type="cylinder" fromto="0 0 0 0 0 {WRIST_1}" size="0.035" rgba="{joint_rgba}"/>
              <body gravcomp="1" name="{s}_wrist_2_link" pos="0 0 {WRIST_1}">
                <joint name="{w2}" axis="0 0 1" range="{r4}"/>
                <geom type="cylinder" fromto="0 0 0 0 0 {WRIST_2}" size="0.033" rgba="{link_rgba}"/>
                <body gravcomp="1" name="{s}_wrist_3_link" pos="0 0 {WRIST_2}" euler="0 {half_pi} 0">
                  <joint name="{w3}" axis="0 0 1" range="{r5}"/>
                  <geom type="cylinder" size="0.032 0.012" pos="0 0 0.012" rgba="{joint_rgba}"/>
                  <geom type="box" size="0.02 0.055 {palm_half}" pos="0 0 {palm_half}" rgba="{joint_rgba}"/>
                  <camera name="{s}_wrist" pos="{cam_x} 0 0" xyaxes="{cam_xy}" fovy="75"/>
                  <site name="{s}_tcp" pos="0 0 {TCP_OFFSET}" size="0.006" rgba="1 0.2 0.2 0"/>
                  <body gravcomp="1" name="{s}_finger_0_link" pos="0 0 {PALM}">
                    <joint name="{s}_finger_0" class="finger" axis="0 1 0"/>
                    <geom name="{s}_pad_0" class="pad" pos="0 0.008 {finger_half}"/>
                  </body>
                  <body gravcomp="1" name="{s}_finger_1_link" pos="0 0 {PALM}">
                    <joint name="{s}_finger_1" class="finger" axis="0 -1 0"/>
                    <geom name="{s}_pad_1" class="pad" pos="0 -0.008 {finger_half}"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"#,
        pan = j(JOINTS[0]),
        lift = j(JOINTS[1]),
        elbow = j(JOINTS[2]),
        w1 = j(JOINTS[3]),
        w2 = j(JOINTS[4]),
        w3 = j(JOINTS[5]),
        r0 = range(0),
        r1 = range(1),
        r2 = range(2),
        r3 = range(3),
        r4 = range(4),
        r5 = range(5),
        palm_half = PALM / 2.0,
        finger_half = FINGER / 2.0,
        cam_x = WRIST_CAMERA_OFFSET,
        half_pi = std::f64::consts::FRAC_PI_2,
        cam_xy = wrist_camera_xyaxes(),
    )
}

/// The wrist camera sits beside the palm and looks past the fingers toward the tool axis,
/// 0.2 m out, with the fingers at the bottom of its image.
const WRIST_CAMERA_OFFSET: f64 = 0.07;

fn wrist_camera_xyaxes() -> String {
    let xy = crate::rotation::look_at_xyaxes(
        [WRIST_CAMERA_OFFSET, 0.0, 0.0],
        [0.0, 0.0, 0.2],
        [1.0, 0.0, 0.0],
    );
    xy.map(|v| format!("{v:.6}")).join(" ")
}

fn range(i: usize) -> String {
    format!("{} {}", JOINT_RANGE[i][0], JOINT_RANGE[i][1])
}

/// Defaults and actuators of both arms. Position servos with gravity compensation on the links
/// track IK targets closely at 2 ms steps with the implicit-fast integrator.
pub fn defaults_mjcf() -> String {
    format!(
        r#"
    <default class="arm">
      <joint damping="2" armature="0.05"/>
      <geom contype="2" conaffinity="1" density="800" condim="3"/>
      <position kp="800" kv="60" forcerange="-150 150"/>
      <default class="wrist">
        <position kp="300" kv="15" forcerange="-40 40"/>
      </default>
      <default class="finger">
        <joint type="slide" range="0 {FINGER_TRAVEL}" damping="5" armature="0.01"/>
        <position kp="600" kv="20" ctrlrange="-{SQUEEZE} {FINGER_TRAVEL}" forcerange="-40 40"/>
      </default>
      <default class="pad">
        <geom type="box" size="0.008 0.008 {finger_half}" friction="1.5 0.02 0.001" condim="4"
              solref="0.005 1" rgba="0.15 0.15 0.15 1"/>
      </default>
    </default>"#,
        finger_half = FINGER / 2.0
    )
}

pub fn actuators_mjcf(side: Side) -> String {
    let mut out = String::new();
    for (i, joint) in JOINTS.iter().enumerate() {
        let class = if i < 3 { "arm" } else { "wrist" };
        let name = joint_name(side, joint);
        out += &format!(
            "\n    <position class=\"{class}\" name=\"{name}\" joint=\"{name}\" ctrlrange=\"{}\"/>",
            range(i)
        );
    }
    for finger in 0..2 {
        out += &format!(
            "\n    <position class=\"finger\" name=\"{}\" joint=\"{}\"/>",
            gripper_actuator(side, finger),
            finger_joint(side, finger)
        );
    }
    out
}
