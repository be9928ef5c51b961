//! Each embodiment composed into one MuJoCo model: its own files, its gripper, a table and its
//! cameras.

use std::path::Path;

use mujoco_rs::prelude::*;

use super::{MOUNT, OBJECT, OBJECT_HALF, Robot, TARGET, missing};
use crate::arm::{self, Side};
use crate::error::{Result, SimError};
use crate::rotation::look_at_xyaxes;
use crate::scene::{TABLE_HALF, TABLE_HEIGHT};

impl Robot {
    /// The composed model: the robot's own files from `dir` (see [`robots_dir`](super::robots_dir)), its gripper
    /// attached at the wrist, on a table with the spec's cameras. Single arms are attached under
    /// `arm/` and their grippers under `gripper/`, into a world that carries the physics options
    /// of both parts (MuJoCo keeps the parent's options on an attach). With `object`, also the
    /// pretraining tasks' [`OBJECT`] cube, free on the table.
    pub fn build(self, dir: &Path, object: bool) -> Result<MjModel> {
        let load = |file: &str| {
            let path = dir.join(file);
            if !path.is_file() {
                return Err(SimError::Compile(format!(
                    "no robot model at {} (run `just setup`, or set TENMA_ROBOTS)",
                    path.display()
                )));
            }
            MjSpec::from_xml(&path)
                .map_err(|e| SimError::Compile(format!("{}: {e}", path.display())))
        };
        let mut spec = match self {
            Robot::AlohaViperX => {
                // ACT's transfer-cube scene without its cube: the arms, their table and cameras.
                let mut spec = load("aloha/bimanual_viperx_transfer_cube.xml")?;
                let cube = spec.body_mut("box").ok_or_else(|| missing("body", "box"))?;
                // SAFETY: the cube is deleted once and no handle into the spec is kept.
                unsafe { cube.delete() }
                    .map_err(|e| SimError::Compile(format!("deleting ALOHA's cube: {e}")))?;
                add_marker(&mut spec);
                // The tabletop mesh's contacts spun a light cube around on their own; an unseen
                // box of the mesh's extent (x +-0.61, y +-0.381 about 0.6, z -0.03..0) collides
                // instead.
                let table = spec.geom_mut("table").ok_or_else(|| missing("geom", "table"))?;
                table.with_contype(0).with_conaffinity(0);
                spec.world_body_mut()
                    .add_geom()
                    .with_name("table_top")
                    .with_type(MjtGeomBase::mjGEOM_BOX)
                    .with_size([0.6096, 0.381, 0.015])
                    .with_pos([0.0, 0.6, -0.015])
                    .with_group(3);
                spec
            }
            Robot::FrankaPanda => {
                let mut world = on_table("", &[("front", FRONT)], load("panda/robot.xml")?)?;
                let mut hand = load("panda/panda_gripper.xml")?;
                let wrist = world
                    .body_mut("arm/right_hand")
                    .ok_or_else(|| missing("body", "arm/right_hand"))?;
                wrist
                    .attach_by_deep_copy(&mut hand, "gripper/", "")
                    .map_err(|e| attach_error("the Panda hand", e))?;
                world
            }
            Robot::Ur5eRobotiq => {
                let options = format!("<option {GRASP_CONTACTS}/>");
                let mut world = on_table(
                    &options,
                    &[("front", FRONT), ("side", [0.45, -1.0, 0.55])],
                    load("ur5e/ur5e.xml")?,
                )?;
                let mut hand = load("robotiq_2f85/2f85.xml")?;
                let wrist = world
                    .site_mut("arm/attachment_site")
                    .ok_or_else(|| missing("site", "arm/attachment_site"))?;
                wrist
                    .attach_by_deep_copy(&mut hand, "gripper/", "")
                    .map_err(|e| attach_error("the 2F-85", e))?;
                world
            }
            Robot::KinovaJaco => {
                // A three-finger grasp slips under MuJoCo's default pyramidal friction cone
                // (pick 6/20 with this home).
                let options =
                    format!(r#"<option {GRASP_CONTACTS}><flag nativeccd="disable"/></option>"#);
                let mut world =
                    on_table(&options, &[("front", FRONT)], load("jaco/jaco_arm.xml")?)?;
                let mut hand = load("jaco/jaco_hand.xml")?;
                let wrist = world
                    .site_mut("arm/wristsite")
                    .ok_or_else(|| missing("site", "arm/wristsite"))?;
                wrist
                    .attach_by_deep_copy(&mut hand, "gripper/", "")
                    .map_err(|e| attach_error("the Jaco hand", e))?;
                world
            }
            Robot::Fr5Single => {
                let xml = format!(
                    "<mujoco model=\"fr5_single\"><compiler angle=\"radian\" autolimits=\"true\"/>\
                     <default>{}</default><worldbody>{}</worldbody><actuator>{}</actuator></mujoco>",
                    arm::defaults_mjcf(),
                    arm::mjcf(Side::Right, [0.0; 3], 0.0, "0.8 0.8 0.82 1", "0.3 0.3 0.35 1"),
                    arm::actuators_mjcf(Side::Right)
                );
                let arm =
                    MjSpec::from_xml_string(&xml).map_err(|e| SimError::Compile(e.to_string()))?;
                // The main scene's physics options (scene.rs).
                let options = r#"<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="5"/>"#;
                on_table(options, &[("front", FRONT)], arm)?
            }
        };
        if object {
            let [x, y, z] = self.spec().task_origin;
            // 50 g, its inertia given outright: ALOHA's compiler takes inertia from geom groups
            // 4-5 only, which cameras do not draw.
            let (mass, edge) = (0.05, 2.0 * OBJECT_HALF);
            let cube = spec.world_body_mut().add_body().with_name(OBJECT).with_pos([
                x + 0.45,
                y,
                z + OBJECT_HALF,
            ]);
            cube.with_mass(mass)
                .with_ipos([0.0; 3])
                .with_inertia([mass * edge * edge / 6.0; 3])
                .with_explicitinertial(true);
            cube.add_free_joint().with_name(OBJECT);
            cube.add_geom()
                .with_name(OBJECT)
                .with_type(MjtGeomBase::mjGEOM_BOX)
                .with_size([OBJECT_HALF; 3])
                .with_rgba([0.2, 0.4, 0.9, 1.0]);
        }
        let mut model =
            spec.compile().map_err(|e| SimError::Compile(format!("{}: {e}", self.id())))?;
        // The robots' own actuators (torque motors, servos of several gains, none at all) are
        // off: `RobotSim::step_toward` drives every joint the same way. No shadows and no
        // multisampling, as in the main scene (`scene.rs`): with them a reach episode's frames
        // took ~0.3 s each to draw on the software rasteriser.
        // SAFETY: scalar options and visual settings, which no size or address depends on.
        unsafe {
            let m = model.ffi_mut();
            m.opt.disableflags |= mujoco_rs::mujoco_c::mjtDisableBit::mjDSBL_ACTUATION as i32;
            m.vis.quality.shadowsize = 0;
            m.vis.quality.offsamples = 0;
        }
        if self == Robot::AlohaViperX {
            // ACT's scene holds its arms against their 800-1600 kp servos with 30-60 N m of joint
            // friction; with the servos off, that friction stalls the shared controller 0.2-0.3
            // rad short of its targets at the waist and shoulder.
            model.dof_frictionloss_mut().fill(0.0);
        }
        // Sites are frames for code (robosuite's Panda draws its grip site as a red sphere and a
        // green line in the hand camera's view): no camera sees them.
        for rgba in model.site_rgba_mut() {
            rgba[3] = 0.0;
        }
        Ok(model)
    }
}

fn attach_error(what: &str, e: MjEditError) -> SimError {
    SimError::Compile(format!("attaching {what}: {e}"))
}

/// The front camera of the single-arm robots, relative to the mount: beyond the table's far
/// edge, looking back over the workspace at the hand's height (the arms' home poses hold their
/// tools 0.2-0.35 m above the table).
const FRONT: [f64; 3] = [1.2, 0.0, 0.75];

/// The physics options of the worlds whose grippers hold a cube by friction (the UR5e's, the
/// Jaco's): an elliptic friction cone, impratio 10.
const GRASP_CONTACTS: &str = r#"integrator="implicitfast" cone="elliptic" impratio="10""#;

/// Where the single-arm robots' cameras look, relative to the mount: the middle of the reach.
const WORKSPACE: [f64; 3] = [0.45, 0.0, 0.1];

/// Adds the [`TARGET`] marker to a world, parked below the floor.
fn add_marker(spec: &mut MjSpec) {
    let marker = spec
        .world_body_mut()
        .add_body()
        .with_name(TARGET)
        .with_mocap(true)
        .with_pos([0.0, 0.0, -1.0]);
    marker
        .add_geom()
        .with_name(TARGET)
        .with_type(MjtGeomBase::mjGEOM_SPHERE)
        .with_size([0.02, 0.0, 0.0])
        .with_rgba([0.9, 0.15, 0.15, 1.0])
        .with_contype(0)
        .with_conaffinity(0);
}

/// A world with physics `options` (MJCF), a table and `cameras` (name, position relative to the
/// mount, all looking at [`WORKSPACE`]), with `arm` attached at the mount under `arm/`.
fn on_table(options: &str, cameras: &[(&str, [f64; 3])], mut arm: MjSpec) -> Result<MjSpec> {
    let [mx, my, mz] = MOUNT;
    let target = [mx + WORKSPACE[0], my + WORKSPACE[1], mz + WORKSPACE[2]];
    let cams: String = cameras
        .iter()
        .map(|(name, [x, y, z])| {
            let pos = [mx + x, my + y, mz + z];
            let xy =
                look_at_xyaxes(pos, target, [0.0, 0.0, 1.0]).map(|v| format!("{v:.6}")).join(" ");
            format!(
                "<camera name=\"{name}\" pos=\"{} {} {}\" xyaxes=\"{xy}\" fovy=\"60\"/>",
                pos[0], pos[1], pos[2]
            )
        })
        .collect();
    let [tx, ty] = TABLE_HALF;
    let xml = format!(
        "<mujoco><compiler angle=\"radian\" autolimits=\"true\"/>{options}<worldbody>\
         <light directional=\"true\" pos=\"0 0 3\" dir=\"0 0 -1\"/>\
         <geom name=\"floor\" type=\"plane\" size=\"3 3 0.1\" rgba=\"0.5 0.5 0.5 1\"/>\
         <geom name=\"table\" type=\"box\" size=\"{tx} {ty} 0.02\" pos=\"0 0 {}\" rgba=\"0.6 0.45 0.3 1\"/>\
         <site name=\"mount\" pos=\"{mx} {my} {mz}\"/>{cams}</worldbody></mujoco>",
        TABLE_HEIGHT - 0.02
    );
    let mut world = MjSpec::from_xml_string(&xml).map_err(|e| SimError::Compile(e.to_string()))?;
    add_marker(&mut world);
    let mount = world.site_mut("mount").expect("the world above has a mount site");
    mount
        .attach_by_deep_copy(&mut arm, "arm/", "")
        .map_err(|e| attach_error("the arm to the table", e))?;
    Ok(world)
}
