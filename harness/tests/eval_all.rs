//! `tenma eval-all` end to end on a tiny experiment: killed during eval and re-run, it ends with
//! every episode counted once; failed episodes' recordings pass the Rerun CLI's own checks.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const TENMA: &str = env!("CARGO_BIN_EXE_tenma");

/// pick_cup on two axes, 3 seeds each, for tenma (30 training steps: it will fail), the expert
/// and noop: 18 episodes.
const EXPERIMENT: &str = r#"
tasks = ["pick_cup"]
policies = ["tenma"]
model_profile = "smoke"
[demos]
per_task = 2
image_size = 32
[train]
steps = 30
batch_size = 4
lr = 1e-3
warmup_steps = 5
checkpoint_every = 10
[eval]
variants = ["in_distribution", "object_shift"]
episodes_per_cell = 3
execute_steps = 4
"#;
const EPISODES: usize = 3 * 2 * 3;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tenma-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn eval_all(config: &Path, out: &Path) -> Command {
    let mut cmd = Command::new(TENMA);
    // A working tree under development has uncommitted changes; committed runs are made without.
    cmd.args(["eval-all", "--allow-dirty", "--config"]).arg(config).arg("--out").arg(out);
    cmd
}

fn journal_lines(out: &Path) -> Vec<String> {
    std::fs::read_to_string(out.join("eval/episodes.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(str::to_string)
        .collect()
}

#[test]
fn killed_eval_resumes_without_losing_or_doubling_episodes() {
    let dir = scratch("eval-all");
    let config = dir.join("tiny.toml");
    std::fs::write(&config, EXPERIMENT).unwrap();
    let out = dir.join("run");

    // Kill the first run as soon as the eval journal holds two finished episodes.
    let mut child = eval_all(&config, &out).spawn().unwrap();
    let start = Instant::now();
    while journal_lines(&out).len() < 2 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "eval-all ended before it could be interrupted"
        );
        assert!(start.elapsed() < Duration::from_secs(900), "no eval progress in 15 minutes");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let before = journal_lines(&out).len();
    assert!(before < EPISODES, "the kill came after the eval had finished ({before} rows)");
    assert!(!out.join("report").exists(), "no report from an interrupted eval");

    let status = eval_all(&config, &out).status().unwrap();
    assert!(status.success(), "the resumed eval-all failed");

    // Every episode exactly once in the journal, and once in the table.
    let lines = journal_lines(&out);
    let keys: BTreeSet<(String, String, String, u64)> = lines
        .iter()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let s = |k: &str| v[k].as_str().unwrap().to_string();
            (s("policy"), s("task"), s("variant"), v["seed"].as_u64().unwrap())
        })
        .collect();
    assert_eq!(
        (lines.len(), keys.len()),
        (EPISODES, EPISODES),
        "journal rows and distinct episodes"
    );
    // Every row names the code that ran it; a policy's rows name the model that produced them.
    for l in &lines {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        assert!(!v["revision"].as_str().unwrap().is_empty(), "{l}");
        let model = &v["model"];
        if v["policy"] == "tenma" {
            assert_eq!(
                (model["train_seed"].as_u64(), model["checkpoint_step"].as_u64()),
                (Some(0), Some(30)),
                "{l}"
            );
            assert_eq!(model["config_digest"].as_str().map(str::len), Some(16), "{l}");
            assert_eq!(model["image_encoder"], "own", "{l}");
            assert_eq!(model["train_revision"].as_str(), v["revision"].as_str(), "{l}");
            assert!(model["trainable_params"].as_u64().is_some_and(|n| n > 1000), "{l}");
        } else {
            assert!(model.is_null(), "the bounds have no model: {l}");
        }
    }
    let table = std::fs::read_to_string(out.join("report/sr_table.csv")).unwrap();
    let counted: u64 = table
        .lines()
        .filter(|l| l.starts_with("PickCup,"))
        .map(|l| l.split(',').nth(4).unwrap().parse::<u64>().unwrap())
        .sum();
    assert_eq!(counted as usize, EPISODES, "{table}");
    for f in [
        "report/episodes.parquet",
        "report/sr_table.md",
        "report/sr_chart.png",
        "report/model_size.csv",
        "config/experiment.toml",
        "config/overrides.txt",
        "stage_seconds.csv",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }

    // `tenma report` rebuilds every table from the parquet alone, byte for byte.
    let tables = ["sr_table.csv", "sr_table.md", "paired.csv", "sr_chart.png", "model_size.csv"];
    let before: Vec<Vec<u8>> =
        tables.iter().map(|f| std::fs::read(out.join("report").join(f)).unwrap()).collect();
    for f in tables {
        std::fs::remove_file(out.join("report").join(f)).unwrap();
    }
    let rebuilt = Command::new(TENMA).arg("report").arg(&out).output().unwrap();
    assert!(rebuilt.status.success(), "tenma report: {}", String::from_utf8_lossy(&rebuilt.stderr));
    for (f, old) in tables.iter().zip(&before) {
        assert!(
            &std::fs::read(out.join("report").join(f)).unwrap() == old,
            "{f} differs when rebuilt from the parquet"
        );
    }

    // `tenma eval` on the trained weights and the same seeds gives the same episodes: it is the
    // eval stage, not a copy.
    let again = dir.join("again");
    let mut eval = Command::new(TENMA);
    eval.args(["eval", "--allow-dirty", "--config"])
        .arg(&config)
        .arg("--checkpoint")
        .arg(out.join("train/tenma/final"))
        .arg("--out")
        .arg(&again);
    let evaluated = eval.output().unwrap();
    assert!(
        evaluated.status.success(),
        "tenma eval: {}",
        String::from_utf8_lossy(&evaluated.stderr)
    );
    let outcome = |l: &String| {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        (
            v["task"].clone(),
            v["variant"].clone(),
            v["seed"].clone(),
            v["success"].clone(),
            v["steps"].clone(),
            v["failed_stage"].clone(),
        )
    };
    let tenma = |ls: &[String]| -> BTreeSet<String> {
        ls.iter()
            .filter(|l| l.contains("\"policy\":\"tenma\""))
            .map(|l| format!("{:?}", outcome(l)))
            .collect()
    };
    let replayed: Vec<String> = std::fs::read_to_string(again.join("eval/episodes.jsonl"))
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    assert_eq!(replayed.len(), 3 * 2, "tenma's episodes only, without --bounds");
    assert_eq!(tenma(&replayed), tenma(&lines), "tenma eval's rows differ from eval-all's");
    assert!(again.join("report/sr_table.md").is_file());

    // Failed episodes (tenma after 30 steps, at least) have recordings the Rerun CLI reads.
    let failed: Vec<serde_json::Value> = lines
        .iter()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["success"] == false)
        .collect();
    let recorded: Vec<PathBuf> =
        failed.iter().filter_map(|v| v["rrd"].as_str()).map(|r| out.join("eval").join(r)).collect();
    assert!(
        failed.iter().any(|v| v["policy"] == "tenma"),
        "the 30-step policy should fail somewhere"
    );
    assert!(
        failed.iter().all(|v| v["policy"] == "noop" || v["rrd"].is_string()),
        "every failure but noop's is recorded"
    );
    check_recording(&recorded[0]);

    // Another configuration is refused rather than mixed into this run.
    std::fs::write(&config, EXPERIMENT.replace("episodes_per_cell = 3", "episodes_per_cell = 4"))
        .unwrap();
    let refused = eval_all(&config, &out).output().unwrap();
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("experiment.toml") && err.contains("another"), "{err}");
    // So is the same file with a `--set` change the run did not start with.
    std::fs::write(&config, EXPERIMENT).unwrap();
    let refused = eval_all(&config, &out).args(["--set", "seed=5"]).output().unwrap();
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("overrides.txt") && err.contains("another"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `rerun rrd verify` accepts the file and `rerun rrd print` lists the camera, scalar, path and
/// failure entities.
fn check_recording(rrd: &Path) {
    let rerun = |args: &[&str]| {
        // `python3 -m rerun` finds the CLI wherever pip put its scripts.
        let out = Command::new("python3")
            .args(["-m", "rerun"])
            .args(args)
            .arg(rrd)
            .env("HOME", std::env::temp_dir()) // no analytics prompt or config in the user's home
            .output()
            .expect("the `rerun` CLI (rerun-sdk from PyPI, installed by `just setup`)");
        assert!(
            out.status.success(),
            "rerun {args:?} {}: {}",
            rrd.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr)
    };
    rerun(&["rrd", "verify"]);
    let printed = rerun(&["rrd", "print", "--verbose"]);
    for entity in [
        "/cameras/high",
        "/cameras/left_wrist",
        "/proprio/",
        "/action/",
        "/world/plan/left",
        "/failure",
    ] {
        assert!(
            printed.contains(entity),
            "{entity} not in `rerun rrd print` of {}:\n{}",
            rrd.display(),
            &printed[..printed.len().min(3000)]
        );
    }
}
