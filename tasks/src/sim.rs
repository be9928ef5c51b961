//! Owns one MuJoCo model and its data, and knows where the bimanual robot lives in them.
//!
//! Every other module goes through [`Sim`] for named lookups, so a renamed joint or site fails
//! once, here, with its name in the error.

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use crate::arm::{self, DOF, Side};
use crate::error::{Result, SimError};
use crate::rotation::{Mat3, Vec3, to_quat};

pub type Data = MjData<Box<MjModel>>;

/// Addresses of one arm's joints, actuators and tool site in the model.
#[derive(Clone, Debug)]
pub struct ArmIndex {
    pub qpos: [usize; DOF],
    pub dof: [usize; DOF],
    pub actuators: [usize; DOF],
    pub finger_qpos: [usize; 2],
    pub finger_dof: [usize; 2],
    pub grip_actuators: [usize; 2],
    pub tcp_site: usize,
    pub finger_bodies: [usize; 2],
    pub range: [[f64; 2]; DOF],
}

/// A pose of the tool centre point in the world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub pos: Vec3,
    pub rot: Mat3,
}

pub struct Sim {
    spec: MjSpec,
    data: Data,
    /// Scratch data for kinematic queries (IK) that must not disturb the simulated state.
    kin: Data,
    arms: [ArmIndex; 2],
}

fn lookup(model: &MjModel, kind: MjtObjBase, kind_name: &'static str, name: &str) -> Result<usize> {
    model
        .name_to_id(kind, name)
        .ok_or_else(|| SimError::MissingElement { kind: kind_name, name: name.to_string() })
}

impl ArmIndex {
    fn new(model: &MjModel, side: Side) -> Result<Self> {
        let joint = |name: &str| lookup(model, MjtObjBase::mjOBJ_JOINT, "joint", name);
        let actuator = |name: &str| lookup(model, MjtObjBase::mjOBJ_ACTUATOR, "actuator", name);
        let mut index = ArmIndex {
            qpos: [0; DOF],
            dof: [0; DOF],
            actuators: [0; DOF],
            finger_qpos: [0; 2],
            finger_dof: [0; 2],
            grip_actuators: [0; 2],
            tcp_site: lookup(model, MjtObjBase::mjOBJ_SITE, "site", &arm::tcp_site(side))?,
            range: [[0.0; 2]; DOF],
            finger_bodies: [0; 2],
        };
        for (i, name) in arm::JOINTS.iter().enumerate() {
            let full = arm::joint_name(side, name);
            let id = joint(&full)?;
            index.qpos[i] = model.jnt_qposadr()[id] as usize;
            index.dof[i] = model.jnt_dofadr()[id] as usize;
            index.range[i] = model.jnt_range()[id];
            index.actuators[i] = actuator(&full)?;
        }
        for finger in 0..2 {
            let id = joint(&arm::finger_joint(side, finger))?;
            index.finger_qpos[finger] = model.jnt_qposadr()[id] as usize;
            index.finger_dof[finger] = model.jnt_dofadr()[id] as usize;
            index.grip_actuators[finger] = actuator(&arm::gripper_actuator(side, finger))?;
            index.finger_bodies[finger] = model.jnt_bodyid()[id] as usize;
        }
        Ok(index)
    }
}

impl Sim {
    pub fn from_xml(xml: &str) -> Result<Self> {
        let mut spec =
            MjSpec::from_xml_string(xml).map_err(|e| SimError::Compile(e.to_string()))?;
        let model = spec.compile().map_err(|e| SimError::Compile(e.to_string()))?;
        Self::from_parts(spec, model)
    }

    fn from_parts(spec: MjSpec, model: MjModel) -> Result<Self> {
        let arms = [ArmIndex::new(&model, Side::Left)?, ArmIndex::new(&model, Side::Right)?];
        let kin = MjData::new(Box::new(model.clone()));
        let data = MjData::new(Box::new(model));
        Ok(Sim { spec, data, kin, arms })
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }
    pub fn data(&self) -> &Data {
        &self.data
    }
    pub fn data_mut(&mut self) -> &mut Data {
        &mut self.data
    }
    pub fn arm(&self, side: Side) -> &ArmIndex {
        &self.arms[side.index()]
    }
    pub fn id(&self, kind: MjtObjBase, kind_name: &'static str, name: &str) -> Result<usize> {
        lookup(self.model(), kind, kind_name, name)
    }
    /// Timestep of one physics step, in seconds.
    pub fn timestep(&self) -> f64 {
        self.model().opt().timestep
    }

    /// The scratch data of kinematic queries (`ik`), with one arm's addresses in it.
    pub(crate) fn kinematics(&mut self, side: Side) -> (&mut Data, &ArmIndex) {
        (&mut self.kin, &self.arms[side.index()])
    }

    pub fn reset(&mut self) {
        self.data.reset();
        self.data.forward();
    }

    pub fn step(&mut self) {
        self.data.step();
    }

    pub fn arm_qpos(&self, side: Side) -> [f64; DOF] {
        let qpos = self.data.qpos();
        self.arm(side).qpos.map(|a| qpos[a])
    }
    pub fn arm_qvel(&self, side: Side) -> [f64; DOF] {
        let qvel = self.data.qvel();
        self.arm(side).dof.map(|a| qvel[a])
    }
    /// Jaw opening (distance between the pads' travel) in metres.
    pub fn gripper_opening(&self, side: Side) -> f64 {
        let qpos = self.data.qpos();
        self.arm(side).finger_qpos.iter().map(|&a| qpos[a]).sum()
    }
    pub fn tcp_pose(&self, side: Side) -> Pose {
        let site = self.arm(side).tcp_site;
        Pose { pos: self.data.site_xpos()[site], rot: self.data.site_xmat()[site] }
    }

    /// Places an arm's joints directly (no dynamics), with zero velocity; call `forward` after.
    pub fn set_arm_qpos(&mut self, side: Side, q: &[f64; DOF]) {
        let index = self.arms[side.index()].clone();
        for (i, &qi) in q.iter().enumerate() {
            self.data.qpos_mut()[index.qpos[i]] = qi;
            self.data.qvel_mut()[index.dof[i]] = 0.0;
            self.data.ctrl_mut()[index.actuators[i]] = qi;
        }
    }
    pub fn set_arm_ctrl(&mut self, side: Side, q: &[f64; DOF]) {
        let index = &self.arms[side.index()];
        let ctrl = self.data.ctrl_mut();
        for (&a, &qi) in index.actuators.iter().zip(q) {
            ctrl[a] = qi;
        }
    }
    /// `open` in [0, 1]: 0 closes the jaw, 1 opens it fully.
    pub fn set_gripper_ctrl(&mut self, side: Side, open: f64) {
        let target = open.clamp(0.0, 1.0) * (arm::FINGER_TRAVEL + arm::SQUEEZE) - arm::SQUEEZE;
        let index = &self.arms[side.index()];
        let ctrl = self.data.ctrl_mut();
        for &a in &index.grip_actuators {
            ctrl[a] = target;
        }
    }
    /// Places the fingers directly at opening `open` in [0, 1] and holds them there.
    pub fn place_gripper(&mut self, side: Side, open: f64) {
        self.set_gripper_ctrl(side, open);
        let index = self.arms[side.index()].clone();
        for finger in 0..2 {
            self.data.qpos_mut()[index.finger_qpos[finger]] =
                open.clamp(0.0, 1.0) * arm::FINGER_TRAVEL;
            self.data.qvel_mut()[index.finger_dof[finger]] = 0.0;
        }
    }

    pub fn forward(&mut self) {
        self.data.forward();
    }

    // Runtime scene editing. Colours, lights and camera poses are plain model fields that
    // MuJoCo reads at every step and render; sizes go through the spec (see `set_geom_size`).

    pub fn set_geom_rgba(&mut self, name: &str, rgba: [f32; 4]) -> Result<()> {
        let id = self.id(MjtObjBase::mjOBJ_GEOM, "geom", name)?;
        // SAFETY: only a colour changes; no size, count or address of the model does.
        unsafe { self.data.model_mut() }.geom_rgba_mut()[id] = rgba;
        Ok(())
    }

    pub fn set_material_rgba(&mut self, name: &str, rgba: [f32; 4]) -> Result<()> {
        let id = self.id(MjtObjBase::mjOBJ_MATERIAL, "material", name)?;
        // SAFETY: only a colour changes.
        unsafe { self.data.model_mut() }.mat_rgba_mut()[id] = rgba;
        Ok(())
    }

    pub fn set_light(&mut self, name: &str, dir: Vec3, diffuse: [f32; 3]) -> Result<()> {
        let id = self.id(MjtObjBase::mjOBJ_LIGHT, "light", name)?;
        // SAFETY: light direction and colour only; sizes are unchanged.
        let model = unsafe { self.data.model_mut() };
        model.light_dir_mut()[id] = crate::rotation::normalize(dir);
        model.light_diffuse_mut()[id] = diffuse;
        Ok(())
    }

    /// Moves a camera (relative to its parent body) to `pos` with orientation `rot`.
    pub fn set_camera_pose(&mut self, name: &str, pos: Vec3, rot: &Mat3) -> Result<()> {
        let id = self.id(MjtObjBase::mjOBJ_CAMERA, "camera", name)?;
        // SAFETY: pose fields only; sizes are unchanged.
        let model = unsafe { self.data.model_mut() };
        model.cam_pos_mut()[id] = pos;
        model.cam_quat_mut()[id] = to_quat(rot);
        self.data.forward();
        Ok(())
    }

    /// Changes a geom's size. Writing `geom_size` in place would leave collision bounds stale,
    /// so this edits the spec and recompiles, carrying the simulation state over.
    pub fn set_geom_size(&mut self, name: &str, size: [f64; 3]) -> Result<()> {
        let geom = self
            .spec
            .geom_mut(name)
            .ok_or_else(|| SimError::MissingElement { kind: "geom", name: name.to_string() })?;
        *geom.size_mut() = size;
        let model = self.spec.compile().map_err(|e| SimError::Compile(e.to_string()))?;
        let (qpos, qvel, ctrl, time) = (
            self.data.qpos().to_vec(),
            self.data.qvel().to_vec(),
            self.data.ctrl().to_vec(),
            self.data.time(),
        );
        let spec = std::mem::replace(&mut self.spec, MjSpec::new());
        *self = Self::from_parts(spec, model)?;
        self.data.qpos_mut().copy_from_slice(&qpos);
        self.data.qvel_mut().copy_from_slice(&qvel);
        self.data.ctrl_mut().copy_from_slice(&ctrl);
        self.data.set_time(time);
        self.data.forward();
        Ok(())
    }

    /// World position and orientation of a body's frame.
    pub fn body_pose(&self, body: usize) -> Pose {
        Pose { pos: self.data.xpos()[body], rot: self.data.xmat()[body] }
    }

    /// Whether any contact touches both a geom of body `a` and a geom of body `b`.
    pub fn bodies_touch(&self, a: usize, b: usize) -> bool {
        let geom_body = self.model().geom_bodyid();
        self.data.contact().iter().any(|c| {
            let (b1, b2) =
                (geom_body[c.geom1 as usize] as usize, geom_body[c.geom2 as usize] as usize);
            (b1 == a && b2 == b) || (b1 == b && b2 == a)
        })
    }

    /// Whether each of an arm's two finger pads touches body `body`: a two-sided grasp.
    pub fn pads_touch(&self, side: Side, body: usize) -> bool {
        self.arm(side).finger_bodies.iter().all(|&f| self.bodies_touch(f, body))
    }

    /// Puts a free-jointed body at `pos` with orientation `quat` (w, x, y, z), at rest.
    pub fn place_free_body(&mut self, body: usize, pos: Vec3, quat: [f64; 4]) {
        let joint = self.model().body_jntadr()[body] as usize;
        let (qadr, dadr) =
            (self.model().jnt_qposadr()[joint] as usize, self.model().jnt_dofadr()[joint] as usize);
        let qpos = self.data.qpos_mut();
        qpos[qadr..qadr + 3].copy_from_slice(&pos);
        qpos[qadr + 3..qadr + 7].copy_from_slice(&quat);
        self.data.qvel_mut()[dadr..dadr + 6].fill(0.0);
    }

    /// Whether every entry of the physics state is finite.
    pub fn state_is_finite(&self) -> bool {
        self.data.qpos().iter().chain(self.data.qvel()).all(|v| v.is_finite())
    }
}
