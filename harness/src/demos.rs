//! `tenma demos`: scripted-expert demonstrations recorded as one MCAP file per episode.
//!
//! Only successful episodes are kept (a failed demonstration would teach failure); failures are
//! counted and reported. Re-running skips episodes whose file already exists, so an interrupted
//! run resumes where it stopped.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use tasks::embodiment::Robot;
use tasks::layout;
use tasks::pretraining::PretrainingTask;
use tasks::task::{Catalog, TaskEnv, TaskName, Variant};
use tasks::{EnvConfig, EpisodeMeta, EpisodeRecord, Frame};

use crate::episodes;
use crate::train::embodiment::EMBODIMENT;
use crate::workers::{self, Episodes, Recorder, WorkerSpec};

pub fn episode_path(dir: &Path, task: TaskName, variant: Variant, seed: u64) -> PathBuf {
    dir.join(format!("{}_{}_{seed:06}.mcap", task.name(), variant.name()))
}

/// Runs the expert on one seed and returns the recorded episode (successful or not).
pub fn record(env: &mut TaskEnv, seed: u64) -> Result<EpisodeRecord> {
    let mut frames = Vec::new();
    let outcome = env.run_expert(seed, |ts, action| {
        frames.push(Frame {
            time: ts.info.time,
            images: ts.observation.images.clone(),
            proprio: ts.observation.proprio.clone(),
            action: action.to_vec(),
        });
    })?;
    let cfg = env.env().config();
    let meta = EpisodeMeta {
        task: env.task().name().name().to_string(),
        variant: env.variant().name().to_string(),
        seed,
        embodiment: EMBODIMENT.to_string(),
        prompt: outcome.prompt.to_string(),
        control_hz: cfg.control_hz,
        action_mode: cfg.action_mode.name().to_string(),
        cameras: cfg.cameras.clone(),
        proprio_names: layout::proprio_spec().element_names,
        action_names: layout::action_spec(cfg.action_mode).element_names,
        success: outcome.success,
    };
    Ok(EpisodeRecord { meta, frames })
}

#[derive(Debug, Default)]
pub struct DemoSummary {
    pub written: usize,
    pub skipped_existing: usize,
    pub failed: usize,
}

/// The outcome of one seed: written, or the expert failed and nothing was kept.
fn record_seed(env: &mut TaskEnv, seed: u64, out: &Path) -> Result<bool> {
    let (task, variant) = (env.task().name(), env.variant());
    let episode = record(env, seed)
        .with_context(|| format!("{} / {} seed {seed}", task.name(), variant.name()))?;
    if episode.meta.success {
        episodes::write_episode(&episode_path(out, task, variant, seed), &episode)?;
    }
    Ok(episode.meta.success)
}

/// Records `episodes` seeds from `seed_start`; seeds whose file exists are skipped.
pub fn run(
    task: TaskName,
    variant: Variant,
    episodes: u64,
    seed_start: u64,
    cfg: &EnvConfig,
    out: &Path,
    recorder: &Recorder,
) -> Result<DemoSummary> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let seeds: Vec<u64> = (seed_start..seed_start + episodes)
        .filter(|&s| !episode_path(out, task, variant, s).exists())
        .collect();
    let bar = ProgressBar::new(episodes).with_style(
        ProgressStyle::with_template("{prefix:>28} [{bar:30}] {pos}/{len} {elapsed} eta {eta}")
            .unwrap(),
    );
    bar.set_prefix(format!("demos {}/{}", task.name(), variant.name()));
    bar.set_position(episodes - seeds.len() as u64);
    let what = Episodes::Main {
        task: task.name().into(),
        variant: variant.name().into(),
        env: Box::new(cfg.clone()),
    };
    let (written, failed) = workers::record(recorder, &what, &seeds, out, &bar, |tally| {
        let catalog = Catalog::builtin();
        seeds
            .par_iter()
            .map_init(
                || TaskEnv::new(task, variant, cfg.clone(), catalog.clone()),
                |env, &seed| -> Result<()> {
                    let env = env
                        .as_mut()
                        .map_err(|e| anyhow::anyhow!("building {}: {e}", task.name()))?;
                    tally(record_seed(env, seed, out)?);
                    Ok(())
                },
            )
            .collect()
    })?;
    bar.finish();
    let summary =
        DemoSummary { written, skipped_existing: episodes as usize - seeds.len(), failed };
    println!(
        "demos {}/{}: {} written, {} already present, {} expert failures not kept, in {}",
        task.name(),
        variant.name(),
        summary.written,
        summary.skipped_existing,
        summary.failed,
        out.display()
    );
    Ok(summary)
}

/// The body of a demo worker process: records its seeds one after another.
pub fn work(spec: &WorkerSpec) -> Result<()> {
    let mut record: Box<dyn FnMut(u64) -> Result<bool>> = match &spec.episodes {
        Episodes::Main { task, variant, env } => {
            let task = TaskName::parse(task).with_context(|| format!("unknown task '{task}'"))?;
            let variant =
                Variant::parse(variant).with_context(|| format!("unknown variant '{variant}'"))?;
            let mut env = TaskEnv::new(task, variant, (**env).clone(), Catalog::builtin())
                .with_context(|| format!("building {}", task.name()))?;
            Box::new(move |seed| record_seed(&mut env, seed, &spec.out))
        }
        Episodes::Corpus { robot, task, image_size } => {
            let robot =
                Robot::parse(robot).with_context(|| format!("unknown embodiment '{robot}'"))?;
            let task = PretrainingTask::parse(task)
                .with_context(|| format!("unknown pretraining task '{task}'"))?;
            Box::new(crate::pretraining::recorder_of(robot, task, *image_size, &spec.out)?)
        }
    };
    let mut stdout = std::io::stdout().lock();
    for &seed in &spec.seeds {
        let kept = record(seed)?;
        writeln!(stdout, "{} {seed}", if kept { "kept" } else { "failed" })?;
        stdout.flush()?;
    }
    Ok(())
}

/// Prints an episode's metadata and a summary of its frames.
pub fn inspect(path: &Path) -> Result<()> {
    let episode = episodes::read_episode(path)?;
    let m = &episode.meta;
    println!("{}", path.display());
    println!(
        "  task {} / {} seed {}, embodiment {}, success {}",
        m.task, m.variant, m.seed, m.embodiment, m.success
    );
    println!("  prompt: \"{}\"", m.prompt);
    println!(
        "  {} frames at {} Hz, {} action mode ({} values), {} proprio values",
        episode.frames.len(),
        m.control_hz,
        m.action_mode,
        m.action_names.len(),
        m.proprio_names.len()
    );
    if let (Some(first), Some(last)) = (episode.frames.first(), episode.frames.last()) {
        let sizes: Vec<String> = first
            .images
            .iter()
            .zip(&m.cameras)
            .map(|(i, c)| format!("{c} {}x{}", i.width, i.height))
            .collect();
        println!("  cameras: {}", sizes.join(", "));
        println!("  time {:.2} s .. {:.2} s", first.time, last.time);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demos_are_written_read_back_and_resumed() {
        let dir = std::env::temp_dir().join(format!("tenma-demos-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cfg = EnvConfig::with_image_size(32);
        let summary =
            run(TaskName::PickCup, Variant::InDistribution, 2, 0, &cfg, &dir, &Recorder::InProcess)
                .unwrap();
        assert_eq!(summary.written + summary.failed, 2);
        assert_eq!(summary.written, 2, "the pick_cup expert should succeed on seeds 0 and 1");
        let path = episode_path(&dir, TaskName::PickCup, Variant::InDistribution, 0);
        let episode = episodes::read_episode(&path).unwrap();
        assert!(episode.meta.success);
        assert_eq!(episode.meta.cameras, tasks::CAMERAS.to_vec());
        assert!(episode.frames.len() > 20, "{} frames", episode.frames.len());
        for frame in &episode.frames {
            assert_eq!(frame.images.len(), 4);
            assert_eq!((frame.images[0].width, frame.images[0].height), (32, 32));
            assert_eq!(frame.proprio.len(), layout::PROPRIO_DIM);
            assert_eq!(frame.action.len(), 20);
        }
        // The same seed re-recorded gives the same episode: identical arrays, and times equal up
        // to MCAP's nanosecond timestamps.
        let mut env = TaskEnv::new(
            TaskName::PickCup,
            Variant::InDistribution,
            cfg.clone(),
            Catalog::builtin(),
        )
        .unwrap();
        let again = record(&mut env, 0).unwrap().frames;
        assert_eq!(again.len(), episode.frames.len());
        for (a, b) in again.iter().zip(&episode.frames) {
            assert!(a.images == b.images && a.proprio == b.proprio && a.action == b.action);
            assert!((a.time - b.time).abs() < 1e-9);
        }
        // A second run finds both files and records nothing.
        let again =
            run(TaskName::PickCup, Variant::InDistribution, 2, 0, &cfg, &dir, &Recorder::InProcess)
                .unwrap();
        assert_eq!((again.written, again.skipped_existing), (0, 2));
        // An independent reader agrees on the counts.
        let status = std::process::Command::new("python3")
            .args([concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/check_mcap.py")])
            .arg(&path)
            .args([
                "--expect-frames",
                &episode.frames.len().to_string(),
                "--cameras",
                &tasks::CAMERAS.join(","),
            ])
            .status()
            .unwrap();
        assert!(status.success(), "scripts/check_mcap.py rejected {}", path.display());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
