//! `tenma`: the Tenma-sim driver.

// candle allocates a fresh buffer for every tensor op; glibc hands large ones back to the OS and
// page-faults them in again on every training step. mimalloc reuses them, once told not to purge
// (return to the OS) freed memory: a training step frees and reallocates the same sizes.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc.h's `mi_option_e` (libmimalloc-sys names no constant).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

mod bench;
mod checkout;
mod demos;
mod episodes;
mod eval;
mod experiment;
mod expert_check;
mod export;
mod features;
mod fsutil;
mod pipeline;
mod policy_bench;
mod pretraining;
mod profiles;
mod provenance;
mod render;
mod report;
mod train;
mod workers;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use tasks::task::{TaskName, Variant};

fn parse_task(s: &str) -> Result<TaskName, String> {
    TaskName::parse(s).ok_or_else(|| {
        let names: Vec<_> = TaskName::ALL.iter().map(|t| t.name()).collect();
        format!("unknown task '{s}' (tasks: {})", names.join(", "))
    })
}

fn parse_json(s: &str) -> Result<serde_json::Value, String> {
    match serde_json::from_str(s) {
        Ok(v @ serde_json::Value::Object(_)) => Ok(v),
        Ok(_) => Err("expected a JSON object of keys to change".into()),
        Err(e) => Err(format!("not JSON: {e}")),
    }
}

fn parse_worker_spec(s: &str) -> Result<workers::WorkerSpec, String> {
    serde_json::from_str(s).map_err(|e| format!("not a demo worker spec: {e}"))
}

fn parse_variant(s: &str) -> Result<Variant, String> {
    Variant::parse(s).ok_or_else(|| {
        let names: Vec<_> = Variant::ALL.iter().map(|v| v.name()).collect();
        format!("unknown variant '{s}' (variants: {})", names.join(", "))
    })
}

#[derive(Parser)]
#[command(
    name = "tenma",
    version,
    about = "Tenma-sim: diffusion-transformer robot policies in MuJoCo"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Which experiment a command runs: a profile's shipped file or another, with `--set` changes.
#[derive(clap::Args)]
struct ExperimentArgs {
    #[arg(long, default_value = "quick", value_parser = profiles::PROFILES)]
    profile: String,
    /// An experiment file to use instead of configs/experiment/<profile>.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Change one key of the experiment after its files are read, e.g. `--set seed=1`,
    /// `--set train.steps=800`, `--set 'tasks=["stirring"]'` (TOML values; a bare word is a
    /// string). Repeatable; later ones win.
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = parse_override)]
    set: Vec<experiment::Override>,
}

impl ExperimentArgs {
    fn load(&self) -> anyhow::Result<experiment::Experiment> {
        experiment::Experiment::resolve(&self.profile, self.config.as_deref(), &self.set)
    }
}

fn parse_override(s: &str) -> Result<experiment::Override, String> {
    experiment::Override::parse(s).map_err(|e| e.to_string())
}

#[derive(Subcommand)]
#[allow(clippy::large_enum_variant)] // one value per process, parsed once
enum Command {
    /// Render the four cameras of the bare scene (`--scene bimanual`) side by side, a contact sheet
    /// of the pretraining robots (`--scene embodiments`: one row each, its cameras at reach's
    /// reset and after each task's expert), or one of a
    /// task episode (`--task T --variant V`: reset and three moments of the expert).
    Render {
        /// The bare scene; ignored when --task is given.
        #[arg(long, default_value = "bimanual", value_parser = ["bimanual", "embodiments"])]
        scene: String,
        #[arg(long, value_parser = parse_task)]
        task: Option<TaskName>,
        #[arg(long, value_parser = parse_variant, default_value = "in_distribution")]
        variant: Variant,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Width and height of each camera view in pixels.
        #[arg(long, default_value_t = 256)]
        size: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// Run the scripted experts and print their success rate per (task, variant).
    ExpertCheck {
        /// Only this task (default: all).
        #[arg(long, value_parser = parse_task)]
        task: Option<TaskName>,
        /// Only this variant (default: all).
        #[arg(long, value_parser = parse_variant)]
        variant: Option<Variant>,
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        #[arg(long, default_value_t = 0)]
        seed_start: u64,
        /// Also write one row per episode to this CSV file.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// The pretraining embodiments' experts (reach, push, pick, place) instead of the four tasks'.
        #[arg(long, conflicts_with_all = ["task", "variant", "csv"])]
        pretraining: bool,
    },
    /// Record the cross-embodiment pretraining corpus: episodes of every (embodiment, task) pair
    /// it holds, as MCAP files like `demos` writes (successful ones kept).
    PretrainingDemos {
        #[arg(long)]
        episodes: u64,
        #[arg(long, default_value_t = 0)]
        seed_start: u64,
        /// Width and height of each camera image in pixels.
        #[arg(long, default_value_t = 64)]
        image_size: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// Record scripted-expert episodes as MCAP files (successful ones kept, failures counted).
    Demos {
        #[arg(long, value_parser = parse_task)]
        task: TaskName,
        #[arg(long, value_parser = parse_variant, default_value = "in_distribution")]
        variant: Variant,
        #[arg(long)]
        episodes: u64,
        #[arg(long, default_value_t = 0)]
        seed_start: u64,
        /// Width and height of each camera image.
        #[arg(long, default_value_t = 96)]
        image_size: usize,
        /// Record in an experiment file's environment ([demos] image size, reset noise, camera)
        /// instead, so that held-out demos match a run's.
        #[arg(long, conflicts_with = "image_size")]
        config: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// One demo worker process of `demos` and `eval-all` (not for direct use).
    #[command(hide = true)]
    RecordDemos {
        #[arg(long, value_parser = parse_worker_spec)]
        spec: workers::WorkerSpec,
    },
    /// Print a policy's resolved configuration and parameter count for a profile.
    Info {
        #[arg(long, default_value = "tenma", value_parser = policies::zoo::POLICIES)]
        policy: String,
        #[arg(long, default_value = "quick", value_parser = profiles::PROFILES)]
        profile: String,
    },
    /// Print what a recorded MCAP episode holds (read back with the project's reader).
    Inspect { file: PathBuf },
    /// Print the experiment a command given the same options runs: the files read, the `--set`
    /// changes, and every resolved value, as an experiment file.
    Config {
        #[command(flatten)]
        experiment: ExperimentArgs,
    },
    /// Train a policy on recorded demonstrations (`tenma demos`) into OUT: checkpoints every K
    /// steps under OUT/checkpoints/, resumed from the latest when re-run; EMA weights in OUT/final/.
    Train {
        #[command(flatten)]
        experiment: ExperimentArgs,
        #[arg(long, default_value = "tenma", value_parser = policies::zoo::POLICIES)]
        policy: String,
        /// Folder of MCAP episodes.
        #[arg(long)]
        demos: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Train to this many steps instead of the profile's.
        #[arg(long)]
        steps: Option<usize>,
        /// Pretrain: DEMOS is the cross-embodiment corpus (`tenma pretraining-demos`), and the
        /// experiment's [pretraining] table gives its size and step count.
        #[arg(long, conflicts_with = "from")]
        pretrain: bool,
        /// Fine-tune: start from the EMA weights of this pretraining checkpoint (its `final/`).
        #[arg(long)]
        from: Option<PathBuf>,
    },
    /// The whole experiment of a profile: demos -> train every policy -> eval (policies, the
    /// scripted expert and a no-op bound) -> report (SR table, chart). Re-run the same command
    /// to resume after an interruption.
    EvalAll {
        #[command(flatten)]
        experiment: ExperimentArgs,
        /// Run folder (default: results/runs/<profile>[-<--set changes>]-<date>-<rev>, reused for
        /// the same revision).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Run from a source tree with uncommitted changes (refused otherwise); every episode
        /// row's revision then ends in "-dirty".
        #[arg(long)]
        allow_dirty: bool,
    },
    /// Evaluates given weights (a run's train/<policy>/final or a committed table's weights) on
    /// any tasks, variants and seeds, with eval-all's eval stage: the same rollouts, journal,
    /// resume, recordings and parquet rows, into OUT/eval/ and OUT/report/.
    Eval {
        #[arg(long)]
        checkpoint: PathBuf,
        /// The row name (default: the checkpoint's policy); `<policy>_pretrained` for a
        /// pretrained row.
        #[arg(long)]
        policy: Option<String>,
        /// The experiment whose environment (image size, reset noise, cameras), replanning and
        /// default cells and seeds the episodes use.
        #[command(flatten)]
        experiment: ExperimentArgs,
        /// Tasks, comma-separated (default: the experiment's).
        #[arg(long, value_parser = parse_task, value_delimiter = ',')]
        tasks: Vec<TaskName>,
        /// Variants, comma-separated (default: the experiment's).
        #[arg(long, value_parser = parse_variant, value_delimiter = ',')]
        variants: Vec<Variant>,
        /// First seed (default: the experiment's, 1000000; validation scenes start at 2000000).
        #[arg(long)]
        seed_start: Option<u64>,
        /// Episodes per (task, variant) cell (default: the experiment's).
        #[arg(long)]
        episodes: Option<u64>,
        /// Also run the scripted expert and the no-op bound on the same seeds.
        #[arg(long)]
        bounds: bool,
        #[arg(long)]
        out: PathBuf,
        /// Run from a source tree with uncommitted changes (recorded in every row).
        #[arg(long)]
        allow_dirty: bool,
    },
    /// Rebuilds a run folder's tables (sr_table.{csv,md}, paired.csv, the chart, model_size.csv)
    /// from its report/episodes.parquet alone.
    Report {
        /// The run folder (holding report/episodes.parquet).
        run: PathBuf,
    },
    /// Why a trained policy fails: its rollouts against the scripted expert's on the same seeds
    /// (first-chunk error, arm choice, closest approach to the expert's grasp point).
    Probe {
        /// The experiment the policy was trained with.
        #[command(flatten)]
        experiment: ExperimentArgs,
        #[arg(long, default_value = "tenma", value_parser = policies::zoo::POLICIES)]
        policy: String,
        /// A checkpoint folder: a run's `train/<policy>/final` or `checkpoints/step_<k>`.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Configuration keys to change before loading, as JSON, for inference-only settings:
        /// `--override '{"sampler": {"spacing": "trailing"}}'`.
        #[arg(long = "override", value_parser = parse_json)]
        over: Option<serde_json::Value>,
        #[arg(long, value_parser = parse_task)]
        task: TaskName,
        #[arg(long, value_parser = parse_variant, default_value = "in_distribution")]
        variant: Variant,
        /// First seed (eval seeds start at 1000000; demos at 0).
        #[arg(long, default_value_t = 1_000_000)]
        seed_start: u64,
        #[arg(long, default_value_t = 10)]
        episodes: u64,
        /// Let the scripted expert drive until the episode reaches this stage of the task (one
        /// of its stage names, e.g. stirring's `tip_in_bowl`), then the policy.
        #[arg(long)]
        handover: Option<String>,
    },
    /// What a trained Tenma's camera tokens and encoder output hold at every demo's first frame,
    /// for a linear read-out (`scripts/analysis/first_frame_side.py --features FILE`).
    Readout {
        /// The experiment the policy was trained with.
        #[command(flatten)]
        experiment: ExperimentArgs,
        /// A Tenma checkpoint folder: a run's `train/tenma/final` or `checkpoints/step_<k>`.
        #[arg(long)]
        checkpoint: PathBuf,
        /// The run's demos folder (the episodes are those the experiment trains on).
        #[arg(long)]
        demos: PathBuf,
        #[arg(long, value_parser = parse_task)]
        task: TaskName,
        /// The safetensors file to write.
        #[arg(long)]
        out: PathBuf,
        /// Give every window the first episode's proprioception: what is left of the arm choice
        /// is what the cameras (and prompt) decide.
        #[arg(long)]
        same_proprio: bool,
    },
    /// Recorded demonstrations in another dataset format: `tenma export lerobot`.
    Export {
        #[command(subcommand)]
        what: export::Export,
    },
    /// Benchmarks, printed as tables with ratios measured side by side in one run.
    Bench {
        #[command(subcommand)]
        what: bench::Bench,
    },
}

fn main() -> ExitCode {
    // -1: never purge. Safe: sets one option value, before any thread is started.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // candle looks up its thread count at every matmul and, without this variable, counts
        // the cores by reading /proc/cpuinfo each time (~2% of a training step): count once.
        let threads = candle_core::utils::get_num_threads().to_string();
        // SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", threads) };
    }
    if matches!(
        cli.command,
        Command::Train { .. } | Command::EvalAll { .. } | Command::Bench { .. }
    ) && std::env::var_os("CANDLE_NUM_THREADS").is_none()
    {
        // candle's element-wise ops run on a pool of spinning worker threads; with eval's own
        // workers (or anything else on a 2-core machine) they wait for cores more than they
        // work, so these stages run them inline (matmuls still use every core). The benchmarks
        // too, so that they time what training runs.
        // SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        // Mesa 22.3's llvmpipe (Debian 12's software renderer) hands each frame to rasterizer
        // threads and scans the frame's resource list from the rendering thread: runs here
        // segfaulted in that scan, and one did again with 0 rasterizer threads, which is why
        // every GL call now also holds one process-wide lock (`tasks::camera`). With 0 it
        // rasterizes in the rendering thread; `tenma bench env --size 64` showed no change in ms
        // per image (3.3-3.5 vs 3.0-3.3), as our own workers already keep the cores busy.
        // SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("LP_NUM_THREADS", "0") };
    }
    if std::env::var_os("TENMA_ROBOTS").is_none()
        && let Ok(root) = checkout::root()
    {
        // The pretraining robots' models in this checkout, not in the tree the binary was
        // built from (`tasks::embodiment::robots_dir`'s fallback).
        // SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("TENMA_ROBOTS", root.join("third_party/robots")) };
    }
    let result = match cli.command {
        Command::Render { scene, task, variant, seed, size, out } => match (task, scene.as_str()) {
            (Some(task), _) => render::task(task, variant, seed, size, &out),
            (None, "embodiments") => render::embodiments(seed, size, &out),
            (None, _) => render::scene(seed, size, &out),
        },
        Command::Bench { what } => bench::run(what),
        Command::Export { what } => export::run(what),
        Command::Config { experiment } => {
            experiment.load().and_then(|exp| exp.resolved_toml()).map(|t| print!("{t}"))
        }
        Command::Train { experiment, policy, demos, out, steps, pretrain, from } => {
            let stage = match (&from, pretrain) {
                (Some(dir), _) => train::trainer::Stage::FineTune { from: dir },
                (None, true) => train::trainer::Stage::Pretrain,
                (None, false) => train::trainer::Stage::Scratch,
            };
            experiment.load().and_then(|exp| train::run(exp, &policy, &demos, &out, steps, stage))
        }
        Command::EvalAll { experiment, out, allow_dirty } => experiment
            .load()
            .and_then(|exp| pipeline::run(&exp, out.as_deref(), allow_dirty).map(|_| ())),
        Command::Eval {
            checkpoint,
            policy,
            experiment,
            tasks,
            variants,
            seed_start,
            episodes,
            bounds,
            out,
            allow_dirty,
        } => experiment.load().and_then(|mut exp| {
            let e = &mut exp.config;
            if !tasks.is_empty() {
                e.tasks = tasks;
            }
            if !variants.is_empty() {
                e.eval.variants = variants;
            }
            e.eval.seed_start = seed_start.unwrap_or(e.eval.seed_start);
            e.eval.episodes_per_cell = episodes.unwrap_or(e.eval.episodes_per_cell);
            let name = match policy {
                Some(p) => p,
                None => policies::zoo::checkpoint_config(&checkpoint)
                    .with_context(|| format!("reading the checkpoint {}", checkpoint.display()))?
                    .name()
                    .to_string(),
            };
            let req = pipeline::EvalRequest { checkpoint: &checkpoint, name: &name, bounds };
            pipeline::evaluate(&exp, &req, &out, allow_dirty).map(|_| ())
        }),
        Command::Report { run } => checkout::root()
            .and_then(|home| report::rebuild(&run.join("report"), &home.join("results/paper")))
            .map(|t| println!("{}", t.markdown())),
        Command::Probe {
            experiment,
            policy,
            checkpoint,
            over,
            task,
            variant,
            seed_start,
            episodes,
            handover,
        } => experiment.load().and_then(|exp| {
            eval::probe::run(
                &exp,
                &policy,
                &checkpoint,
                over.as_ref(),
                task,
                variant,
                seed_start..seed_start + episodes,
                handover.as_deref(),
            )
        }),
        Command::Readout { experiment, checkpoint, demos, task, out, same_proprio } => {
            experiment.load().and_then(|exp| {
                eval::readout::run(&exp, &checkpoint, &demos, task, &out, same_proprio)
            })
        }
        Command::Inspect { file } => demos::inspect(&file),
        Command::Info { policy, profile } => policy_bench::info(&policy, &profile),
        Command::Demos { task, variant, episodes, seed_start, image_size, config, out } => {
            let cfg = match config {
                Some(path) => {
                    experiment::Experiment::from_file(&path).map(|exp| exp.config.demos.env())
                }
                None => Ok(tasks::EnvConfig::with_image_size(image_size)),
            };
            cfg.and_then(|cfg| {
                workers::Recorder::processes()
                    .and_then(|r| demos::run(task, variant, episodes, seed_start, &cfg, &out, &r))
            })
            .map(|_| ())
        }
        Command::RecordDemos { spec } => demos::work(&spec),
        Command::PretrainingDemos { episodes, seed_start, image_size, out } => {
            workers::Recorder::processes()
                .and_then(|r| pretraining::run(episodes, seed_start, image_size, &out, &r))
                .map(|_| ())
        }
        Command::ExpertCheck { pretraining: true, episodes, seed_start, .. } => {
            expert_check::run_pretraining(episodes, seed_start)
        }
        Command::ExpertCheck { task, variant, episodes, seed_start, csv, pretraining: false } => {
            let tasks = task.map_or(TaskName::ALL.to_vec(), |t| vec![t]);
            let variants = variant.map_or(Variant::ALL.to_vec(), |v| vec![v]);
            expert_check::run(&tasks, &variants, episodes, seed_start, csv.as_deref())
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn train_takes_every_policy_of_the_zoo() {
        for policy in policies::zoo::POLICIES {
            let cli = Cli::try_parse_from([
                "tenma", "train", "--policy", policy, "--demos", "d", "--out", "o",
            ])
            .unwrap();
            assert!(matches!(cli.command, Command::Train { policy: p, .. } if p == *policy));
        }
        assert!(
            Cli::try_parse_from([
                "tenma", "train", "--policy", "act", "--demos", "d", "--out", "o"
            ])
            .is_err()
        );
    }
}
