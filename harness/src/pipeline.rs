//! `tenma eval-all`: demos -> train every policy -> eval -> report, into one run folder,
//! `results/runs/<profile>-<date>-<rev>/` by default. With `[pretraining]` the demos stage also
//! records the cross-embodiment corpus, a pretrain stage trains its policies on it, and the
//! train stage fine-tunes those on the tasks as rows of their own (`<policy>_pretrained`).
//!
//! Every stage resumes: demos already recorded, training steps already checkpointed and
//! episodes already in the eval journal are not redone, so a killed run is re-run with the
//! same command. The folder keeps a snapshot of the configuration it was started with and
//! refuses to continue under another one. A tree with uncommitted changes is refused unless
//! the caller allows it (`--allow-dirty`), which every episode row then records.

use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};
use tasks::task::Variant;

use crate::checkout::{self, Revision};
use crate::eval::{self, Checkpoint};
use crate::experiment::Experiment;
use crate::experiment::config::base_policy;
use crate::fsutil::write_atomic;
use crate::report;
use crate::train::trainer::{self, Stage};

pub struct Layout {
    pub root: PathBuf,
}

impl Layout {
    pub fn demos(&self) -> PathBuf {
        self.root.join("demos")
    }
    /// The cross-embodiment corpus (`[pretraining]`).
    pub fn corpus(&self) -> PathBuf {
        self.root.join("pretraining-demos")
    }
    pub fn pretrain(&self, policy: &str) -> PathBuf {
        self.root.join("pretrain").join(policy)
    }
    pub fn train(&self, policy: &str) -> PathBuf {
        self.root.join("train").join(policy)
    }
    pub fn eval(&self) -> PathBuf {
        self.root.join("eval")
    }
    pub fn report(&self) -> PathBuf {
        self.root.join("report")
    }
}

/// Runs the whole experiment into `out` (or the default run folder of this profile and code
/// revision, reused if it exists) and prints the table.
pub fn run(exp: &Experiment, out: Option<&Path>, allow_dirty: bool) -> Result<PathBuf> {
    let revision = Revision::current();
    revision.require_clean(allow_dirty)?;
    let rev = revision.to_string();
    let root = match out {
        Some(p) => p.to_path_buf(),
        None => default_root(&exp.run_name(), &rev)?,
    };
    let layout = Layout { root: root.clone() };
    snapshot(exp, &root, &rev)?;
    let mut timings = Vec::new();
    let mut timed = |stage: &str, f: &mut dyn FnMut() -> Result<()>| -> Result<()> {
        let start = Instant::now();
        tracing::info!("stage {stage} ({})", root.display());
        f().with_context(|| format!("stage {stage} of {}", root.display()))?;
        timings.push((stage.to_string(), start.elapsed().as_secs_f64()));
        Ok(())
    };
    let c = &exp.config;
    timed("demos", &mut || {
        let recorder = crate::workers::Recorder::processes()?;
        for &task in &c.tasks {
            crate::demos::run(
                task,
                Variant::InDistribution,
                c.demos.episodes(task),
                c.demos.seed_start,
                &c.demos.env(),
                &layout.demos(),
                &recorder,
            )?;
        }
        if let Some(p) = &c.pretraining {
            crate::pretraining::run(
                p.episodes,
                0,
                c.demos.image_size,
                &layout.corpus(),
                &recorder,
            )?;
        }
        Ok(())
    })?;
    if let Some(pre) = exp.pretraining_stage() {
        timed("pretrain", &mut || {
            for policy in
                &c.pretraining.as_ref().expect("a pretraining stage has its table").policies
            {
                let outcome = trainer::train(
                    &pre,
                    policy,
                    &layout.corpus(),
                    &layout.pretrain(policy),
                    None,
                    Stage::Pretrain,
                )?;
                print_outcome(&format!("pretrain {policy}"), &outcome);
            }
            Ok(())
        })?;
    }
    timed("train", &mut || {
        for row in c.rows() {
            let policy = base_policy(&row);
            let from = layout.pretrain(policy).join("final");
            let stage =
                if row == policy { Stage::Scratch } else { Stage::FineTune { from: &from } };
            let outcome =
                trainer::train(exp, policy, &layout.demos(), &layout.train(&row), None, stage)?;
            print_outcome(&format!("train {row}"), &outcome);
        }
        Ok(())
    })?;
    let mut rows = Vec::new();
    timed("eval", &mut || {
        let checkpoints: Vec<Checkpoint> = c
            .rows()
            .iter()
            .map(|p| Checkpoint::open(p, &layout.train(p).join("final")))
            .collect::<Result<_>>()?;
        rows = eval::run(exp, &checkpoints, true, &layout.eval(), &rev)?;
        Ok(())
    })?;
    timed("report", &mut || {
        let paper = checkout::root()?.join("results/paper");
        let table = report::write(&rows, &paper, &layout.report())?;
        println!("{}", table.markdown());
        Ok(())
    })?;
    let mut csv = String::from("stage,seconds\n");
    for (stage, s) in &timings {
        csv += &format!("{stage},{s:.1}\n");
    }
    write_atomic(&root.join("stage_seconds.csv"), csv.as_bytes())?;
    println!(
        "eval-all {}: {}",
        exp.profile,
        timings.iter().map(|(s, t)| format!("{s} {t:.0} s")).collect::<Vec<_>>().join(", ")
    );
    println!(
        "run folder: {} (report/sr_table.md, report/sr_chart.png, eval/rrd/ for failed episodes)",
        root.display()
    );
    Ok(root)
}

/// What `tenma eval` evaluates: given weights on chosen cells and seeds.
pub struct EvalRequest<'a> {
    /// A checkpoint folder (a run's `train/<policy>/final`, or a committed table's weights).
    pub checkpoint: &'a Path,
    /// The row name its episodes get (its policy, or `<policy>_pretrained`).
    pub name: &'a str,
    /// Also run the scripted expert and the no-op bound on the same seeds.
    pub bounds: bool,
}

/// `tenma eval`: eval-all's eval and report stages for given weights, into `out/eval/` and
/// `out/report/`, under `exp`'s environment, tasks, variants and seeds. The folder remembers what
/// it was started with (`eval_spec.json`) and refuses to continue with another request.
pub fn evaluate(
    exp: &Experiment,
    req: &EvalRequest,
    out: &Path,
    allow_dirty: bool,
) -> Result<PathBuf> {
    let revision = Revision::current();
    revision.require_clean(allow_dirty)?;
    let checkpoint = std::fs::canonicalize(req.checkpoint)
        .with_context(|| format!("no checkpoint folder {}", req.checkpoint.display()))?;
    let c = &exp.config;
    let spec = serde_json::json!({
        "checkpoint": checkpoint, "name": req.name, "bounds": req.bounds, "tasks": c.tasks, "variants": c.eval.variants,
        "seed_start": c.eval.seed_start, "episodes_per_cell": c.eval.episodes_per_cell, "execute_steps": c.eval.execute_steps,
        "env": c.demos,
    });
    let spec_file = out.join("eval_spec.json");
    let text = serde_json::to_string_pretty(&spec)? + "\n";
    match std::fs::read_to_string(&spec_file) {
        Ok(old) if old != text => bail!(
            "{} was started with another request than now:\n{old}\nuse another --out",
            spec_file.display()
        ),
        Ok(_) => {}
        Err(_) => write_atomic(&spec_file, text.as_bytes())?,
    }
    let layout = Layout { root: out.to_path_buf() };
    let ckpt = Checkpoint::open(req.name, &checkpoint)?;
    let rows = eval::run(exp, &[ckpt], req.bounds, &layout.eval(), &revision.to_string())?;
    let table = report::write(&rows, &checkout::root()?.join("results/paper"), &layout.report())?;
    println!("{}", table.markdown());
    Ok(layout.report())
}

fn print_outcome(what: &str, outcome: &trainer::Outcome) {
    println!(
        "{what}: steps {}..{}, final loss {}, fit MSE {:.4} (zeros: {:.4})",
        outcome.start_step,
        outcome.steps,
        outcome.log.last().map_or("-".into(), |r| format!("{:.4}", r.loss)),
        outcome.fit.mse,
        outcome.fit.zero_mse
    );
}

/// Writes the configuration snapshot into a new run folder, or checks an existing one's.
fn snapshot(exp: &Experiment, root: &Path, rev: &str) -> Result<()> {
    let read = |path: &Path| {
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))
    };
    let policies_dir = checkout::configs()?.join("policies");
    let mut files = vec![("experiment.toml".to_string(), read(&exp.path)?)];
    // The files it extends (`extends`), each as base-<name>.
    for base in exp.sources.iter().filter(|p| **p != exp.path) {
        files.push((
            format!("base-{}", base.file_name().unwrap_or_default().to_string_lossy()),
            read(base)?,
        ));
    }
    // Always written (empty without --set), so a resume with other changes is refused.
    let overrides: String = exp.overrides.iter().map(|o| format!("--set {o}\n")).collect();
    files.push(("overrides.txt".to_string(), overrides));
    for p in &exp.config.policies {
        let path = policies_dir.join(format!("{p}.toml"));
        files.push((format!("{p}.toml"), read(&path)?));
    }
    let dir = root.join("config");
    // A folder from before `--set` existed was started without changes.
    let started = dir.join("experiment.toml").exists();
    for (name, text) in &files {
        let path = dir.join(name);
        let old = match std::fs::read_to_string(&path) {
            Err(_) if started && name == "overrides.txt" => Ok(String::new()),
            old => old,
        };
        match old {
            Ok(old) if &old != text => bail!(
                "{} was started with another {name} than now: re-run with the configuration it holds, or use another --out",
                path.display()
            ),
            Ok(_) if path.exists() => {}
            _ => write_atomic(&path, text.as_bytes())?,
        }
    }
    // One line per start at another revision than the last: a resumed run says which code made
    // its earlier stages.
    let rev_file = root.join("revision.txt");
    let old = std::fs::read_to_string(&rev_file).unwrap_or_default();
    if old.lines().last() != Some(rev) {
        if let Some(last) = old.lines().last() {
            tracing::warn!(
                "{} was last started at revision {last}; this start runs {rev}, and the stages done before keep the older code's results",
                root.display()
            );
        }
        write_atomic(&rev_file, format!("{old}{rev}\n").as_bytes())?;
    }
    Ok(())
}

/// `results/runs/<profile>-<date>-<rev>`: the newest existing folder of this profile and
/// revision (to resume it), else a new one dated today (UTC).
fn default_root(name: &str, rev: &str) -> Result<PathBuf> {
    let runs = checkout::root()?.join("results/runs");
    let suffix = format!("-{rev}");
    let mut existing: Vec<PathBuf> = std::fs::read_dir(&runs)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    // `<name>-YYYY-MM-DD-<rev>`: the date's length tells `quick` from `quick-seed1`.
    existing.retain(|p| {
        p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
            n.strip_prefix(name)
                .and_then(|n| n.strip_prefix('-'))
                .and_then(|n| n.strip_suffix(suffix.as_str()))
                .is_some_and(|date| date.len() == 10)
        })
    });
    existing.sort();
    if let Some(last) = existing.pop() {
        return Ok(last);
    }
    Ok(runs.join(format!("{name}-{}{suffix}", today()?)))
}

/// Today's date (UTC) as YYYY-MM-DD.
fn today() -> Result<String> {
    let secs =
        SystemTime::now().duration_since(UNIX_EPOCH).context("the clock is before 1970")?.as_secs();
    Ok(civil_date((secs / 86_400) as i64))
}

/// The date `days` after 1970-01-01 (H. Hinnant's days-to-civil algorithm).
fn civil_date(days: i64) -> String {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + (month <= 2) as i64;
    format!("{year:04}-{month:02}-{day:02}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn civil_dates() {
        // 2024-01-01 is 19723 days after the epoch; 2000-02-29 is 11016.
        assert_eq!(civil_date(0), "1970-01-01");
        assert_eq!(civil_date(19_723), "2024-01-01");
        assert_eq!(civil_date(11_016), "2000-02-29");
        assert_eq!(civil_date(20_802), "2026-12-15");
    }
}
