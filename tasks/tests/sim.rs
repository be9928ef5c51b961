//! Integration tests against the real MuJoCo 3.17 library and the real offscreen renderer.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tasks::arm::{self, DOF, Side};
use tasks::ik::IkParams;
use tasks::layout::{self, ActionMode};
use tasks::rotation::{angle_between, norm, sub, to_rot6d};
use tasks::{Env, EnvConfig, Pose, SimError, StepType};

fn blind_env(mode: ActionMode) -> Env {
    Env::new(EnvConfig { cameras: vec![], action_mode: mode, ..EnvConfig::default() }).unwrap()
}

/// An end-effector action that holds both arms at `poses` with the gripper at `gripper`.
fn ee_action(poses: [Pose; 2], gripper: f32) -> Vec<f32> {
    let mut a = Vec::new();
    for pose in poses {
        a.extend(pose.pos.iter().map(|&v| v as f32));
        a.extend(to_rot6d(&pose.rot).iter().map(|&v| v as f32));
        a.push(gripper);
    }
    a
}

#[test]
fn ik_reaches_random_reachable_targets_per_arm() {
    let mut env = blind_env(ActionMode::EndEffector);
    env.reset(0).unwrap();
    let sim = env.sim_mut();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let params = IkParams::default();
    for side in Side::BOTH {
        let mut worst = (0.0f64, 0.0f64);
        for _ in 0..20 {
            // A target is reachable when some configuration attains it: take one near home.
            let q: [f64; DOF] = std::array::from_fn(|i| {
                let [lo, hi] = arm::JOINT_RANGE[i];
                (arm::HOME[i] + rng.random_range(-0.6..0.6)).clamp(lo + 0.05, hi - 0.05)
            });
            let target = sim.forward_kinematics(side, &q);
            let solution = sim.solve_ik(side, &target, &arm::HOME, &params);
            let reached = sim.forward_kinematics(side, &solution.q.clone().try_into().unwrap());
            let pos_err = norm(sub(reached.pos, target.pos));
            let rot_err = angle_between(&reached.rot, &target.rot);
            assert!(
                pos_err < 5e-3 && rot_err < 2f64.to_radians(),
                "{side:?}: target {:?} missed by {:.2} mm, {:.2} deg after {} iterations",
                target.pos,
                pos_err * 1e3,
                rot_err.to_degrees(),
                solution.iterations
            );
            worst = (worst.0.max(pos_err), worst.1.max(rot_err));
        }
        eprintln!(
            "{side:?}: worst IK error {:.3} mm, {:.3} deg",
            worst.0 * 1e3,
            worst.1.to_degrees()
        );
    }
}

#[test]
fn servos_bring_the_tool_to_an_end_effector_target() {
    let mut env = blind_env(ActionMode::EndEffector);
    env.reset(3).unwrap();
    let start = Side::BOTH.map(|s| env.sim().tcp_pose(s));
    let mut goal = start;
    goal[0].pos = [start[0].pos[0] + 0.08, start[0].pos[1] - 0.05, start[0].pos[2] - 0.1];
    goal[1].pos = [start[1].pos[0] - 0.06, start[1].pos[1] + 0.04, start[1].pos[2] + 0.05];
    let action = ee_action(goal, 0.5);
    for _ in 0..20 {
        env.step(&action).unwrap();
    }
    for side in Side::BOTH {
        let pose = env.sim().tcp_pose(side);
        let pos_err = norm(sub(pose.pos, goal[side.index()].pos));
        let rot_err = angle_between(&pose.rot, &goal[side.index()].rot);
        assert!(
            pos_err < 5e-3 && rot_err < 2f64.to_radians(),
            "{side:?}: {:.2} mm, {:.2} deg",
            pos_err * 1e3,
            rot_err.to_degrees()
        );
        let opening = env.sim().gripper_opening(side);
        let expected = 2.0 * (0.5 * (arm::FINGER_TRAVEL + arm::SQUEEZE) - arm::SQUEEZE);
        assert!(
            (opening - expected).abs() < 2e-3,
            "{side:?}: jaw at {opening} m for a half-open command, expected {expected}"
        );
    }
}

#[test]
fn random_actions_keep_the_state_finite() {
    for mode in [ActionMode::EndEffector, ActionMode::Joint] {
        let mut env = Env::new(EnvConfig {
            cameras: vec![],
            action_mode: mode,
            max_steps: 1000,
            ..EnvConfig::default()
        })
        .unwrap();
        env.reset(11).unwrap();
        let spec = env.action_spec();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for step in 0..1000 {
            let action: Vec<f32> = spec
                .minimum
                .iter()
                .zip(&spec.maximum)
                .map(|(&lo, &hi)| rng.random_range(lo..=hi))
                .collect();
            let ts = env.step(&action).unwrap();
            assert!(!ts.info.diverged, "{mode:?}: diverged at step {step}");
            assert!(
                ts.observation.proprio.iter().all(|v| v.is_finite()),
                "{mode:?}: non-finite proprio at {step}"
            );
            assert_eq!(ts.step_type, if step == 999 { StepType::Last } else { StepType::Mid });
        }
        assert!(env.sim().state_is_finite());
    }
}

#[test]
fn one_seed_gives_identical_observation_bytes_and_seeds_differ() {
    let cfg = EnvConfig { image_width: 64, image_height: 48, ..EnvConfig::default() };
    let run = |seed: u64| {
        let mut env = Env::new(cfg.clone()).unwrap();
        let mut steps = vec![env.reset(seed).unwrap()];
        let home = Side::BOTH.map(|s| env.sim().tcp_pose(s));
        for t in 0..3 {
            let mut goal = home;
            goal[0].pos[2] -= 0.02 * t as f64;
            steps.push(env.step(&ee_action(goal, 1.0)).unwrap());
        }
        steps
    };
    let (a, b, c) = (run(42), run(42), run(43));
    for (x, y) in a.iter().zip(&b) {
        for (ix, iy) in x.observation.images.iter().zip(&y.observation.images) {
            assert!(ix.rgb == iy.rgb, "same seed gave different image bytes");
        }
        let bits = |p: &[f32]| p.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&x.observation.proprio), bits(&y.observation.proprio));
    }
    assert_ne!(
        a[0].observation.proprio, c[0].observation.proprio,
        "different seeds gave the same initial state"
    );
    assert!(
        a[0].observation.images.iter().zip(&c[0].observation.images).any(|(x, y)| x.rgb != y.rgb)
    );
}

#[test]
fn every_camera_has_the_configured_size_and_is_not_blank() {
    let mut env =
        Env::new(EnvConfig { image_width: 80, image_height: 60, ..EnvConfig::default() }).unwrap();
    let ts = env.reset(0).unwrap();
    let specs = env.observation_spec();
    assert_eq!(ts.observation.images.len(), 4);
    for (image, spec) in ts.observation.images.iter().zip(&specs) {
        assert_eq!((image.width, image.height), (80, 60), "{}", spec.name);
        assert_eq!(image.rgb.len(), 80 * 60 * 3);
        assert_eq!(spec.shape, vec![60, 80, 3]);
        assert!(
            image.contrast() > 5.0,
            "{} looks blank (contrast {:.2})",
            spec.name,
            image.contrast()
        );
    }
    assert_eq!(specs.last().unwrap().shape, vec![layout::PROPRIO_DIM]);
    assert_eq!(ts.observation.proprio.len(), layout::PROPRIO_DIM);
}

fn mean_abs_diff(a: &tasks::Image, b: &tasks::Image) -> f64 {
    a.rgb.iter().zip(&b.rgb).map(|(&x, &y)| (x as f64 - y as f64).abs()).sum::<f64>()
        / a.rgb.len() as f64
}

#[test]
fn wrist_cameras_move_with_their_arms() {
    let mut env = Env::new(EnvConfig {
        image_width: 64,
        image_height: 64,
        action_mode: ActionMode::Joint,
        ..EnvConfig::default()
    })
    .unwrap();
    let before = env.reset(0).unwrap().observation.images;
    let cam_pos = |env: &Env| {
        let model = env.sim().model();
        let id = |n: &str| {
            model.name_to_id(mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_CAMERA, n).unwrap()
        };
        [
            env.sim().data().cam_xpos()[id("left_wrist")],
            env.sim().data().cam_xpos()[id("right_wrist")],
        ]
    };
    let cams_before = cam_pos(&env);
    // Swing only the left arm: pan by 0.4 rad and lift by 0.2 rad.
    let mut action = Vec::new();
    for side in Side::BOTH {
        let mut q = env.sim().arm_qpos(side);
        if side == Side::Left {
            q[0] += 0.4;
            q[1] += 0.2;
        }
        action.extend(q.iter().map(|&v| v as f32));
        action.push(1.0);
    }
    let mut after = before.clone();
    for _ in 0..10 {
        after = env.step(&action).unwrap().observation.images;
    }
    let cams_after = cam_pos(&env);
    let moved = |i: usize| norm(sub(cams_after[i], cams_before[i]));
    assert!(moved(0) > 0.1, "left wrist camera moved only {:.3} m", moved(0));
    assert!(moved(1) < 0.01, "right wrist camera moved {:.3} m with its arm still", moved(1));
    // Cameras in order high, low, left_wrist, right_wrist.
    let diff: Vec<f64> = before.iter().zip(&after).map(|(a, b)| mean_abs_diff(a, b)).collect();
    assert!(
        diff[2] > 3.0 && diff[3] < 0.5,
        "left wrist view should change, right should not: {diff:?}"
    );
}

#[test]
fn scene_edits_take_effect() {
    let mut env = Env::new(EnvConfig::with_image_size(64)).unwrap();
    let before = env.reset(0).unwrap().observation.images;
    env.sim_mut().set_material_rgba("table", [0.1, 0.6, 0.2, 1.0]).unwrap();
    let recoloured = env.render().unwrap();
    assert!(
        mean_abs_diff(&before[0], &recoloured[0]) > 10.0,
        "table colour change not visible from 'high'"
    );

    let rot = tasks::rotation::axis_angle([0.0, 1.0, 0.0], 1.3);
    env.sim_mut().set_camera_pose("low", [-0.6, 0.3, 1.4], &rot).unwrap();
    let moved = env.render().unwrap();
    assert!(
        mean_abs_diff(&recoloured[1], &moved[1]) > 5.0,
        "moving the 'low' camera did not change its view"
    );

    let proprio = env.proprio();
    env.sim_mut().set_geom_size("table_top", [0.3, 0.5, 0.02]).unwrap();
    let model = env.sim().model();
    let id = model
        .name_to_id(mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_GEOM, "table_top")
        .unwrap();
    assert_eq!(model.geom_size()[id], [0.3, 0.5, 0.02]);
    assert!(
        model.geom_rbound()[id] < 0.6,
        "collision bound not updated: {}",
        model.geom_rbound()[id]
    );
    assert_eq!(env.proprio(), proprio, "recompiling lost the state");
    assert!(env.render().is_ok(), "renderer failed after recompiling the model");

    assert!(matches!(
        env.sim_mut().set_geom_rgba("no_such_geom", [0.0; 4]),
        Err(SimError::MissingElement { .. })
    ));
}

#[test]
fn bad_actions_and_configs_are_rejected_with_clear_errors() {
    let mut env = blind_env(ActionMode::EndEffector);
    assert!(matches!(env.step(&[0.0; 20]), Err(SimError::NeedsReset)));
    env.reset(0).unwrap();
    let err = env.step(&[0.0; 7]).unwrap_err();
    assert!(err.to_string().contains("7 values") && err.to_string().contains("20"), "{err}");
    let mut nan = ee_action(Side::BOTH.map(|s| env.sim().tcp_pose(s)), 1.0);
    nan[14] = f32::NAN;
    let err = env.step(&nan).unwrap_err();
    assert!(err.to_string().contains("right.ee_rot6d.1"), "{err}");

    let bad = EnvConfig { cameras: vec!["ceiling".into()], ..EnvConfig::default() };
    let err = Env::new(bad).err().unwrap();
    assert!(err.to_string().contains("ceiling"), "{err}");
    let err = toml::from_str::<EnvConfig>("image_widht = 3").unwrap_err();
    assert!(err.to_string().contains("image_widht"), "{err}");
}
