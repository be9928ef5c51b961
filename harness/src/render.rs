//! `tenma render`: pictures of scenes and tasks, for people to look at.

use std::path::Path;

use anyhow::{Context, Result};
use tasks::embodiment::Robot;
use tasks::pretraining::PretrainingTask;
use tasks::task::{Catalog, TaskEnv, TaskName, Variant};
use tasks::{Env, EnvConfig, Image};

fn save(sheet: &Image, out: &Path) -> Result<()> {
    sheet.save_png(out).with_context(|| format!("writing {}", out.display()))?;
    tracing::info!("wrote {} ({}x{})", out.display(), sheet.width, sheet.height);
    Ok(())
}

/// The four camera views of the bare bimanual robot, side by side.
pub fn scene(seed: u64, size: usize, out: &Path) -> Result<()> {
    let mut env =
        Env::new(EnvConfig::with_image_size(size)).context("building the bimanual scene")?;
    let ts = env.reset(seed)?;
    save(&Image::grid(&[ts.observation.images]), out)
}

/// A contact sheet of the pretraining embodiments: one row per robot, its observation cameras
/// left to right at reset of reach (home, gripper open, the marker of `seed` placed), then after
/// each task's expert episode (reach, push, pick, place), whether or not the corpus holds it.
pub fn embodiments(seed: u64, size: usize, out: &Path) -> Result<()> {
    let mut rows = Vec::new();
    for robot in Robot::ALL {
        let mut row = Vec::new();
        for task in PretrainingTask::ALL {
            let mut episode = task
                .create(robot)
                .with_context(|| format!("composing {} (run `just setup`)", robot.id()))?;
            let mut rig = episode.sim().camera_rig(size, size)?;
            if task == PretrainingTask::Reach {
                episode.reset(seed)?;
                row.extend(rig.render(episode.sim_mut().data_mut())?);
            }
            let outcome = episode.run_expert(seed)?;
            row.extend(rig.render(episode.sim_mut().data_mut())?);
            let verdict = if outcome.success { "succeeded" } else { "failed" };
            tracing::info!(
                "{}: {} seed {seed} {verdict} ({:.1} mm from the marker)",
                robot.id(),
                task.name(),
                outcome.distance * 1e3
            );
        }
        rows.push(row);
    }
    save(&Image::grid(&rows), out)
}

/// A contact sheet of a task episode: one row per moment (reset, then three moments of the
/// expert's episode), one column per camera.
pub fn task(task: TaskName, variant: Variant, seed: u64, size: usize, out: &Path) -> Result<()> {
    let mut env =
        TaskEnv::new(task, variant, EnvConfig::with_image_size(size), Catalog::builtin())?;
    let mut frames: Vec<Vec<Image>> = Vec::new();
    let outcome = env.run_expert(seed, |ts, _| frames.push(ts.observation.images.clone()))?;
    let last = env.env_mut().render()?;
    let n = frames.len();
    let rows = vec![frames[0].clone(), frames[n / 3].clone(), frames[2 * n / 3].clone(), last];
    tracing::info!(
        "{} / {} seed {seed}: expert {} after {} steps ({:?})",
        task.name(),
        variant.name(),
        if outcome.success { "succeeded" } else { "failed" },
        outcome.steps,
        outcome.failed_stage
    );
    save(&Image::grid(&rows), out)
}
