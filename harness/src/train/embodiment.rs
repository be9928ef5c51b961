//! How each embodiment's recorded vectors map onto the standardizer's canonical slots: the
//! main bimanual FR5-class robot, and the pretraining embodiments of `tasks::embodiment`.

use anyhow::{Context, Result, bail};
use policies::standardizer::{Embodiment, Field, SlotKind};
use tasks::EpisodeMeta;
use tasks::embodiment::{Robot, RobotSpec};
use tasks::layout::{self, ActionMode};

/// The id under which the standardizer keeps the main robot's statistics.
pub const EMBODIMENT: &str = "bimanual_fr5";

/// The layouts of `tasks::layout`: per arm, proprio `[joint_pos 6, joint_vel 6, gripper,
/// ee_pos 3, ee_rot6d 6]` and end-effector action `[ee_pos 3, ee_rot6d 6, gripper]`.
pub fn bimanual_fr5() -> Embodiment {
    let field = |arm, kind, count| Field { arm, kind, count };
    let state = (0..2)
        .flat_map(|arm| {
            [
                field(arm, SlotKind::JointPos, 6),
                field(arm, SlotKind::JointVel, 6),
                field(arm, SlotKind::Gripper, 1),
                field(arm, SlotKind::EePos, 3),
                field(arm, SlotKind::EeRot6d, 6),
            ]
        })
        .collect();
    let action = (0..2)
        .flat_map(|arm| {
            [
                field(arm, SlotKind::EePos, 3),
                field(arm, SlotKind::EeRot6d, 6),
                field(arm, SlotKind::Gripper, 1),
            ]
        })
        .collect();
    Embodiment { id: EMBODIMENT.to_string(), state, action }
}

/// A pretraining embodiment's layouts (tasks::embodiment's module docs): per arm, state
/// `[joint_pos, joint_vel, gripper]` then the tool pose where it records one; action
/// `[joint_pos, gripper]` or `[ee_pos, ee_rot6d, gripper]`. A single arm fills arm slot 0.
pub fn pretraining(spec: &RobotSpec) -> Embodiment {
    let field = |arm, kind, count| Field { arm, kind, count };
    let (mut state, mut action) = (Vec::new(), Vec::new());
    for (a, arm) in spec.arms.iter().enumerate() {
        let n = arm.joints.len();
        state.extend([
            field(a, SlotKind::JointPos, n),
            field(a, SlotKind::JointVel, n),
            field(a, SlotKind::Gripper, 1),
        ]);
        if arm.tcp_site.is_some() {
            state.extend([field(a, SlotKind::EePos, 3), field(a, SlotKind::EeRot6d, 6)]);
        }
        match spec.action_mode {
            ActionMode::Joint => action.push(field(a, SlotKind::JointPos, n)),
            ActionMode::EndEffector => {
                action.extend([field(a, SlotKind::EePos, 3), field(a, SlotKind::EeRot6d, 6)])
            }
        }
        action.push(field(a, SlotKind::Gripper, 1));
    }
    Embodiment { id: spec.robot.id().to_string(), state, action }
}

/// Every embodiment a model may see, in the order that numbers them for per-embodiment layers
/// (`ObsWindow::embodiment`, Tenma's `embodiment_projectors`): the main robot first.
pub fn ids() -> Vec<&'static str> {
    std::iter::once(EMBODIMENT).chain(Robot::ALL.map(Robot::id)).collect()
}

/// The main robot's number in [`ids`].
pub const MAIN_NUMBER: usize = 0;

/// The number of embodiment `id` in [`ids`].
pub fn index(id: &str) -> Result<usize> {
    ids()
        .iter()
        .position(|&i| i == id)
        .with_context(|| format!("embodiment '{id}' is none of {:?}", ids()))
}

/// The standardizer layout of an episode's embodiment, the main robot's or a pretraining
/// one's, once its recorded names are exactly those the layout assumes.
pub fn layout_of(meta: &EpisodeMeta) -> Result<Embodiment> {
    if meta.embodiment == EMBODIMENT {
        check_layout(meta)?;
        return Ok(bimanual_fr5());
    }
    let robot = Robot::parse(&meta.embodiment)
        .with_context(|| format!("embodiment '{}' is none of {:?}", meta.embodiment, ids()))?;
    let spec = robot.spec();
    if meta.action_mode != spec.action_mode.name() {
        bail!(
            "{}: action_mode '{}', its model acts in '{}'",
            meta.embodiment,
            meta.action_mode,
            spec.action_mode.name()
        );
    }
    if meta.proprio_names != spec.proprio_names() || meta.action_names != spec.action_names() {
        bail!(
            "{}: proprio_names or action_names differ from its model's layout (tasks::embodiment)",
            meta.embodiment
        );
    }
    Ok(pretraining(&spec))
}

/// Refuses an episode whose vectors are not laid out as [`bimanual_fr5`] assumes: the names
/// recorded in the file must be exactly those of the layout.
pub fn check_layout(meta: &EpisodeMeta) -> Result<()> {
    if meta.embodiment != EMBODIMENT {
        bail!("embodiment '{}', training knows only '{EMBODIMENT}'", meta.embodiment);
    }
    if meta.action_mode != ActionMode::EndEffector.name() {
        bail!(
            "action_mode '{}', training expects '{}'",
            meta.action_mode,
            ActionMode::EndEffector.name()
        );
    }
    if meta.proprio_names != layout::proprio_spec().element_names {
        bail!("proprio_names differ from the {EMBODIMENT} proprio layout");
    }
    if meta.action_names != layout::action_spec(ActionMode::EndEffector).element_names {
        bail!("action_names differ from the {EMBODIMENT} end-effector action layout");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use policies::standardizer::ActionFrame;

    #[test]
    fn embodiments_are_numbered_main_robot_first() {
        assert_eq!(index(EMBODIMENT).unwrap(), MAIN_NUMBER);
        assert_eq!(ids().len(), 1 + Robot::ALL.len());
        assert!(index("baxter").is_err());
    }

    #[test]
    fn mapping_covers_the_layouts() {
        let e = bimanual_fr5();
        let count = |f: &[Field]| f.iter().map(|f| f.count).sum::<usize>();
        assert_eq!(count(&e.state), layout::PROPRIO_DIM);
        assert_eq!(count(&e.action), ActionMode::EndEffector.dim());
    }

    /// Every pretraining embodiment through one standardizer, on states of its real MuJoCo model
    /// at random joint configurations: the mask marks exactly its own slots (a single arm leaves
    /// arm slot 1 empty), values land in [-1, 1], and the inverse gives the recorded vectors back.
    #[test]
    fn the_standardizer_handles_every_embodiment() -> anyhow::Result<()> {
        use policies::standardizer::{NUM_SLOTS, Standardizer, slot_index};
        use rand::{Rng, SeedableRng};
        use tasks::embodiment::{Robot, RobotSim, robots_dir};

        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut standardizer = Standardizer::default();
        let mut recorded = Vec::new();
        for robot in Robot::ALL {
            let mut sim = RobotSim::new(robot, &robots_dir())?;
            let spec = sim.spec().clone();
            let (mut states, mut actions) = (Vec::new(), Vec::new());
            for _ in 0..64 {
                for a in 0..spec.arms.len() {
                    let q: Vec<f64> = sim
                        .joint_ranges(a)
                        .iter()
                        .map(|[lo, hi]| rng.random_range(*lo..=*hi))
                        .collect();
                    sim.place(a, &q, rng.random_range(0.0..=1.0));
                }
                let p = sim.proprio();
                // The action a recorder would write for this state: the arm's own targets.
                let mut act = Vec::new();
                let mut at = 0;
                for arm in &spec.arms {
                    let n = arm.joints.len();
                    let ee = if arm.tcp_site.is_some() { 9 } else { 0 };
                    match spec.action_mode {
                        ActionMode::Joint => act.extend_from_slice(&p[at..at + n]),
                        ActionMode::EndEffector => {
                            act.extend_from_slice(&p[at + 2 * n + 1..at + 2 * n + 1 + ee])
                        }
                    }
                    act.push(p[at + 2 * n]);
                    at += 2 * n + 1 + ee;
                }
                states.push(p);
                actions.push(act);
            }
            standardizer.fit(
                spec.robot.id(),
                pretraining(&spec),
                ActionFrame::Absolute,
                states.iter().map(Vec::as_slice),
                actions.iter().map(Vec::as_slice),
            )?;
            recorded.push((spec, states, actions));
        }
        let standardizer = Standardizer::from_json(&standardizer.to_json()?)?;
        for (spec, states, actions) in &recorded {
            let id = spec.robot.id();
            let stats = standardizer.get(id)?;
            let mut want = vec![0.0f32; NUM_SLOTS];
            for (a, arm) in spec.arms.iter().enumerate() {
                let n = arm.joints.len();
                let kinds: &[(SlotKind, usize)] = if arm.tcp_site.is_some() {
                    &[
                        (SlotKind::JointPos, n),
                        (SlotKind::JointVel, n),
                        (SlotKind::Gripper, 1),
                        (SlotKind::EePos, 3),
                        (SlotKind::EeRot6d, 6),
                    ]
                } else {
                    &[(SlotKind::JointPos, n), (SlotKind::JointVel, n), (SlotKind::Gripper, 1)]
                };
                for &(kind, count) in kinds {
                    for k in 0..count {
                        want[slot_index(a, kind, k).unwrap()] = 1.0;
                    }
                }
            }
            assert_eq!(stats.state.mask(), want, "{id}: state mask");
            assert_eq!(
                stats.action.mask().iter().sum::<f32>() as usize,
                actions[0].len(),
                "{id}: action mask"
            );
            for (scaler, rows) in [(&stats.state, states), (&stats.action, actions)] {
                for row in rows {
                    let y = scaler.standardize(row)?;
                    assert_eq!(y.len(), NUM_SLOTS);
                    assert!(
                        y.iter().all(|v| (-1.0 - 1e-6..=1.0 + 1e-6).contains(v)),
                        "{id}: in [-1, 1]"
                    );
                    for (x, back) in row.iter().zip(scaler.destandardize(&y)?) {
                        assert!(
                            (x - back).abs() <= 1e-6 * x.abs().max(1.0),
                            "{id}: {x} came back as {back}"
                        );
                    }
                }
            }
        }
        Ok(())
    }
}
