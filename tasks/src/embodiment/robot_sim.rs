//! An embodiment's model in motion: placed by joints, driven toward joint targets, read as
//! proprioception.

use std::f64::consts::PI;
use std::path::Path;

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{CONTROL_HZ, OBJECT, Robot, RobotSpec, TARGET, missing};
use crate::camera::CameraRig;
use crate::error::Result;
use crate::ik::{self, Chain, Goal, IkParams, IkSolution};
use crate::layout::ActionMode;
use crate::rotation::to_rot6d;
use crate::sim::{Data, Pose};

/// Model indices of one gripper joint, and its open and closed positions.
struct GripperIndex {
    qpos: usize,
    dof: usize,
    open: f64,
    closed: f64,
}

impl GripperIndex {
    fn position(&self, opening: f64) -> f64 {
        self.closed + opening * (self.open - self.closed)
    }
}

/// Model addresses of one arm's joints, gripper joints and tool site.
struct ArmJoints {
    qpos: Vec<usize>,
    dof: Vec<usize>,
    range: Vec<[f64; 2]>,
    gripper: Vec<GripperIndex>,
    tcp: Option<usize>,
}

impl ArmJoints {
    fn chain(&self) -> Option<Chain<'_>> {
        self.tcp.map(|site| Chain { qpos: &self.qpos, dof: &self.dof, range: &self.range, site })
    }
}

/// An embodiment's composed model and a state of it: placed by joints, read as proprioception.
pub struct RobotSim {
    spec: RobotSpec,
    arms: Vec<ArmJoints>,
    data: Data,
    /// Scratch data for kinematic queries (IK) that must not disturb the state.
    kin: Data,
    /// The mocap index of the [`TARGET`] marker.
    target: usize,
    /// The qpos and dof addresses of the [`OBJECT`]'s free joint, in a world that has it.
    object: Option<(usize, usize)>,
    /// Physics steps per control step.
    substeps: usize,
}

impl RobotSim {
    pub fn new(robot: Robot, dir: &Path) -> Result<Self> {
        Self::build(robot, dir, false)
    }

    /// The embodiment with the [`OBJECT`] cube on its table.
    pub fn with_object(robot: Robot, dir: &Path) -> Result<Self> {
        Self::build(robot, dir, true)
    }

    fn build(robot: Robot, dir: &Path, object: bool) -> Result<Self> {
        let (spec, model) = (robot.spec(), robot.build(dir, object)?);
        let find = |kind, kind_name: &'static str, name: &str| {
            model.name_to_id(kind, name).ok_or_else(|| missing(kind_name, name))
        };
        let joint = |name: &str| find(MjtObjBase::mjOBJ_JOINT, "joint", name);
        let arms =
            spec.arms
                .iter()
                .map(|arm| {
                    let ids = arm.joints.iter().map(|j| joint(j)).collect::<Result<Vec<_>>>()?;
                    let gripper = arm
                        .gripper
                        .iter()
                        .map(|g| {
                            let id = joint(&g.joint)?;
                            let (qpos, dof) =
                                (model.jnt_qposadr()[id] as usize, model.jnt_dofadr()[id] as usize);
                            Ok(GripperIndex { qpos, dof, open: g.open, closed: g.closed })
                        })
                        .collect::<Result<Vec<_>>>()?;
                    Ok(ArmJoints {
                        qpos: ids.iter().map(|&i| model.jnt_qposadr()[i] as usize).collect(),
                        dof: ids.iter().map(|&i| model.jnt_dofadr()[i] as usize).collect(),
                        // A continuous joint (no limits in the model) turns one full turn.
                        range: ids
                            .iter()
                            .map(|&i| {
                                if model.jnt_limited()[i] {
                                    model.jnt_range()[i]
                                } else {
                                    [-PI, PI]
                                }
                            })
                            .collect(),
                        gripper,
                        tcp: arm
                            .tcp_site
                            .as_deref()
                            .map(|s| find(MjtObjBase::mjOBJ_SITE, "site", s))
                            .transpose()?,
                    })
                })
                .collect::<Result<_>>()?;
        let target = find(MjtObjBase::mjOBJ_BODY, "mocap body", TARGET)?;
        let target = usize::try_from(model.body_mocapid()[target])
            .map_err(|_| missing("mocap body", TARGET))?;
        let object = object
            .then(|| {
                joint(OBJECT)
                    .map(|j| (model.jnt_qposadr()[j] as usize, model.jnt_dofadr()[j] as usize))
            })
            .transpose()?;
        let substeps = ((1.0 / CONTROL_HZ) / model.ffi().opt.timestep).round().max(1.0) as usize;
        let kin = MjData::new(Box::new(model.clone()));
        let mut data = MjData::new(Box::new(model));
        data.forward();
        Ok(Self { spec, arms, data, kin, target, object, substeps })
    }

    pub fn spec(&self) -> &RobotSpec {
        &self.spec
    }

    pub fn data(&self) -> &Data {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut Data {
        &mut self.data
    }

    /// A renderer of the embodiment's observation cameras, `width` x `height` pixels each.
    pub fn camera_rig(&self, width: usize, height: usize) -> Result<CameraRig> {
        let names: Vec<&str> = self.spec.cameras.iter().map(String::as_str).collect();
        CameraRig::new(self.data.model(), &names, width, height)
    }

    /// Back to the model's initial state (every joint, velocity, warm start and the clock), then
    /// every arm at home with its gripper open: an episode never inherits the last one's state
    /// (the 2F-85's passive linkage joints, for one, are not placed by `place`).
    pub fn reset_home(&mut self) {
        self.data.reset();
        for (a, arm) in self.spec.arms.clone().iter().enumerate() {
            self.place(a, &arm.home, 1.0);
        }
    }

    /// The joint limits of arm `arm`, per joint ([-pi, pi] for a continuous joint).
    pub fn joint_ranges(&self, arm: usize) -> &[[f64; 2]] {
        &self.arms[arm].range
    }

    /// Places arm `arm` at joint positions `q` (at rest) with its gripper at `opening` (0 closed,
    /// 1 open) and updates the kinematics.
    pub fn place(&mut self, arm: usize, q: &[f64], opening: f64) {
        let index = &self.arms[arm];
        assert_eq!(
            q.len(),
            index.qpos.len(),
            "{} arm {arm} has {} joints",
            self.spec.robot.id(),
            index.qpos.len()
        );
        for (&a, &v) in index.qpos.iter().zip(q) {
            self.data.qpos_mut()[a] = v;
        }
        for &d in &index.dof {
            self.data.qvel_mut()[d] = 0.0;
        }
        for g in &index.gripper {
            self.data.qpos_mut()[g.qpos] = g.position(opening);
            self.data.qvel_mut()[g.dof] = 0.0;
        }
        self.data.forward();
    }

    /// The pose of arm `arm`'s tool site at joint angles `q`, on scratch data (the state is
    /// untouched); `None` for an arm without a tool site.
    pub fn tool_pose_at(&mut self, arm: usize, q: &[f64]) -> Option<Pose> {
        let chain = self.arms[arm].chain()?;
        Some(ik::forward(&mut self.kin, chain, q))
    }

    /// Joint angles of arm `arm` that put its tool site at `target` (its whole pose or only its
    /// position), on scratch data; `None` for an arm without a tool site.
    pub fn solve_ik(
        &mut self,
        arm: usize,
        goal: Goal,
        target: &Pose,
        q_init: &[f64],
        params: &IkParams,
    ) -> Option<IkSolution> {
        let chain = self.arms[arm].chain()?;
        Some(ik::solve(&mut self.kin, chain, goal, target, q_init, params))
    }

    /// The action that commands joint targets `q[arm]` and openings `opening[arm]` in the
    /// embodiment's action space: the targets themselves, or the tool pose they put the tool at.
    pub fn action_for(&mut self, q: &[Vec<f64>], opening: &[f64]) -> Vec<f32> {
        let mut out = Vec::new();
        for a in 0..self.arms.len() {
            match self.spec.action_mode {
                ActionMode::Joint => out.extend(q[a].iter().map(|&v| v as f32)),
                ActionMode::EndEffector => {
                    let pose = self
                        .tool_pose_at(a, &q[a])
                        .expect("end-effector embodiments have tool sites");
                    out.extend(pose.pos.iter().map(|&v| v as f32));
                    out.extend(to_rot6d(&pose.rot).iter().map(|&v| v as f32));
                }
            }
            out.push(opening[a] as f32);
        }
        out
    }

    /// The current pose of arm `arm`'s tool site; `None` for an arm without one.
    pub fn tool_pose(&self, arm: usize) -> Option<Pose> {
        let site = self.arms[arm].tcp?;
        Some(Pose { pos: self.data.site_xpos()[site], rot: self.data.site_xmat()[site] })
    }

    /// The joint angles of arm `arm`.
    pub fn arm_q(&self, arm: usize) -> Vec<f64> {
        self.arms[arm].qpos.iter().map(|&a| self.data.qpos()[a]).collect()
    }

    /// Moves the [`TARGET`] marker.
    pub fn set_target(&mut self, pos: [f64; 3]) {
        self.data.mocap_pos_mut()[self.target] = pos;
        self.data.forward();
    }

    /// Puts the [`OBJECT`] cube at rest at `pos`, square to the world; an error in a world
    /// without it.
    pub fn place_object(&mut self, pos: [f64; 3]) -> Result<()> {
        let (q, v) = self.object.ok_or_else(|| missing("joint", OBJECT))?;
        self.data.qpos_mut()[q..q + 7]
            .copy_from_slice(&[pos[0], pos[1], pos[2], 1.0, 0.0, 0.0, 0.0]);
        self.data.qvel_mut()[v..v + 6].fill(0.0);
        self.data.forward();
        Ok(())
    }

    /// Where the [`OBJECT`] cube's centre is; `None` in a world without it.
    pub fn object_pos(&self) -> Option<[f64; 3]> {
        let (q, _) = self.object?;
        let p = self.data.qpos();
        Some([p[q], p[q + 1], p[q + 2]])
    }

    /// One control step (1 / [`CONTROL_HZ`] s of physics) towards joint targets `q[arm]` and
    /// gripper openings `opening[arm]`.
    ///
    /// One controller for every embodiment, whatever actuators its files define (the build
    /// disables them): joint-space PD plus the bias forces (gravity, Coriolis), applied as
    /// generalised forces, each joint's gains scaled by its diagonal of the mass matrix so that
    /// every joint of every robot settles at the same rate (critically damped, 4 Hz).
    pub fn step_toward(&mut self, q: &[Vec<f64>], opening: &[f64]) {
        const OMEGA: f64 = 2.0 * PI * 4.0;
        let nv = self.data.model().ffi().nv as usize;
        let mut mass = vec![0.0; nv * nv];
        let goals: Vec<(usize, usize, f64)> = self
            .arms
            .iter()
            .enumerate()
            .flat_map(|(a, arm)| {
                let joints =
                    arm.qpos.iter().zip(&arm.dof).zip(&q[a]).map(|((&p, &d), &g)| (p, d, g));
                joints
                    .chain(arm.gripper.iter().map(move |g| (g.qpos, g.dof, g.position(opening[a]))))
                    .collect::<Vec<_>>()
            })
            .collect();
        let mut forces = vec![0.0; goals.len()];
        for _ in 0..self.substeps {
            // Positions and velocities first (bias forces, mass matrix), then the forces, then the
            // integration: the forces are those of the state being integrated.
            self.data.step1();
            // SAFETY: the model and data pointers are live and `mass` holds nv x nv values.
            unsafe {
                mujoco_rs::mujoco_c::mj_fullM(
                    self.data.model().ffi(),
                    self.data.ffi(),
                    mass.as_mut_ptr(),
                )
            };
            let d = &self.data;
            // Gravity that the model's own `gravcomp` bodies (the FR5 arm's) already cancel
            // passively is not cancelled twice.
            let bias = |v: usize| d.qfrc_bias()[v] - d.qfrc_gravcomp()[v];
            for (force, &(p, v, goal)) in forces.iter_mut().zip(&goals) {
                *force = bias(v)
                    + mass[v * nv + v]
                        * (OMEGA * OMEGA * (goal - d.qpos()[p]) - 2.0 * OMEGA * d.qvel()[v]);
            }
            let applied = self.data.qfrc_applied_mut();
            for (&force, &(_, v, _)) in forces.iter().zip(&goals) {
                applied[v] = force;
            }
            self.data.step2();
        }
    }

    /// The proprio vector of the current state (see the module's docs for the layout).
    pub fn proprio(&self) -> Vec<f32> {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let mut out = Vec::new();
        for arm in &self.arms {
            out.extend(arm.qpos.iter().map(|&a| qpos[a] as f32));
            out.extend(arm.dof.iter().map(|&a| qvel[a] as f32));
            let opening = arm
                .gripper
                .iter()
                .map(|g| (qpos[g.qpos] - g.closed) / (g.open - g.closed))
                .sum::<f64>()
                / arm.gripper.len() as f64;
            out.push(opening as f32);
            if let Some(site) = arm.tcp {
                out.extend(self.data.site_xpos()[site].iter().map(|&v| v as f32));
                out.extend(to_rot6d(&self.data.site_xmat()[site]).iter().map(|&v| v as f32));
            }
        }
        out
    }
}
