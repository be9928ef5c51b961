//! The bimanual kitchen-table scene as procedurally generated MJCF.
//!
//! Everything a variant may change about what the cameras see (colours, lights, camera poses,
//! layout) is a field of [`SceneParams`], so one struct describes a scene and the same params
//! always give the same XML.

use serde::{Deserialize, Serialize};

use crate::arm::{self, Side};
use crate::rotation::{Vec3, look_at_xyaxes};

/// Height of the table top above the floor, in metres.
pub const TABLE_HEIGHT: f64 = 0.75;
/// Half extents of the table top (x toward the operator's far side, y between the arms).
pub const TABLE_HALF: [f64; 2] = [0.45, 0.65];
/// The arm bases sit on the table at y = +-ARM_BASE_Y, facing each other.
pub const ARM_BASE_Y: f64 = 0.55;

/// The four observation cameras, in the order observations list them.
pub const CAMERAS: [&str; 4] = ["high", "low", "left_wrist", "right_wrist"];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraPose {
    pub pos: Vec3,
    pub target: Vec3,
    /// Vertical field of view in degrees.
    pub fovy: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightParams {
    /// Direction the key light shines in (need not be normalised).
    pub dir: Vec3,
    pub diffuse: [f32; 3],
    pub ambient: [f32; 3],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SceneParams {
    /// Tint of the table's material (a faint checker texture, so that motion is visible to the
    /// wrist cameras); edit it at run time with `Sim::set_material_rgba("table", ..)`.
    pub table_rgba: [f32; 4],
    pub floor_rgba: [f32; 4],
    pub wall_rgba: [f32; 4],
    pub arm_rgba: [f32; 4],
    pub joint_rgba: [f32; 4],
    pub light: LightParams,
    pub high_camera: CameraPose,
    pub low_camera: CameraPose,
}

impl Default for SceneParams {
    fn default() -> Self {
        SceneParams {
            table_rgba: [0.62, 0.47, 0.33, 1.0],
            floor_rgba: [0.35, 0.36, 0.38, 1.0],
            wall_rgba: [0.86, 0.84, 0.78, 1.0],
            arm_rgba: [0.82, 0.83, 0.85, 1.0],
            joint_rgba: [0.25, 0.32, 0.45, 1.0],
            light: LightParams {
                dir: [0.3, 0.2, -1.0],
                diffuse: [0.7, 0.7, 0.7],
                ambient: [0.35, 0.35, 0.35],
            },
            high_camera: CameraPose {
                pos: [-0.3, 0.0, 1.95],
                target: [0.1, 0.0, TABLE_HEIGHT],
                fovy: 58.0,
            },
            low_camera: CameraPose {
                pos: [-0.75, 0.0, 1.2],
                target: [0.15, 0.0, TABLE_HEIGHT + 0.03],
                fovy: 58.0,
            },
        }
    }
}

fn rgba(c: [f32; 4]) -> String {
    format!("{} {} {} {}", c[0], c[1], c[2], c[3])
}
fn rgb(c: [f32; 3]) -> String {
    format!("{} {} {}", c[0], c[1], c[2])
}
fn v3(v: Vec3) -> String {
    format!("{} {} {}", v[0], v[1], v[2])
}

fn camera_mjcf(name: &str, pose: &CameraPose) -> String {
    let xy = look_at_xyaxes(pose.pos, pose.target, [0.0, 0.0, 1.0]);
    format!(
        "\n    <camera name=\"{name}\" pos=\"{}\" xyaxes=\"{} {} {} {} {} {}\" fovy=\"{}\"/>",
        v3(pose.pos),
        xy[0],
        xy[1],
        xy[2],
        xy[3],
        xy[4],
        xy[5],
        pose.fovy
    )
}

/// Builds the MJCF of the bimanual scene; tasks add their objects with [`SceneXml::add_body`].
#[derive(Clone, Debug)]
pub struct SceneXml {
    params: SceneParams,
    offscreen: [usize; 2],
    bodies: Vec<String>,
}

impl SceneXml {
    /// `offscreen` is the largest image (width, height) any renderer of this model will draw.
    pub fn new(params: SceneParams, offscreen: [usize; 2]) -> Self {
        SceneXml { params, offscreen, bodies: Vec::new() }
    }

    /// Adds MJCF (bodies, geoms) to the worldbody.
    pub fn add_body(&mut self, xml: String) {
        self.bodies.push(xml);
    }

    pub fn to_xml(&self) -> String {
        let p = &self.params;
        let [tx, ty] = TABLE_HALF;
        let leg_h = TABLE_HEIGHT / 2.0;
        let mut legs = String::new();
        for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
            legs += &format!(
                "\n      <geom type=\"box\" size=\"0.03 0.03 {leg_h}\" pos=\"{} {} {}\" rgba=\"{}\"/>",
                sx * (tx - 0.05),
                sy * (ty - 0.05),
                leg_h - TABLE_HEIGHT + 0.0,
                rgba(p.table_rgba)
            );
        }
        let arms: String = Side::BOTH
            .iter()
            .map(|&side| {
                let (y, yaw) = match side {
                    Side::Left => (ARM_BASE_Y, -std::f64::consts::FRAC_PI_2),
                    Side::Right => (-ARM_BASE_Y, std::f64::consts::FRAC_PI_2),
                };
                arm::mjcf(side, [0.0, y, TABLE_HEIGHT], yaw, &rgba(p.arm_rgba), &rgba(p.joint_rgba))
            })
            .collect();
        let actuators: String = Side::BOTH.iter().map(|&s| arm::actuators_mjcf(s)).collect();
        format!(
            r#"<mujoco model="tenma_bimanual">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <global offwidth="{ow}" offheight="{oh}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="{amb}" diffuse="0.15 0.15 0.15" specular="0 0 0"/>
    <rgba haze="0.15 0.25 0.35 1"/>
  </visual>
  <asset>
    <texture name="table_grain" type="2d" builtin="checker" width="256" height="256" rgb1="1 1 1" rgb2="{grain}"/>
    <material name="table" texture="table_grain" texrepeat="6 9" rgba="{table}"/>
  </asset>
  <default>
    <geom contype="1" conaffinity="1" friction="1 0.01 0.001"/>{defaults}
  </default>
  <worldbody>
    <light name="key" directional="true" castshadow="false" pos="0 0 3" dir="{ldir}" diffuse="{ldiff}" specular="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="{floor}"/>
    <geom name="back_wall" type="box" size="0.05 2.5 1.5" pos="1.6 0 1.5" rgba="{wall}" contype="0" conaffinity="0"/>
    <body name="table" pos="0 0 {table_z}">
      <geom name="table_top" type="box" size="{tx} {ty} 0.02" pos="0 0 -0.02" material="table"/>{legs}
    </body>{cam_high}{cam_low}{arms}{bodies}
  </worldbody>
  <actuator>{actuators}
  </actuator>
</mujoco>
"#,
            ow = self.offscreen[0],
            oh = self.offscreen[1],
            amb = rgb(p.light.ambient),
            defaults = arm::defaults_mjcf(),
            ldir = v3(p.light.dir),
            ldiff = rgb(p.light.diffuse),
            floor = rgba(p.floor_rgba),
            wall = rgba(p.wall_rgba),
            table_z = TABLE_HEIGHT,
            table = rgba(p.table_rgba),
            grain = rgb([0.86, 0.84, 0.82]),
            cam_high = camera_mjcf("high", &p.high_camera),
            cam_low = camera_mjcf("low", &p.low_camera),
            bodies = self.bodies.concat(),
        )
    }
}
