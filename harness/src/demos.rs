//! `tenma demos`: scripted-expert demonstrations recorded as one MCAP file per episode.
//!
//! Only successful episodes are kept (a failed demonstration would teach failure); failures are
//! counted and reported. Re-running skips episodes whose file already exists, so an interrupted
//! run resumes where it stopped.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tasks::embodiment::Robot;
use tasks::layout;
use tasks::pretraining::PretrainingTask;
use tasks::task::{Catalog, TaskEnv, TaskName, Variant};
use tasks::{EnvConfig, EpisodeMeta, EpisodeRecord, Frame};

use crate::dataset;

/// The id under which the standardizer keeps this robot's statistics.
pub const EMBODIMENT: &str = "bimanual_fr5";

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

/// Where the episodes are recorded.
pub enum Recorder {
    /// On rayon's threads in this process: their renderers draw one at a time (`tasks::camera`).
    InProcess,
    /// In one child process of the `tenma` binary `exe` per worker, each with its own GL state,
    /// so drawing (most of a demo step) runs on every core at once.
    Processes { exe: PathBuf, workers: usize },
}

impl Recorder {
    /// Child processes of this binary, one per rayon thread; with one thread, this process.
    pub fn processes() -> Result<Self> {
        let workers = rayon::current_num_threads();
        if workers == 1 {
            return Ok(Recorder::InProcess);
        }
        let exe =
            std::env::current_exe().context("locating the tenma binary to run demo workers")?;
        Ok(Recorder::Processes { exe, workers })
    }
}

/// What one demo worker process records: `tenma record-demos --spec JSON`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct WorkerSpec {
    pub episodes: Episodes,
    pub seeds: Vec<u64>,
    pub out: PathBuf,
}

/// Which episodes a demo worker records.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Episodes {
    /// A main task on the bimanual robot.
    Main { task: String, variant: String, env: Box<EnvConfig> },
    /// A pretraining task on another embodiment, cameras of `image_size` px (`crate::pretraining`).
    Corpus { robot: String, task: String, image_size: usize },
}

impl Episodes {
    fn describe(&self) -> String {
        match self {
            Episodes::Main { task, variant, .. } => format!("{task} / {variant}"),
            Episodes::Corpus { robot, task, .. } => format!("{task} on {robot}"),
        }
    }
}

/// Deals `seeds` out to `workers` in turn, leaving out workers with none.
pub fn share_seeds(seeds: &[u64], workers: usize) -> Vec<Vec<u64>> {
    let shares =
        (0..workers).map(|w| seeds.iter().copied().skip(w).step_by(workers).collect::<Vec<_>>());
    shares.filter(|s| !s.is_empty()).collect()
}

/// The outcome of one seed: written, or the expert failed and nothing was kept.
fn record_seed(env: &mut TaskEnv, seed: u64, out: &Path) -> Result<bool> {
    let (task, variant) = (env.task().name(), env.variant());
    let episode = record(env, seed)
        .with_context(|| format!("{} / {} seed {seed}", task.name(), variant.name()))?;
    if episode.meta.success {
        dataset::write_episode(&episode_path(out, task, variant, seed), &episode)?;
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
    let (written, failed) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let tally = |kept: bool| {
        if kept { &written } else { &failed }.fetch_add(1, Ordering::Relaxed);
        bar.inc(1);
    };
    match recorder {
        Recorder::InProcess => {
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
                .collect::<Result<()>>()?;
        }
        Recorder::Processes { exe, workers } => {
            let what = Episodes::Main {
                task: task.name().into(),
                variant: variant.name().into(),
                env: Box::new(cfg.clone()),
            };
            let specs = share_seeds(&seeds, *workers).into_iter().map(|seeds| WorkerSpec {
                episodes: what.clone(),
                seeds,
                out: out.to_path_buf(),
            });
            run_workers(exe, specs.collect(), &tally)?;
        }
    }
    bar.finish();
    let summary = DemoSummary {
        written: written.into_inner(),
        skipped_existing: episodes as usize - seeds.len(),
        failed: failed.into_inner(),
    };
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

/// Runs one `record-demos` child per spec; each prints `kept SEED` or `failed SEED` per episode,
/// which `tally` counts. The first child to fail stops the others (finished files stay).
pub fn run_workers(
    exe: &Path,
    specs: Vec<WorkerSpec>,
    tally: &(dyn Fn(bool) + Sync),
) -> Result<()> {
    let mut children = Vec::new();
    for spec in &specs {
        let child = Command::new(exe)
            .arg("record-demos")
            .arg("--spec")
            .arg(serde_json::to_string(spec)?)
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting the demo worker {}", exe.display()))?;
        children.push(child);
    }
    let outputs: Vec<_> =
        children.iter_mut().map(|c| c.stdout.take().expect("piped above")).collect();
    std::thread::scope(|scope| -> Result<()> {
        for stdout in outputs {
            scope.spawn(move || {
                for line in BufReader::new(stdout).lines().map_while(std::io::Result::ok) {
                    match line.split_once(' ') {
                        Some(("kept", _)) => tally(true),
                        Some(("failed", _)) => tally(false),
                        _ => {}
                    }
                }
            });
        }
        let mut running: Vec<_> = children.iter_mut().zip(&specs).collect();
        while !running.is_empty() {
            let mut still = Vec::new();
            for (child, spec) in running {
                match child.try_wait()? {
                    None => still.push((child, spec)),
                    Some(status) if status.success() => {}
                    Some(status) => {
                        for (other, _) in &mut still {
                            let _ = other.kill();
                        }
                        bail!("the demo worker for {} seeds from {} ({}) exited with {status}; its error is above", spec.seeds.len(), spec.seeds[0], spec.episodes.describe());
                    }
                }
            }
            running = still;
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(())
    })
    .inspect_err(|_| {
        for child in &mut children {
            let _ = child.kill();
        }
    })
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
    let episode = dataset::read_episode(path)?;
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
        let episode = dataset::read_episode(&path).unwrap();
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

    /// The parent's side of the worker protocol, with shell scripts standing in for `tenma
    /// record-demos` (the real workers run in `tests/eval_all.rs` and `just test`'s smoke run).
    #[test]
    fn workers_are_counted_by_their_lines_and_a_failing_one_fails_the_stage() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("tenma-workers-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let script = |name: &str, body: &str| {
            let path = dir.join(name);
            std::fs::write(&path, format!("#!/bin/sh\n{body}\n")).unwrap();
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
            path
        };
        let main = Episodes::Main {
            task: "pick_cup".into(),
            variant: "in_distribution".into(),
            env: Box::default(),
        };
        let spec = |seeds: Vec<u64>| WorkerSpec { episodes: main.clone(), seeds, out: dir.clone() };
        let counts = std::sync::Mutex::new((0, 0));
        let tally = |kept: bool| {
            let mut c = counts.lock().unwrap();
            if kept { c.0 += 1 } else { c.1 += 1 }
        };

        let fine = script("fine.sh", "echo kept 1; echo failed 2; echo kept 3");
        run_workers(&fine, vec![spec(vec![1, 2, 3]), spec(vec![4])], &tally).unwrap();
        assert_eq!(*counts.lock().unwrap(), (4, 2), "two workers, each two kept and one failed");

        let broken = script("broken.sh", "echo kept 9; exit 3");
        let err = run_workers(&broken, vec![spec(vec![9])], &tally).unwrap_err().to_string();
        assert!(err.contains("exited with") && err.contains("seeds from 9"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
