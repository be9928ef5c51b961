//! `tenma pretraining-demos`: the simulated cross-embodiment corpus, scripted-expert episodes of
//! every pretraining task (`tasks::pretraining`) on every embodiment, one MCAP file per episode
//! (`<task>_<embodiment>_<seed>.mcap`) in the main demonstrations' format.
//!
//! As with `tenma demos`, only successful episodes are kept, a re-run skips the files that
//! exist, and the seeds of each (embodiment, task) are shared out to one worker process per core
//! (`workers::Recorder`). Each embodiment's recorded vectors must add up to its standardizer
//! layout (`train::embodiment::pretraining`), checked before anything is written.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use policies::standardizer::Field;
use tasks::EpisodeMeta;
use tasks::embodiment::Robot;
use tasks::pretraining::PretrainingTask;

use crate::episodes;
use crate::train::embodiment::pretraining;
use crate::workers::{self, Episodes, Recorder};

pub fn episode_path(dir: &Path, task: PretrainingTask, robot: Robot, seed: u64) -> PathBuf {
    dir.join(format!("{}_{}_{seed:06}.mcap", task.name(), robot.id()))
}

/// What recording one task on one embodiment did.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct CorpusSummary {
    pub written: usize,
    pub failed: usize,
    pub skipped_existing: usize,
}

/// Records `episodes` episodes from `seed_start` of every pretraining task on every embodiment,
/// cameras of `size` px, into `out`, where `recorder` says; one summary per (embodiment, task).
pub fn run(
    episodes: u64,
    seed_start: u64,
    size: usize,
    out: &Path,
    recorder: &Recorder,
) -> Result<Vec<(Robot, PretrainingTask, CorpusSummary)>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let style =
        ProgressStyle::with_template("{prefix:>28} [{bar:30}] {pos}/{len} {elapsed}").unwrap();
    let mut summaries = Vec::new();
    for (robot, task) in tasks::pretraining::corpus() {
        let name = task.name();
        let seeds: Vec<u64> = (seed_start..seed_start + episodes)
            .filter(|&s| !episode_path(out, task, robot, s).exists())
            .collect();
        let bar = ProgressBar::new(episodes)
            .with_style(style.clone())
            .with_prefix(format!("{}/{name}", robot.id()));
        bar.set_position(episodes - seeds.len() as u64);
        let what =
            Episodes::Corpus { robot: robot.id().into(), task: name.into(), image_size: size };
        let (written, failed) = workers::record(recorder, &what, &seeds, out, &bar, |tally| {
            let mut record = recorder_of(robot, task, size, out)?;
            for &seed in &seeds {
                tally(record(seed)?);
            }
            Ok(())
        })?;
        bar.finish();
        let summary =
            CorpusSummary { written, failed, skipped_existing: episodes as usize - seeds.len() };
        println!(
            "{}: {name} {} written, {} failed (not kept), {} already there",
            robot.id(),
            summary.written,
            summary.failed,
            summary.skipped_existing
        );
        summaries.push((robot, task, summary));
    }
    Ok(summaries)
}

/// Records one seed of `task` on `robot` into `out` per call, saying whether the expert
/// succeeded (only then is the episode kept): the body of a corpus worker (`demos::work`).
pub fn recorder_of(
    robot: Robot,
    task: PretrainingTask,
    size: usize,
    out: &Path,
) -> Result<impl FnMut(u64) -> Result<bool>> {
    let name = task.name();
    let mut episode = task
        .create(robot)
        .with_context(|| format!("building {name} for {} (run `just setup`)", robot.id()))?;
    let mut rig = episode.sim().camera_rig(size, size)?;
    let out = out.to_path_buf();
    Ok(move |seed| {
        let record = episode
            .record(seed, &mut rig)
            .with_context(|| format!("{} / {name} seed {seed}", robot.id()))?;
        check_layout(
            robot,
            &record.meta,
            record.frames.first().map_or((0, 0), |f| (f.proprio.len(), f.action.len())),
        )?;
        if record.meta.success {
            episodes::write_episode(&episode_path(&out, task, robot, seed), &record)?;
        }
        Ok(record.meta.success)
    })
}

/// Refuses an episode whose vectors are not the sizes its embodiment's standardizer layout maps.
fn check_layout(robot: Robot, meta: &EpisodeMeta, (proprio, action): (usize, usize)) -> Result<()> {
    let layout = pretraining(&robot.spec());
    let count = |fields: &[Field]| fields.iter().map(|f| f.count).sum::<usize>();
    for (what, names, values, mapped) in [
        ("proprio", &meta.proprio_names, proprio, count(&layout.state)),
        ("action", &meta.action_names, action, count(&layout.action)),
    ] {
        if names.len() != values || values != mapped {
            bail!(
                "{}: {what} has {values} values and {} names, its standardizer layout maps {mapped}",
                meta.embodiment,
                names.len()
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One episode of every task per embodiment: written, read back identical to a re-recording
    /// by a fresh task (no state carried over), laid out as the standardizer maps it, and skipped
    /// by a second run.
    #[test]
    fn the_corpus_is_recorded_read_back_and_resumed() -> Result<()> {
        let dir = std::env::temp_dir().join(format!("tenma-corpus-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let summaries = run(1, 0, 24, &dir, &Recorder::InProcess)?;
        assert_eq!(summaries.len(), tasks::pretraining::corpus().count());
        for (robot, task, summary) in &summaries {
            assert_eq!(
                summary,
                &CorpusSummary { written: 1, failed: 0, skipped_existing: 0 },
                "{} {}",
                robot.id(),
                task.name()
            );
            let episode = episodes::read_episode(&episode_path(&dir, *task, *robot, 0))?;
            let spec = robot.spec();
            assert_eq!(
                (episode.meta.embodiment.as_str(), episode.meta.task.as_str()),
                (robot.id(), task.name())
            );
            assert_eq!(episode.meta.cameras, spec.cameras);
            assert_eq!(episode.frames.len(), task.steps());
            let mut fresh = task.create(*robot)?;
            let mut rig = fresh.sim().camera_rig(24, 24)?;
            let again = fresh.record(0, &mut rig)?;
            assert_eq!(again.meta, episode.meta);
            for (a, b) in again.frames.iter().zip(&episode.frames) {
                assert!(
                    a.images == b.images && a.proprio == b.proprio && a.action == b.action,
                    "{} {}: frames differ",
                    robot.id(),
                    task.name()
                );
                assert_eq!(b.images.len(), spec.cameras.len());
            }
            // The last action commands where the tool ended up: the expert holds still there,
            // with the gripper open where it has let go (reach, place) and closed where it
            // pushes or holds (push, pick).
            let (last, proprio) =
                (&episode.frames.last().unwrap().action, &episode.frames.last().unwrap().proprio);
            let opening = if matches!(task, PretrainingTask::Reach | PretrainingTask::Place) {
                1.0
            } else {
                0.0
            };
            assert_eq!(
                last[spec.action_names().iter().position(|n| n == "arm0.gripper").unwrap()],
                opening
            );
            if spec.action_mode == tasks::ActionMode::EndEffector {
                let n = spec.arms[0].joints.len();
                for k in 0..3 {
                    assert!(
                        (last[k] - proprio[2 * n + 1 + k]).abs() < 5e-3,
                        "{}: commanded and reached tool positions",
                        robot.id()
                    );
                }
            }
        }
        let again = run(1, 0, 24, &dir, &Recorder::InProcess)?;
        assert!(again.iter().all(|(_, _, s)| s == &CorpusSummary { written: 0, failed: 0, skipped_existing: 1 }));
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }
}
