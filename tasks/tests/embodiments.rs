//! The composed models of the pretraining embodiments (`tasks::embodiment`), built in the real
//! MuJoCo from the files `just setup` unpacks: every named joint, gripper, site and camera is
//! there, the sizes add up to those of their parts, and the proprio reader reads what the
//! simulator holds.

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::{MjtJoint, MjtObjBase};
use rand::{Rng, SeedableRng};
use tasks::ActionMode;
use tasks::embodiment::{Robot, RobotSim, robots_dir};
use tasks::ik::{Goal, IkParams};
use tasks::rotation::{angle_between, norm, sub};

fn build(robot: Robot) -> MjModel {
    robot
        .build(&robots_dir(), false)
        .unwrap_or_else(|e| panic!("{}: {e} (run `just setup`)", robot.id()))
}

#[test]
fn every_embodiment_composes_with_its_joints_gripper_and_cameras() {
    // (nq, nu) of each composition, as the sums of its parts' sizes that tests/robots.rs checks
    // against the Python bindings: ALOHA's scene less its cube's free joint (23 - 7), Panda arm 7
    // + hand 2 (7 + 2 actuators), UR5e 6 + 2F-85 8 (6 + 1 actuators), Jaco arm 6 + hand 3 (no
    // actuators in dm_control's XML), one FR5 arm 6 + two fingers (8 servos).
    let sizes = [(16, 16), (9, 9), (14, 7), (9, 0), (8, 8)];
    for (robot, (nq, nu)) in Robot::ALL.into_iter().zip(sizes) {
        let (model, spec) = (build(robot), robot.spec());
        let id = robot.id();
        assert_eq!((model.ffi().nq as usize, model.ffi().nu as usize), (nq, nu), "{id}: (nq, nu)");
        for arm in &spec.arms {
            assert_eq!(arm.home.len(), arm.joints.len(), "{id}: a home angle per joint");
            for (j, home) in arm.joints.iter().zip(&arm.home) {
                let jid = model
                    .name_to_id(MjtObjBase::mjOBJ_JOINT, j)
                    .unwrap_or_else(|| panic!("{id}: no joint {j}"));
                assert_eq!(model.jnt_type()[jid], MjtJoint::mjJNT_HINGE, "{id}: {j} is a hinge");
                let [lo, hi] = model.jnt_range()[jid];
                assert!(
                    !model.jnt_limited()[jid] || (lo..=hi).contains(home),
                    "{id}: {j} home {home} outside [{lo}, {hi}]"
                );
            }
            for g in &arm.gripper {
                let jid = model
                    .name_to_id(MjtObjBase::mjOBJ_JOINT, &g.joint)
                    .unwrap_or_else(|| panic!("{id}: no joint {}", g.joint));
                let [lo, hi] = model.jnt_range()[jid];
                for end in [g.open, g.closed] {
                    assert!(
                        (lo - 1e-9..=hi + 1e-9).contains(&end),
                        "{id}: {} opens/closes at {end}, its range is [{lo}, {hi}]",
                        g.joint
                    );
                }
            }
            if let Some(site) = &arm.tcp_site {
                assert!(
                    model.name_to_id(MjtObjBase::mjOBJ_SITE, site).is_some(),
                    "{id}: no site {site}"
                );
            }
        }
        for cam in &spec.cameras {
            assert!(
                model.name_to_id(MjtObjBase::mjOBJ_CAMERA, cam).is_some(),
                "{id}: no camera {cam}"
            );
        }
    }
}

#[test]
fn the_embodiments_differ_in_what_the_standardizer_must_unify() {
    let specs: Vec<_> = Robot::ALL.iter().map(|r| r.spec()).collect();
    let distinct = |f: &dyn Fn(&tasks::embodiment::RobotSpec) -> usize| {
        let mut v: Vec<usize> = specs.iter().map(f).collect();
        v.sort();
        v.dedup();
        v
    };
    assert_eq!(distinct(&|s| s.arms.len()), vec![1, 2], "arm counts");
    assert_eq!(distinct(&|s| s.arms[0].joints.len()), vec![6, 7], "arm DOF");
    assert_eq!(distinct(&|s| s.arms[0].gripper.len()), vec![2, 3], "gripper joints");
    assert_eq!(distinct(&|s| s.cameras.len()), vec![1, 2, 4], "camera counts");
    for mode in [ActionMode::Joint, ActionMode::EndEffector] {
        assert!(specs.iter().any(|s| s.action_mode == mode), "some embodiment acts in {mode:?}");
    }
    let mut ids: Vec<_> = Robot::ALL.iter().map(|r| r.id()).collect();
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), Robot::ALL.len(), "ids are unique");
}

#[test]
fn proprio_reads_joints_gripper_opening_and_tool_pose_from_the_simulator() {
    for robot in Robot::ALL {
        let mut sim = RobotSim::new(robot, &robots_dir()).unwrap();
        let spec = sim.spec().clone();
        let joint_q = |a: usize, k: usize| 0.1 * (k as f64 + 1.0) - 0.2 * a as f64;
        for opening in [1.0, 0.0, 0.5] {
            for (a, arm) in spec.arms.iter().enumerate() {
                sim.place(
                    a,
                    &(0..arm.joints.len()).map(|k| joint_q(a, k)).collect::<Vec<_>>(),
                    opening,
                );
            }
            let (p, model, data) = (sim.proprio(), sim.data().model(), sim.data());
            let mut at = 0;
            for (a, arm) in spec.arms.iter().enumerate() {
                let n = arm.joints.len();
                for (k, j) in arm.joints.iter().enumerate() {
                    let qadr = model.jnt_qposadr()
                        [model.name_to_id(MjtObjBase::mjOBJ_JOINT, j).unwrap()]
                        as usize;
                    assert_eq!(data.qpos()[qadr], joint_q(a, k), "{}: {j} placed", robot.id());
                    assert!(
                        (p[at + k] as f64 - joint_q(a, k)).abs() < 1e-6,
                        "{}: {j} read",
                        robot.id()
                    );
                }
                assert!(p[at + n..at + 2 * n].iter().all(|v| *v == 0.0), "{}: at rest", robot.id());
                assert!(
                    (p[at + 2 * n] as f64 - opening).abs() < 1e-6,
                    "{}: opening {} read {}",
                    robot.id(),
                    opening,
                    p[at + 2 * n]
                );
                at += 2 * n + 1;
                if let Some(site) = &arm.tcp_site {
                    let sid = model.name_to_id(MjtObjBase::mjOBJ_SITE, site).unwrap();
                    assert_eq!(
                        &p[at..at + 3],
                        &data.site_xpos()[sid].map(|v| v as f32),
                        "{}: tool position",
                        robot.id()
                    );
                    let r6: f32 = p[at + 3..at + 9].iter().map(|v| v * v).sum();
                    assert!(
                        (r6 - 2.0).abs() < 1e-5,
                        "{}: two unit columns, squared norm {r6}",
                        robot.id()
                    );
                    at += 9;
                }
            }
            assert_eq!(p.len(), at, "{}: nothing else recorded", robot.id());
        }
    }
}

/// The single arm keeps the main scene's kinematics through the composition (angles in radians,
/// nothing rescaled): at the home pose its tool sits where the bimanual robot's right tool does,
/// relative to the arm's base.
#[test]
fn the_single_fr5_arm_has_the_main_arms_kinematics() {
    let tool_in_base = |model: &MjModel, prefix: &str| {
        let mut data = MjData::new(model);
        for (j, q) in tasks::arm::JOINTS.iter().zip(tasks::arm::HOME) {
            let name = format!("{prefix}{}", tasks::arm::joint_name(tasks::arm::Side::Right, j));
            data.qpos_mut()[model.jnt_qposadr()
                [model.name_to_id(MjtObjBase::mjOBJ_JOINT, &name).unwrap()]
                as usize] = q;
        }
        data.forward();
        let base =
            model.name_to_id(MjtObjBase::mjOBJ_BODY, &format!("{prefix}right_base")).unwrap();
        let tcp = model.name_to_id(MjtObjBase::mjOBJ_SITE, &format!("{prefix}right_tcp")).unwrap();
        let (p, r, t) = (data.xpos()[base], data.xmat()[base], data.site_xpos()[tcp]);
        let d = [t[0] - p[0], t[1] - p[1], t[2] - p[2]];
        // R^T d, with R row-major.
        [0, 1, 2].map(|c| (0..3).map(|k| r[3 * k + c] * d[k]).sum::<f64>())
    };
    let main = MjModel::from_xml_string(
        &tasks::SceneXml::new(tasks::SceneParams::default(), [64, 64]).to_xml(),
    )
    .unwrap();
    let (want, got) = (tool_in_base(&main, ""), tool_in_base(&build(Robot::Fr5Single), "arm/"));
    for k in 0..3 {
        assert!(
            (want[k] - got[k]).abs() < 1e-9,
            "tool in base frame: bimanual {want:?}, single {got:?}"
        );
    }
}

/// At home every observation camera of every embodiment draws a picture with something in it
/// (at joint zero the single FR5 arm's wrist camera looked into the black sky).
#[test]
fn every_embodiment_camera_sees_something_at_home() {
    for robot in Robot::ALL {
        let mut sim = RobotSim::new(robot, &robots_dir()).unwrap();
        sim.reset_home();
        let mut rig = sim.camera_rig(64, 64).unwrap();
        let images = rig.render(sim.data_mut()).unwrap();
        assert_eq!(images.len(), sim.spec().cameras.len(), "{}: one image per camera", robot.id());
        for (image, name) in images.iter().zip(&sim.spec().cameras) {
            assert!(
                image.contrast() > 5.0,
                "{} {name} looks blank (contrast {:.2})",
                robot.id(),
                image.contrast()
            );
        }
    }
}

/// IK on every arm with a tool site, whole pose and position only: targets that a configuration
/// near home attains (so they are reachable) are reached from home.
#[test]
fn ik_reaches_reachable_targets_on_every_embodiment() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let params = IkParams::default();
    for robot in Robot::ALL {
        let mut sim = RobotSim::new(robot, &robots_dir()).unwrap();
        for (a, arm) in sim.spec().arms.clone().iter().enumerate() {
            if arm.tcp_site.is_none() {
                assert!(
                    sim.tool_pose_at(a, &arm.home).is_none(),
                    "{}: no tool site, no IK",
                    robot.id()
                );
                continue;
            }
            let ranges = sim.joint_ranges(a).to_vec();
            let mut worst = (0.0f64, 0.0f64);
            for trial in 0..20 {
                let q: Vec<f64> = arm
                    .home
                    .iter()
                    .zip(&ranges)
                    .map(|(h, [lo, hi])| {
                        (h + rng.random_range(-0.5..0.5)).clamp(lo + 0.05, hi - 0.05)
                    })
                    .collect();
                let target = sim.tool_pose_at(a, &q).unwrap();
                let goal = if trial % 2 == 0 { Goal::Pose } else { Goal::Position };
                let solution = sim.solve_ik(a, goal, &target, &arm.home, &params).unwrap();
                assert_eq!(solution.q.len(), arm.joints.len());
                let reached = sim.tool_pose_at(a, &solution.q).unwrap();
                let (pos_err, rot_err) =
                    (norm(sub(reached.pos, target.pos)), angle_between(&reached.rot, &target.rot));
                assert!(
                    pos_err < 5e-3 && (goal == Goal::Position || rot_err < 2f64.to_radians()),
                    "{} {goal:?}: target {:?} missed by {:.2} mm, {:.2} deg after {} iterations",
                    robot.id(),
                    target.pos,
                    pos_err * 1e3,
                    rot_err.to_degrees(),
                    solution.iterations
                );
                worst = (
                    worst.0.max(pos_err),
                    if goal == Goal::Pose { worst.1.max(rot_err) } else { worst.1 },
                );
            }
            eprintln!(
                "{}: worst IK error {:.3} mm, {:.3} deg",
                robot.id(),
                worst.0 * 1e3,
                worst.1.to_degrees()
            );
        }
    }
}

/// Every pretraining task's expert succeeds on at least 90% of seeds on every embodiment,
/// judged from the simulator (the tool's or the cube's distance to the marker); holding home
/// with the gripper open instead does not.
#[test]
fn every_pretraining_expert_succeeds_on_every_embodiment() {
    const SEEDS: u64 = 20;
    for (robot, task) in tasks::pretraining::corpus() {
        let mut episode = task.create(robot).unwrap();
        let (mut expert, mut still, mut worst) = (0, 0, 0.0f64);
        for seed in 0..SEEDS {
            let outcome = episode.run_expert(seed).unwrap();
            expert += outcome.success as u32;
            worst = worst.max(outcome.distance);
            episode.reset(seed).unwrap();
            let home = (episode.sim().arm_q(0), 1.0);
            for _ in 0..task.steps() {
                episode.step(&home);
            }
            still += episode.outcome().success as u32;
        }
        let (name, id) = (task.name(), robot.id());
        eprintln!(
            "{id}: {name} expert {expert}/{SEEDS} (worst distance {:.1} mm), holding home {still}/{SEEDS}",
            worst * 1e3
        );
        assert!(
            expert as f64 >= 0.9 * SEEDS as f64,
            "{id}: the {name} expert succeeded {expert}/{SEEDS}"
        );
        assert!(still <= 2, "{id}: holding home succeeded at {name} {still}/{SEEDS}");
    }
}
