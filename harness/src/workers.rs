//! Demo worker processes: the episodes of `tenma demos` and `tenma pretraining-demos` recorded by
//! child processes of this binary (`tenma record-demos --spec JSON`), one per core, each printing
//! a line per episode for the parent to count.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use tasks::EnvConfig;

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

impl WorkerSpec {
    /// One spec per worker of `workers`, dealing `seeds` out in turn and leaving out workers with
    /// none.
    pub fn shared(episodes: &Episodes, seeds: &[u64], workers: usize, out: &Path) -> Vec<Self> {
        let shares = (0..workers)
            .map(|w| seeds.iter().copied().skip(w).step_by(workers).collect::<Vec<_>>());
        shares
            .filter(|s| !s.is_empty())
            .map(|seeds| WorkerSpec { episodes: episodes.clone(), seeds, out: out.to_path_buf() })
            .collect()
    }
}

/// Records `seeds` of `episodes` into `out` where `recorder` says, advancing `bar` by one per
/// episode: in this process by `here`, which calls the tally it is given with whether each
/// seed's episode was kept, or in worker processes. Returns the episodes kept and the expert
/// failures (not kept).
pub fn record(
    recorder: &Recorder,
    episodes: &Episodes,
    seeds: &[u64],
    out: &Path,
    bar: &ProgressBar,
    here: impl FnOnce(&(dyn Fn(bool) + Sync)) -> Result<()>,
) -> Result<(usize, usize)> {
    let (kept, failed) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let tally = |ok: bool| {
        if ok { &kept } else { &failed }.fetch_add(1, Ordering::Relaxed);
        bar.inc(1);
    };
    match recorder {
        Recorder::InProcess => here(&tally)?,
        Recorder::Processes { exe, workers } => {
            run(exe, WorkerSpec::shared(episodes, seeds, *workers, out), &tally)?
        }
    }
    Ok((kept.into_inner(), failed.into_inner()))
}

/// Runs one `record-demos` child per spec; each prints `kept SEED` or `failed SEED` per episode,
/// which `tally` counts. The first child to fail stops the others (finished files stay).
pub fn run(exe: &Path, specs: Vec<WorkerSpec>, tally: &(dyn Fn(bool) + Sync)) -> Result<()> {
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

#[cfg(test)]
mod tests {
    use super::*;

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
        run(&fine, vec![spec(vec![1, 2, 3]), spec(vec![4])], &tally).unwrap();
        assert_eq!(*counts.lock().unwrap(), (4, 2), "two workers, each two kept and one failed");

        let broken = script("broken.sh", "echo kept 9; exit 3");
        let err = run(&broken, vec![spec(vec![9])], &tally).unwrap_err().to_string();
        assert!(err.contains("exited with") && err.contains("seeds from 9"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
