//! The report stage: eval rows -> `episodes.parquet` -> success rates per (policy, task, axis)
//! with Wilson 95% intervals -> the paper's SR table (CSV and Markdown, the paper's numbers
//! beside ours), Tenma against each policy on shared scenes (`paired`), a bar chart of average
//! SR per axis, and the model-size table.
//!
//! The counts are computed by polars from the parquet file as written, so the table is what
//! anyone reading `episodes.parquet` would get.

pub mod chart;
pub mod paired;
pub mod table;

use std::fs::File;
use std::path::Path;

use anyhow::{Context, Result};
use polars_core::df;
use polars_core::prelude::{ChunkAgg, DataFrame, DataType};
use polars_io::prelude::{ParquetReader, ParquetWriter, SerReader};

use crate::eval::journal::EpisodeRow;
use crate::fsutil::write_atomic;
use crate::provenance::ModelProvenance;

pub const EPISODES_FILE: &str = "episodes.parquet";

/// Successes `k` of `n` episodes of one (policy, task, axis) cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    pub policy: String,
    pub task: String,
    pub axis: String,
    pub successes: u32,
    pub episodes: u32,
}

/// The Wilson score interval of k successes in n trials at z (1.96 for 95%).
pub fn wilson(k: u32, n: u32, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, p) = (n as f64, k as f64 / n as f64);
    let denom = 1.0 + z * z / n;
    let center = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((center - half).max(0.0), (center + half).min(1.0))
}

/// The rows as a data frame, one row per episode, with the columns that say which model
/// produced it (null for the expert and no-op bounds).
fn frame(rows: &[EpisodeRow]) -> Result<DataFrame> {
    let strs = |f: fn(&EpisodeRow) -> &str| rows.iter().map(f).collect::<Vec<_>>();
    let model = |f: fn(&ModelProvenance) -> String| {
        rows.iter().map(|r| r.model.as_ref().map(f)).collect::<Vec<_>>()
    };
    let model_u64 = |f: fn(&ModelProvenance) -> u64| {
        rows.iter().map(|r| r.model.as_ref().map(f)).collect::<Vec<_>>()
    };
    let df = df!(
        "policy" => strs(|r| &r.policy),
        "task" => strs(|r| &r.task),
        "variant" => strs(|r| &r.variant),
        "seed" => rows.iter().map(|r| r.seed).collect::<Vec<_>>(),
        "success" => rows.iter().map(|r| r.success).collect::<Vec<_>>(),
        "steps" => rows.iter().map(|r| r.steps as u32).collect::<Vec<_>>(),
        "failed_stage" => rows.iter().map(|r| r.failed_stage.clone()).collect::<Vec<_>>(),
        "wall_s" => rows.iter().map(|r| r.wall_s).collect::<Vec<_>>(),
        "act_s" => rows.iter().map(|r| r.act_s).collect::<Vec<_>>(),
        "rrd" => rows.iter().map(|r| r.rrd.clone()).collect::<Vec<_>>(),
        "revision" => strs(|r| &r.revision),
        "train_seed" => model_u64(|m| m.train_seed),
        "checkpoint_step" => model_u64(|m| m.checkpoint_step),
        "config_digest" => model(|m| m.config_digest.clone()),
        "train_revision" => model(|m| m.train_revision.clone()),
        "image_encoder" => model(|m| m.image_encoder.clone()),
        "image_encoder_sha256" => model(|m| m.image_encoder_sha256.clone()),
        "trainable_params" => model_u64(|m| m.trainable_params),
    )?;
    Ok(df)
}

/// Writes `episodes.parquet` (atomically) into `dir`.
pub fn write_episodes(rows: &[EpisodeRow], dir: &Path) -> Result<()> {
    let mut df: DataFrame = frame(rows)?;
    let mut bytes = Vec::new();
    ParquetWriter::new(&mut bytes).finish(&mut df)?;
    write_atomic(&dir.join(EPISODES_FILE), &bytes)
}

/// An episodes.parquet file, read once.
pub struct Episodes {
    path: std::path::PathBuf,
    df: DataFrame,
}

impl Episodes {
    pub fn read(parquet: &Path) -> Result<Self> {
        let file = File::open(parquet).with_context(|| format!("opening {}", parquet.display()))?;
        let df = ParquetReader::new(file)
            .finish()
            .map_err(anyhow::Error::from)
            .with_context(|| format!("reading {}", parquet.display()))?;
        Ok(Self { path: parquet.to_path_buf(), df })
    }

    fn column(&self, name: &str) -> Result<polars_core::prelude::Series> {
        Ok(self
            .df
            .column(name)
            .with_context(|| format!("{}: no column '{name}'", self.path.display()))?
            .as_materialized_series()
            .clone())
    }

    /// Successes and episode counts per (policy, task, variant).
    pub fn cells(&self) -> Result<Vec<Cell>> {
        let keys = ["policy", "task", "variant"];
        let mut cells = Vec::new();
        for group in self.df.partition_by_stable(keys, true)? {
            let key = |name: &str| -> Result<String> {
                let col = group.column(name)?.as_materialized_series().clone();
                col.str()?
                    .get(0)
                    .map(str::to_string)
                    .with_context(|| format!("{}: a null {name}", self.path.display()))
            };
            let success =
                group.column("success")?.as_materialized_series().cast(&DataType::UInt32)?;
            cells.push(Cell {
                policy: key("policy")?,
                task: key("task")?,
                axis: key("variant")?,
                successes: success.u32()?.sum().unwrap_or(0),
                episodes: group.height() as u32,
            });
        }
        cells.sort_by(|a, b| (&a.policy, &a.task, &a.axis).cmp(&(&b.policy, &b.task, &b.axis)));
        Ok(cells)
    }

    /// Every episode's (policy, task, variant, seed, success).
    pub fn outcomes(&self) -> Result<Vec<paired::Outcome>> {
        let (policy, task, variant) =
            (self.column("policy")?, self.column("task")?, self.column("variant")?);
        let (seed, success) = (self.column("seed")?, self.column("success")?);
        let (policy, task, variant, seed, success) =
            (policy.str()?, task.str()?, variant.str()?, seed.u64()?, success.bool()?);
        (0..self.df.height())
            .map(|i| {
                let null =
                    |name: &str| anyhow::anyhow!("{}: row {i}: a null {name}", self.path.display());
                Ok(paired::Outcome {
                    policy: policy.get(i).ok_or_else(|| null("policy"))?.to_string(),
                    task: task.get(i).ok_or_else(|| null("task"))?.to_string(),
                    variant: variant.get(i).ok_or_else(|| null("variant"))?.to_string(),
                    seed: seed.get(i).ok_or_else(|| null("seed"))?,
                    success: success.get(i).ok_or_else(|| null("success"))?,
                })
            })
            .collect()
    }
}

/// Writes the whole report for `rows` into `dir`: episodes.parquet, then everything
/// [`rebuild`] makes from it.
pub fn write(rows: &[EpisodeRow], paper: &Path, dir: &Path) -> Result<table::SrTable> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    write_episodes(rows, dir)?;
    rebuild(dir, paper)
}

/// Rebuilds a report folder's tables from its episodes.parquet alone (`tenma report`):
/// sr_table.{csv,md}, paired.csv, sr_chart.png and model_size.csv. `paper` is the folder of the
/// paper's tables (sr_table.csv: task, axis, policy, sr_percent; sr_average.csv: its Average row
/// as printed; model_size.csv: its parameter counts and inference rates).
pub fn rebuild(dir: &Path, paper: &Path) -> Result<table::SrTable> {
    let episodes = Episodes::read(&dir.join(EPISODES_FILE))?;
    let cells = episodes.cells()?;
    let averages = table::read_paper_averages(&paper.join("sr_average.csv"))?;
    let table =
        table::SrTable::new(&cells, &table::read_paper(&paper.join("sr_table.csv"))?, &averages);
    let comparisons = paired::compare(&episodes.outcomes()?, &table.policies);
    write_atomic(&dir.join("sr_table.csv"), table.csv().as_bytes())?;
    write_atomic(&dir.join("paired.csv"), paired::csv(&comparisons).as_bytes())?;
    write_atomic(
        &dir.join("sr_table.md"),
        (table.markdown() + &paired::markdown(&comparisons)).as_bytes(),
    )?;
    write_atomic(&dir.join("sr_chart.png"), &chart::average_sr(&table)?)?;
    write_atomic(
        &dir.join("model_size.csv"),
        model_sizes(&episodes, &table.policies, &paper.join("model_size.csv"))?.as_bytes(),
    )?;
    Ok(table)
}

/// The model-size / inference table beside the paper's (`model_size.csv`): per evaluated policy,
/// its trainable parameters and those of our paper-size configuration of the same policy, and
/// the mean time per predicted chunk measured during eval (with the eval's workers sharing the
/// cores), all read from the episode rows but the paper-size count.
fn model_sizes(episodes: &Episodes, order: &[String], paper_file: &Path) -> Result<String> {
    let paper_text = std::fs::read_to_string(paper_file)
        .with_context(|| format!("reading {}", paper_file.display()))?;
    let paper_row = |name: &str| {
        paper_text.lines().skip(1).map(|l| l.split(',').collect::<Vec<_>>()).find(|f| f[0] == name)
    };
    let (policy, params, act) = (
        episodes.column("policy")?,
        episodes.column("trainable_params")?,
        episodes.column("act_s")?,
    );
    let (policy, params, act) = (policy.str()?, params.u64()?, act.f64()?);
    let mut csv = String::from(
        "policy,trainable_params,paper_size_trainable_params,act_ms_mean,chunks_per_s,episodes,paper_params_millions,paper_inference_hz,paper_hardware\n",
    );
    for name in order {
        let rows: Vec<usize> = (0..episodes.df.height())
            .filter(|&i| policy.get(i) == Some(name.as_str()) && params.get(i).is_some())
            .collect();
        let Some(&first) = rows.first() else { continue };
        let acts: Vec<f64> = rows.iter().filter_map(|&i| act.get(i)).collect();
        let mean = acts.iter().sum::<f64>() / acts.len().max(1) as f64;
        let base = crate::experiment::config::base_policy(name);
        let paper_size = crate::profiles::policy_config(base, "paper")?
            .build(&candle_core::Device::Cpu)?
            .num_params();
        let shown = table::display_name(name);
        let paper = paper_row(&shown).map_or(",,".to_string(), |f| f[1..].join(","));
        csv += &format!(
            "{shown},{},{paper_size},{:.1},{:.2},{},{paper}\n",
            params.get(first).unwrap_or_default(),
            1e3 * mean,
            1.0 / mean.max(1e-9),
            acts.len()
        );
    }
    Ok(csv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_reference_values() {
        // Reference values: Wilson score interval, z = 1.96 (e.g. statsmodels proportion_confint
        // method="wilson").
        for (k, n, lo, hi) in [
            (0, 10, 0.0, 0.2775),
            (5, 10, 0.2366, 0.7634),
            (10, 10, 0.7225, 1.0),
            (1, 20, 0.0089, 0.2361),
        ] {
            let (l, h) = wilson(k, n, 1.96);
            assert!((l - lo).abs() < 5e-4 && (h - hi).abs() < 5e-4, "{k}/{n}: [{l:.4}, {h:.4}]");
        }
    }

    #[test]
    fn parquet_round_trip_counts_cells() -> Result<()> {
        let row = |policy: &str, task: &str, seed, success| EpisodeRow {
            policy: policy.into(),
            task: task.into(),
            variant: "in_distribution".into(),
            seed,
            success,
            steps: 3,
            failed_stage: (!success).then(|| "grasp".into()),
            wall_s: 0.1,
            act_s: None,
            rrd: None,
            revision: "abc".into(),
            model: None,
        };
        let rows = vec![
            row("tenma", "pick_cup", 0, true),
            row("tenma", "pick_cup", 1, false),
            row("tenma", "pour", 0, true),
            row("noop", "pour", 0, false),
        ];
        let dir = std::env::temp_dir().join(format!("tenma-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        write_episodes(&rows, &dir)?;
        let cells = Episodes::read(&dir.join(EPISODES_FILE))?.cells()?;
        let c = |p: &str, t: &str, k, n| Cell {
            policy: p.into(),
            task: t.into(),
            axis: "in_distribution".into(),
            successes: k,
            episodes: n,
        };
        assert_eq!(
            cells,
            vec![c("noop", "pour", 0, 1), c("tenma", "pick_cup", 1, 2), c("tenma", "pour", 1, 1)]
        );
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }
}
