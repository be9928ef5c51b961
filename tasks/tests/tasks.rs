//! The four tasks against the real MuJoCo: success detectors on constructed states, variants,
//! determinism and the scripted experts.

use mujoco_rs::wrappers::mj_model::MjtObjBase;
use tasks::EnvConfig;
use tasks::arm::Side;
use tasks::task::expert::{ArmTarget, encode};
use tasks::task::{Catalog, TaskEnv, TaskName, Variant};

const UPRIGHT: [f64; 4] = [1.0, 0.0, 0.0, 0.0];

fn blind(task: TaskName, variant: Variant) -> TaskEnv {
    TaskEnv::new(
        task,
        variant,
        EnvConfig { cameras: vec![], ..EnvConfig::default() },
        Catalog::builtin(),
    )
    .unwrap()
}

/// Holds both arms where they are with the jaws open.
fn hold(env: &TaskEnv) -> Vec<f32> {
    encode(&Side::BOTH.map(|s| ArmTarget { pose: env.env().sim().tcp_pose(s), gripper: 1.0 }))
}

fn body(env: &TaskEnv, name: &str) -> usize {
    env.env().sim().id(MjtObjBase::mjOBJ_BODY, "body", name).unwrap()
}

fn hold_steps(env: &mut TaskEnv, n: usize) -> bool {
    let action = hold(env);
    (0..n).any(|_| env.step(&action).unwrap().success)
}

#[test]
fn pick_cup_needs_a_lifted_grasp() {
    let mut env = blind(TaskName::PickCup, Variant::InDistribution);
    env.reset(0).unwrap();
    assert!(!hold_steps(&mut env, 15), "a resting cup counted as picked");
    // Lifted but not grasped: teleported 15 cm up, it falls back and never counts.
    let cup = body(&env, "cup");
    let pos = env.env().sim().body_pose(cup).pos;
    env.env_mut().sim_mut().place_free_body(cup, [pos[0], pos[1], pos[2] + 0.15], UPRIGHT);
    assert!(!hold_steps(&mut env, 15), "a cup in the air without a grasp counted as picked");
    assert!(!env.progress().stages[1], "no grasp happened");

    let outcome = env.run_expert(0, |_, _| {}).unwrap();
    assert!(outcome.success, "expert failed at {:?}", outcome.failed_stage);
    assert!(env.progress().stages.iter().all(|&s| s));
    let cup = body(&env, "cup");
    assert!(env.env().sim().body_pose(cup).pos[2] > tasks::scene::TABLE_HEIGHT + 0.1);
}

#[test]
fn pour_counts_beans_inside_the_bowl() {
    let beans = Catalog::builtin().beans.count;
    for (inside, expect) in [(true, true), (false, false)] {
        let mut env = blind(TaskName::Pour, Variant::InDistribution);
        env.reset(2).unwrap();
        let bowl = env.env().sim().body_pose(body(&env, "bowl")).pos;
        for k in 0..beans {
            let id = body(&env, &format!("bean_{k}"));
            let (dx, dy) = ((k % 3) as f64 * 0.02 - 0.02, (k / 3 % 3) as f64 * 0.02 - 0.02);
            let pos = if inside {
                [bowl[0] + dx, bowl[1] + dy, bowl[2] + 0.02 + (k / 9) as f64 * 0.02]
            } else {
                [bowl[0] + dx - 0.2, bowl[1] + dy, bowl[2] + 0.01 + (k / 9) as f64 * 0.02]
            };
            env.env_mut().sim_mut().place_free_body(id, pos, UPRIGHT);
        }
        assert_eq!(hold_steps(&mut env, 15), expect, "beans inside the bowl: {inside}");
    }
}

fn geom_top(env: &TaskEnv, geom: &str) -> [f64; 3] {
    let sim = env.env().sim();
    let id = sim.id(MjtObjBase::mjOBJ_GEOM, "geom", geom).unwrap();
    let p = sim.data().geom_xpos()[id];
    [p[0], p[1], p[2] + sim.model().geom_size()[id][2]]
}

#[test]
fn place_pan_succeeds_on_the_rack_not_on_the_table() {
    let mut env = blind(TaskName::PlacePan, Variant::InDistribution);
    env.reset(4).unwrap();
    assert!(!hold_steps(&mut env, 15), "a pan resting on the table counted as placed");
    let pan = body(&env, "pan");
    let top = geom_top(&env, "rack_top");
    env.env_mut().sim_mut().place_free_body(pan, [top[0], top[1], top[2] + 0.002], UPRIGHT);
    assert!(hold_steps(&mut env, 15), "a pan resting on the rack did not count");
}

#[test]
fn stirring_expert_stirs_twice_inside_the_bowl() {
    let mut env = blind(TaskName::Stirring, Variant::InDistribution);
    let outcome = env.run_expert(1, |_, _| {}).unwrap();
    assert!(outcome.success, "expert failed at {:?}", outcome.failed_stage);
    assert!(env.progress().stages.iter().all(|&s| s));
}

#[test]
fn variant_object_sets_are_disjoint() {
    let c = Catalog::builtin();
    fn check<T: PartialEq + std::fmt::Debug>(
        family: &str,
        ind: &[T],
        shift: &[T],
        name: impl Fn(&T) -> &str,
    ) {
        assert!(ind.len() >= 3 && shift.len() >= 3, "{family}: at least 3 instances per variant");
        for a in ind {
            for b in shift {
                assert!(a != b && name(a) != name(b), "{family}: {a:?} is in both variants");
            }
        }
    }
    check("cup", &c.cup.in_distribution, &c.cup.object_shift, |x| &x.name);
    check("container", &c.container.in_distribution, &c.container.object_shift, |x| &x.name);
    check("bowl", &c.bowl.in_distribution, &c.bowl.object_shift, |x| &x.name);
    check("pan", &c.pan.in_distribution, &c.pan.object_shift, |x| &x.name);
    check("rack", &c.rack.in_distribution, &c.rack.object_shift, |x| &x.name);
    check("spoon", &c.spoon.in_distribution, &c.spoon.object_shift, |x| &x.name);
    assert_eq!(c.cup.for_variant(Variant::SceneShift), &c.cup.in_distribution[..]);
}

#[test]
fn one_task_variant_seed_gives_identical_episodes() {
    for task in TaskName::ALL {
        let run = || {
            let mut env = blind(task, Variant::SceneShift);
            let mut trace = Vec::new();
            env.run_expert(5, |ts, a| trace.push((ts.observation.proprio.clone(), a.to_vec())))
                .unwrap();
            trace
        };
        let (a, b) = (run(), run());
        assert!(!a.is_empty());
        assert!(a == b, "{}: two runs of one seed differ", task.name());
    }
}

#[test]
fn scene_shift_changes_what_the_cameras_see() {
    let cfg = EnvConfig::with_image_size(48);
    let first_images = |variant| {
        let mut env =
            TaskEnv::new(TaskName::PickCup, variant, cfg.clone(), Catalog::builtin()).unwrap();
        env.reset(3).unwrap().0.observation.images
    };
    let (plain, shifted) =
        (first_images(Variant::InDistribution), first_images(Variant::SceneShift));
    let diff: f64 = plain[0]
        .rgb
        .iter()
        .zip(&shifted[0].rgb)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .sum::<f64>()
        / plain[0].rgb.len() as f64;
    assert!(
        diff > 10.0,
        "scene_shift looks like in_distribution from 'high' (mean difference {diff:.1})"
    );
}

/// An experiment that places the overhead camera (`EnvConfig::scene`) sees through it in every
/// episode, and the other cameras see what they did.
#[test]
fn an_episode_sees_through_the_configured_cameras() {
    let first_images = |cfg: EnvConfig| {
        let mut env =
            TaskEnv::new(TaskName::PickCup, Variant::InDistribution, cfg, Catalog::builtin())
                .unwrap();
        env.reset(3).unwrap().0.observation.images
    };
    let plain = EnvConfig::with_image_size(48);
    let mut zoomed = plain.clone();
    zoomed.scene.high_camera.fovy /= 2.0;
    let (a, b) = (first_images(plain), first_images(zoomed));
    assert_ne!(a[0].rgb, b[0].rgb, "'high' must show the configured camera's view");
    assert_eq!(a[1..], b[1..], "the other cameras must not move");
}

#[test]
fn experts_succeed_on_the_first_seeds_of_every_cell() {
    for task in TaskName::ALL {
        for variant in Variant::ALL {
            let mut env = blind(task, variant);
            for seed in 0..3 {
                let outcome = env.run_expert(seed, |_, _| {}).unwrap();
                assert!(
                    outcome.success,
                    "{} / {} seed {seed}: expert failed at {:?}",
                    task.name(),
                    variant.name(),
                    outcome.failed_stage
                );
                assert!(outcome.steps <= env.task().max_steps());
            }
        }
    }
}
