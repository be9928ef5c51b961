//! `tenma expert-check`: success rate of the scripted experts per (task, variant).
//!
//! A task whose expert fails often is broken, not hard, so this is the first thing to run
//! after touching a task.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use indicatif::{ParallelProgressIterator, ProgressBar, ProgressStyle};
use rayon::prelude::*;
use tasks::EnvConfig;
use tasks::task::{Catalog, Outcome, TaskEnv, TaskName, Variant};

pub struct CellResult {
    pub task: TaskName,
    pub variant: Variant,
    pub outcomes: Vec<(u64, Outcome)>,
}

impl CellResult {
    pub fn successes(&self) -> usize {
        self.outcomes.iter().filter(|(_, o)| o.success).count()
    }

    /// The most common failed stage and how often it was the reason.
    pub fn top_failure(&self) -> Option<(&'static str, usize)> {
        let mut counts = BTreeMap::new();
        for (_, o) in &self.outcomes {
            if let Some(stage) = o.failed_stage {
                *counts.entry(stage).or_insert(0) += 1;
            }
        }
        counts.into_iter().max_by_key(|&(_, n)| n)
    }
}

/// Runs the expert blind (no cameras: success is judged from simulator state alone).
pub fn run_cell(
    task: TaskName,
    variant: Variant,
    seeds: &[u64],
    bar: &ProgressBar,
) -> Result<CellResult> {
    let catalog = Catalog::builtin();
    let cfg = EnvConfig { cameras: vec![], ..EnvConfig::default() };
    let outcomes = seeds
        .par_iter()
        .progress_with(bar.clone())
        .map_init(
            || TaskEnv::new(task, variant, cfg.clone(), catalog.clone()),
            |env, &seed| -> Result<(u64, Outcome)> {
                let env =
                    env.as_mut().map_err(|e| anyhow::anyhow!("building {}: {e}", task.name()))?;
                let outcome = env
                    .run_expert(seed, |_, _| {})
                    .with_context(|| format!("{} / {} seed {seed}", task.name(), variant.name()))?;
                Ok((seed, outcome))
            },
        )
        .collect::<Result<Vec<_>>>()?;
    Ok(CellResult { task, variant, outcomes })
}

pub fn run(
    tasks: &[TaskName],
    variants: &[Variant],
    episodes: u64,
    seed_start: u64,
    csv: Option<&Path>,
) -> Result<()> {
    let seeds: Vec<u64> = (seed_start..seed_start + episodes).collect();
    let style =
        ProgressStyle::with_template("{prefix:>28} [{bar:30}] {pos}/{len} {elapsed}").unwrap();
    let mut cells = Vec::new();
    for &task in tasks {
        for &variant in variants {
            let bar = ProgressBar::new(episodes).with_style(style.clone()).with_prefix(format!(
                "{}/{}",
                task.name(),
                variant.name()
            ));
            cells.push(run_cell(task, variant, &seeds, &bar)?);
            bar.finish();
        }
    }
    println!("expert check: seeds {seed_start}..{}", seed_start + episodes);
    println!("| task | variant | success | rate | mean steps | most common failed stage |");
    println!("|---|---|---|---|---|---|");
    for c in &cells {
        let n = c.outcomes.len();
        let mean_steps =
            c.outcomes.iter().map(|(_, o)| o.steps).sum::<usize>() as f64 / n.max(1) as f64;
        let failure = c.top_failure().map_or("-".to_string(), |(s, k)| format!("{s} ({k})"));
        println!(
            "| {} | {} | {}/{n} | {:.1}% | {mean_steps:.1} | {failure} |",
            c.task.name(),
            c.variant.name(),
            c.successes(),
            100.0 * c.successes() as f64 / n.max(1) as f64
        );
    }
    if let Some(path) = csv {
        let mut text = String::from("task,variant,seed,success,steps,failed_stage\n");
        for c in &cells {
            for (seed, o) in &c.outcomes {
                text += &format!(
                    "{},{},{seed},{},{},{}\n",
                    c.task.name(),
                    c.variant.name(),
                    o.success,
                    o.steps,
                    o.failed_stage.unwrap_or("")
                );
            }
        }
        crate::fsutil::write_atomic(path, text.as_bytes())?;
    }
    Ok(())
}

/// `--pretraining`: every pretraining task's expert on every embodiment, one progress bar each;
/// prints successes and the final distance success is judged on (`tasks::pretraining::Outcome`).
pub fn run_pretraining(episodes: u64, seed_start: u64) -> Result<()> {
    use tasks::embodiment::Robot;
    use tasks::pretraining::PretrainingTask;
    let seeds: Vec<u64> = (seed_start..seed_start + episodes).collect();
    let style =
        ProgressStyle::with_template("{prefix:>28} [{bar:30}] {pos}/{len} {elapsed}").unwrap();
    println!("pretraining expert check: seeds {seed_start}..{}", seed_start + episodes);
    println!("| embodiment | task | success | rate | median / worst final distance (mm) |");
    println!("|---|---|---|---|---|");
    for robot in Robot::ALL {
        for task in PretrainingTask::ALL {
            let name = task.name();
            let bar = ProgressBar::new(episodes)
                .with_style(style.clone())
                .with_prefix(format!("{}/{name}", robot.id()));
            let mut outcomes = seeds
                .par_iter()
                .progress_with(bar.clone())
                .map_init(
                    || task.create(robot),
                    |episode, &seed| -> Result<_> {
                        let episode = episode.as_mut().map_err(|e| {
                            anyhow::anyhow!("building {name} for {}: {e}", robot.id())
                        })?;
                        episode
                            .run_expert(seed)
                            .with_context(|| format!("{} / {name} seed {seed}", robot.id()))
                    },
                )
                .collect::<Result<Vec<_>>>()?;
            bar.finish();
            outcomes.sort_by(|a, b| a.distance.total_cmp(&b.distance));
            let n = outcomes.len();
            let ok = outcomes.iter().filter(|o| o.success).count();
            println!(
                "| {} | {name} | {ok}/{n} | {:.1}% | {:.1} / {:.1} |",
                robot.id(),
                100.0 * ok as f64 / n.max(1) as f64,
                1e3 * outcomes[n / 2].distance,
                1e3 * outcomes[n - 1].distance
            );
        }
    }
    Ok(())
}
