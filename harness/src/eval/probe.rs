//! `tenma probe`: why a policy fails a task, measured against the scripted expert on the same
//! seeds. Both run the same episode (same scene, same prompt draw); the probe compares where
//! each one sends the tool centre points, which an SR table cannot say:
//!
//! - the first predicted chunk against the expert's first n actions (the observation is the
//!   same at reset, so this is the policy's open-loop error on that scene: on training seeds it
//!   is the fit, on new seeds the generalization);
//! - which arm the policy moves most against the one the expert uses;
//! - the policy's closest approach to where the expert's active arm closes its gripper (the
//!   grasp point, for the tasks that grasp);
//! - a scene-blind reference for the first-chunk error: the mean of the other probed seeds'
//!   expert chunks for the same arm. A policy no closer than that knows which arm to move but
//!   is not reading where the object stands;
//! - the task's own measures at the end of each episode (stirring: revolutions swept).
//!
//! With `--handover STAGE` the expert drives until the episode reaches that stage of the task
//! and the policy takes over from there (`HandoverController`): the later phases of a task are
//! then measured from the states the demonstrations pass through, apart from whether the policy
//! gets there, and "first chunk" is the policy's first chunk after the handover.

use std::path::Path;

use anyhow::{Context, Result};
use tasks::arm::Side;
use tasks::layout::{self, ActionMode};
use tasks::task::{Catalog, TaskEnv, TaskName, Variant};

use super::controller::{ExpertController, HandoverController, PolicyController};
use super::recording::Trace;
use super::{Checkpoint, rollout};
use crate::experiment::Experiment;

/// One seed's comparison; distances in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct SeedProbe {
    pub seed: u64,
    pub success: bool,
    pub failed_stage: Option<String>,
    pub expert_arm: Side,
    pub policy_arm: Side,
    /// Mean distance between the first chunk's and the expert's targets of the expert's arm.
    pub first_chunk: f64,
    /// The same at the chunk's last step.
    pub first_chunk_end: f64,
    /// The expert's targets of its arm over the first chunk's steps.
    pub expert_chunk: Vec<[f64; 3]>,
    /// Closest the policy's tool centre point (expert's arm) came to the expert's grasp point.
    pub closest_to_grasp: Option<f64>,
    /// The step the policy took over at, under `--handover`.
    pub handed_at: Option<usize>,
    /// The task's measures at the end of the policy's and of the expert's episode.
    pub measures: Vec<(&'static str, f64)>,
    pub expert_measures: Vec<(&'static str, f64)>,
}

fn index(names: &[String], name: &str) -> usize {
    names.iter().position(|n| n == name).unwrap_or_else(|| panic!("layout has no element '{name}'"))
}

/// Positions of one arm's end-effector target in every action row.
fn target(actions: &[Vec<f32>], side: Side) -> Vec<[f64; 3]> {
    let names = layout::action_spec(ActionMode::EndEffector).element_names;
    let i = index(&names, &format!("{}.ee_pos.x", side.name()));
    actions.iter().map(|a| [a[i] as f64, a[i + 1] as f64, a[i + 2] as f64]).collect()
}

/// Tool-centre-point positions of one arm in every proprio row.
fn tcp(proprio: &[Vec<f32>], side: Side) -> Vec<[f64; 3]> {
    let names = layout::proprio_spec().element_names;
    let i = index(&names, &format!("{}.ee_pos.x", side.name()));
    proprio.iter().map(|p| [p[i] as f64, p[i + 1] as f64, p[i + 2] as f64]).collect()
}

fn gripper(actions: &[Vec<f32>], side: Side) -> Vec<f32> {
    let names = layout::action_spec(ActionMode::EndEffector).element_names;
    let i = index(&names, &format!("{}.gripper", side.name()));
    actions.iter().map(|a| a[i]).collect()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Path length of an arm's tool centre point over an episode.
fn travel(points: &[[f64; 3]]) -> f64 {
    points.windows(2).map(|w| dist(w[0], w[1])).sum()
}

fn busier_arm(proprio: &[Vec<f32>]) -> Side {
    if travel(&tcp(proprio, Side::Left)) >= travel(&tcp(proprio, Side::Right)) {
        Side::Left
    } else {
        Side::Right
    }
}

/// The index of stage `name` of `task`, or an error listing its stages.
pub fn stage_index(task: TaskName, name: &str) -> Result<usize> {
    let stages = task.create().stages();
    stages.iter().position(|s| *s == name).with_context(|| {
        format!("--handover: {} has no stage '{name}' (its stages: {stages:?})", task.name())
    })
}

/// Compares `checkpoint`'s rollouts with the expert's on `seeds` of (task, variant); with
/// `handover` (a stage index) the expert drives each episode until that stage is reached.
pub fn probe(
    exp: &Experiment,
    checkpoint: &Checkpoint,
    task: TaskName,
    variant: Variant,
    seeds: std::ops::Range<u64>,
    handover: Option<usize>,
) -> Result<Vec<SeedProbe>> {
    let mut env = TaskEnv::new(task, variant, exp.config.demos.env(), Catalog::builtin())?;
    let model = checkpoint.load()?;
    let (h, execute) = (checkpoint.config.obs_horizon(), exp.config.eval.execute_steps);
    let mut out = Vec::new();
    for seed in seeds {
        let mut expert = Trace::default();
        rollout(&mut env, &mut ExpertController::default(), seed, Some(&mut expert))
            .with_context(|| format!("expert on seed {seed}"))?;
        let expert_measures = env.task().measures();
        let mut policy = Trace::default();
        let ctl = PolicyController::new(
            model.as_ref(),
            checkpoint.stats(task)?,
            &checkpoint.prompts,
            checkpoint.encoder.as_deref(),
            h,
            execute,
        );
        let (ended, handed_at) = match handover {
            Some(stage) => {
                let mut ctl = HandoverController::new(ctl, stage);
                let ended = rollout(&mut env, &mut ctl, seed, Some(&mut policy));
                (ended, ctl.handed_at)
            }
            None => {
                let mut ctl = ctl;
                (rollout(&mut env, &mut ctl, seed, Some(&mut policy)), None)
            }
        };
        let ended = ended.with_context(|| format!("policy on seed {seed}"))?;
        let (expert_actions, expert_proprio, policy_proprio) =
            (expert.actions(), expert.proprio(), policy.proprio());
        let arm = busier_arm(&expert_proprio);
        let (from, chunk) = policy
            .plans()
            .first()
            .map(|(k, c)| (*k, target(c, arm)))
            .context("the policy planned no chunk")?;
        let expected = target(&expert_actions[from.min(expert_actions.len())..], arm);
        let errors: Vec<f64> = chunk.iter().zip(&expected).map(|(a, b)| dist(*a, *b)).collect();
        let grasp = gripper(&expert_actions, arm)
            .iter()
            .position(|&g| g < 0.5)
            .map(|k| tcp(&expert_proprio, arm)[k]);
        let closest = grasp.map(|g| {
            tcp(&policy_proprio, arm).iter().map(|p| dist(*p, g)).fold(f64::INFINITY, f64::min)
        });
        out.push(SeedProbe {
            seed,
            success: ended.success,
            failed_stage: ended.failure,
            expert_arm: arm,
            policy_arm: busier_arm(&policy_proprio),
            first_chunk: errors.iter().sum::<f64>() / errors.len().max(1) as f64,
            first_chunk_end: errors.last().copied().unwrap_or(f64::NAN),
            expert_chunk: expected[..errors.len()].to_vec(),
            closest_to_grasp: closest,
            handed_at,
            measures: env.task().measures(),
            expert_measures,
        });
    }
    Ok(out)
}

/// Per seed, the mean distance between its expert chunk and the mean of the other seeds'
/// expert chunks with the same arm (None when no other seed uses that arm).
fn scene_blind_errors(rows: &[SeedProbe]) -> Vec<Option<f64>> {
    rows.iter()
        .enumerate()
        .map(|(i, r)| {
            let others: Vec<&SeedProbe> = rows
                .iter()
                .enumerate()
                .filter(|&(j, o)| j != i && o.expert_arm == r.expert_arm)
                .map(|(_, o)| o)
                .collect();
            if others.is_empty() {
                return None;
            }
            let errors: Vec<f64> = r
                .expert_chunk
                .iter()
                .enumerate()
                .map(|(k, p)| {
                    let at_k: Vec<[f64; 3]> =
                        others.iter().filter_map(|o| o.expert_chunk.get(k).copied()).collect();
                    let mean =
                        |d: usize| at_k.iter().map(|q| q[d]).sum::<f64>() / at_k.len() as f64;
                    dist(*p, [mean(0), mean(1), mean(2)])
                })
                .collect();
            Some(errors.iter().sum::<f64>() / errors.len().max(1) as f64)
        })
        .collect()
}

/// `tenma probe`: prints one row per seed and the means.
#[allow(clippy::too_many_arguments)]
pub fn run(
    exp: &Experiment,
    policy: &str,
    checkpoint: &Path,
    over: Option<&serde_json::Value>,
    task: TaskName,
    variant: Variant,
    seeds: std::ops::Range<u64>,
    handover: Option<&str>,
) -> Result<()> {
    let stage = handover.map(|name| stage_index(task, name)).transpose()?;
    let mut ckpt = Checkpoint::open(policy, checkpoint)?;
    if let Some(over) = over {
        ckpt = ckpt.with_override(over)?;
    }
    let rows = probe(exp, &ckpt, task, variant, seeds, stage)?;
    let cm = |m: f64| format!("{:.1}", 100.0 * m);
    let with = over.map_or(String::new(), |o| format!(" with {o}"));
    let from = handover.map_or(String::new(), |s| format!(", the expert driving until '{s}'"));
    println!(
        "{policy} vs expert on {} / {} ({}{with}{from}); distances in cm",
        task.name(),
        variant.name(),
        checkpoint.display()
    );
    let measures: Vec<&str> =
        rows.first().map_or(vec![], |r| r.measures.iter().map(|(name, _)| *name).collect());
    let mut header = vec![
        "seed",
        "success",
        "failed stage",
        "expert arm",
        "policy arm",
        "first chunk",
        "scene-blind chunk",
        "first chunk end",
        "closest to grasp",
    ];
    if handover.is_some() {
        header.push("handed over at step");
    }
    let named: Vec<String> =
        measures.iter().flat_map(|m| [m.to_string(), format!("expert {m}")]).collect();
    header.extend(named.iter().map(String::as_str));
    println!("| {} |", header.join(" | "));
    println!("|{}", "---|".repeat(header.len()));
    let blind = scene_blind_errors(&rows);
    for (r, b) in rows.iter().zip(&blind) {
        let mut cells = vec![
            r.seed.to_string(),
            r.success.to_string(),
            r.failed_stage.as_deref().unwrap_or("-").to_string(),
            r.expert_arm.name().to_string(),
            r.policy_arm.name().to_string(),
            cm(r.first_chunk),
            b.map_or("-".into(), cm),
            cm(r.first_chunk_end),
            r.closest_to_grasp.map_or("-".into(), cm),
        ];
        if handover.is_some() {
            cells.push(r.handed_at.map_or("-".into(), |k| k.to_string()));
        }
        for ((_, v), (_, e)) in r.measures.iter().zip(&r.expert_measures) {
            cells.extend([format!("{v:.2}"), format!("{e:.2}")]);
        }
        println!("| {} |", cells.join(" | "));
    }
    let k = rows.len().max(1) as f64;
    let mean = |f: &dyn Fn(&SeedProbe) -> f64| rows.iter().map(f).sum::<f64>() / k;
    let grasps: Vec<f64> = rows.iter().filter_map(|r| r.closest_to_grasp).collect();
    let blind: Vec<f64> = blind.into_iter().flatten().collect();
    let means: Vec<String> = measures
        .iter()
        .enumerate()
        .map(|(i, m)| {
            format!(
                ", {m} {:.2} (expert {:.2})",
                mean(&|r| r.measures[i].1),
                mean(&|r| r.expert_measures[i].1)
            )
        })
        .collect();
    println!(
        "mean over {} seeds: success {}/{}, same arm as the expert {}/{}, first chunk {} cm (scene-blind: {}), first chunk end {} cm, closest to grasp {}{}",
        rows.len(),
        rows.iter().filter(|r| r.success).count(),
        rows.len(),
        rows.iter().filter(|r| r.expert_arm == r.policy_arm).count(),
        rows.len(),
        cm(mean(&|r| r.first_chunk)),
        if blind.is_empty() {
            "-".into()
        } else {
            format!("{} cm", cm(blind.iter().sum::<f64>() / blind.len() as f64))
        },
        cm(mean(&|r| r.first_chunk_end)),
        if grasps.is_empty() {
            "-".into()
        } else {
            format!("{} cm", cm(grasps.iter().sum::<f64>() / grasps.len() as f64))
        },
        means.concat()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tasks::arm::DOF;

    #[test]
    fn reads_each_arms_targets_tool_centre_points_and_grippers_by_name() {
        let row: Vec<f32> = (0..ActionMode::EndEffector.dim()).map(|i| i as f32).collect();
        // Per arm: position (3), 6-D rotation, gripper.
        assert_eq!(target(std::slice::from_ref(&row), Side::Left), vec![[0.0, 1.0, 2.0]]);
        assert_eq!(target(std::slice::from_ref(&row), Side::Right), vec![[10.0, 11.0, 12.0]]);
        assert_eq!(gripper(std::slice::from_ref(&row), Side::Right), vec![19.0]);
        let proprio: Vec<f32> = (0..layout::PROPRIO_DIM).map(|i| i as f32).collect();
        let i = (2 * DOF + 1) as f64;
        assert_eq!(tcp(std::slice::from_ref(&proprio), Side::Left), vec![[i, i + 1.0, i + 2.0]]);
    }

    #[test]
    fn the_scene_blind_chunk_is_the_other_seeds_mean_for_the_same_arm() {
        let row = |arm, chunk: Vec<[f64; 3]>| SeedProbe {
            seed: 0,
            success: false,
            failed_stage: None,
            expert_arm: arm,
            policy_arm: arm,
            first_chunk: 0.0,
            first_chunk_end: 0.0,
            expert_chunk: chunk,
            closest_to_grasp: None,
            handed_at: None,
            measures: vec![],
            expert_measures: vec![],
        };
        let rows = [
            row(Side::Left, vec![[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
            row(Side::Left, vec![[0.0, 0.2, 0.0], [0.0, 0.4, 0.0]]),
            row(Side::Left, vec![[0.0, 0.4, 0.0], [0.0, 0.8, 0.0]]),
            row(Side::Right, vec![[5.0, 5.0, 5.0], [5.0, 5.0, 5.0]]),
        ];
        let blind = scene_blind_errors(&rows);
        // Seed 0 against the mean of seeds 1 and 2: 0.3 then 0.6 away; seed 1 is its others'
        // mean; the lone right arm has none to compare with.
        assert!((blind[0].unwrap() - 0.45).abs() < 1e-9, "{blind:?}");
        assert!(blind[1].unwrap().abs() < 1e-9, "{blind:?}");
        assert!((blind[2].unwrap() - 0.45).abs() < 1e-9, "{blind:?}");
        assert_eq!(blind[3], None);
    }

    #[test]
    fn the_busier_arm_is_the_one_whose_tool_centre_point_travels_farther() {
        let names = layout::proprio_spec().element_names;
        let (l, r) = (index(&names, "left.ee_pos.x"), index(&names, "right.ee_pos.x"));
        let rows: Vec<Vec<f32>> = (0..5)
            .map(|k| {
                let mut p = vec![0f32; layout::PROPRIO_DIM];
                p[l] = 0.01 * k as f32;
                p[r + 1] = -0.05 * k as f32;
                p
            })
            .collect();
        assert_eq!(busier_arm(&rows), Side::Right);
        assert!((travel(&tcp(&rows, Side::Right)) - 0.2).abs() < 1e-6);
    }
}
