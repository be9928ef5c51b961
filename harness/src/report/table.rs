//! The SR table in the paper's layout: rows are the tasks and their average, columns are
//! (axis, policy); each of our cells reads `SR% [lo, hi] (n)`, the paper's number beside it.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

use anyhow::{Context, Result};
use polars_core::prelude::{DataType, Series, StringChunked};
use polars_io::prelude::{CsvReader, SerReader};

use super::{Cell, wilson};

/// z of a two-sided 95% interval.
const Z95: f64 = 1.959_964;

/// The paper's row order and names.
pub const TASKS: [(&str, &str); 4] = [("pour", "Pour"), ("pick_cup", "PickCup"), ("place_pan", "PlacePan"), ("stirring", "Stirring")];
pub const AXES: [(&str, &str); 3] =
    [("in_distribution", "In-distribution"), ("object_shift", "Object shift"), ("scene_shift", "Scene shift")];

/// Our policy names and the paper's; `expert` and `noop` are our bounds (not in the paper).
/// A pretrained row (`tenma_pretrained`) is its policy's name with " (pretrained)".
pub fn display_name(policy: &str) -> String {
    let base = crate::train::config::base_policy(policy);
    let name = match base {
        "tenma" => "Tenma",
        "dit_policy" => "DiT-Policy",
        "diffusion_policy" => "Diffusion Policy",
        "octo" => "Octo",
        "expert" => "Expert (scripted)",
        "noop" => "No-op",
        other => other,
    };
    if base == policy { name.to_string() } else { format!("{name} (pretrained)") }
}

/// One entry of the paper's table: (task, axis, policy) in the paper's names, SR in percent.
pub type PaperTable = BTreeMap<(String, String, String), f64>;

/// Reads `sr_table.csv` (task, axis, policy, sr_percent) with polars.
pub fn read_paper(path: &Path) -> Result<PaperTable> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let df = CsvReader::new(file).finish().map_err(anyhow::Error::from).with_context(|| format!("reading {}", path.display()))?;
    let col = |name: &str| -> Result<Series> {
        Ok(df.column(name).with_context(|| format!("{}: no column '{name}'", path.display()))?.as_materialized_series().clone())
    };
    let (task, axis, policy) = (col("task")?, col("axis")?, col("policy")?);
    let sr = col("sr_percent")?.cast(&DataType::Float64)?;
    let (task, axis, policy, sr) = (task.str()?, axis.str()?, policy.str()?, sr.f64()?);
    let mut table = PaperTable::new();
    for i in 0..df.height() {
        let text = |s: &StringChunked| s.get(i).map(str::to_string).with_context(|| format!("{}: empty field on row {}", path.display(), i + 1));
        let value = sr.get(i).with_context(|| format!("{}: row {}: sr_percent is not a number", path.display(), i + 1))?;
        table.insert((text(task)?, text(axis)?, text(policy)?), value);
    }
    Ok(table)
}

/// One table cell: our count and interval, and the paper's value where it has one.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub successes: u32,
    pub episodes: u32,
    pub paper: Option<f64>,
}

impl Entry {
    pub fn sr(&self) -> f64 {
        if self.episodes == 0 { 0.0 } else { self.successes as f64 / self.episodes as f64 }
    }
    pub fn interval(&self) -> (f64, f64) {
        wilson(self.successes, self.episodes, Z95)
    }
    fn ours(&self) -> String {
        let (lo, hi) = self.interval();
        format!("{:.0}% [{:.0}, {:.0}] ({})", 100.0 * self.sr(), 100.0 * lo, 100.0 * hi, self.episodes)
    }
    fn paper_text(&self) -> String {
        self.paper.map_or("-".into(), |p| format!("{p:.1}%"))
    }
}

pub struct SrTable {
    /// Policies in column order (ours, then the bounds).
    pub policies: Vec<String>,
    /// (row, axis, policy) -> entry; rows are the task names of [`TASKS`] and "Average".
    pub entries: BTreeMap<(String, String, String), Entry>,
}

pub const AVERAGE: &str = "Average";

impl SrTable {
    pub fn new(cells: &[Cell], paper: &PaperTable) -> Self {
        let mut policies: Vec<String> = Vec::new();
        for c in cells {
            if !policies.contains(&c.policy) {
                policies.push(c.policy.clone());
            }
        }
        // Trained policies first, then the bounds.
        policies.sort_by_key(|p| (p == "expert" || p == "noop", p == "noop", p.clone()));
        let mut entries = BTreeMap::new();
        for c in cells {
            let Some(&(_, task)) = TASKS.iter().find(|(n, _)| *n == c.task) else { continue };
            let paper = paper.get(&(task.to_string(), c.axis.clone(), display_name(crate::train::config::base_policy(&c.policy)))).copied();
            entries.insert(
                (task.to_string(), c.axis.clone(), c.policy.clone()),
                Entry { successes: c.successes, episodes: c.episodes, paper },
            );
        }
        // The average pools the tasks' episodes (equal counts per task make it the mean of the
        // task SRs, as the paper's); the paper's average is recomputed from its task cells.
        for (axis, _) in AXES {
            for p in &policies {
                let tasks: Vec<&Entry> = TASKS.iter().filter_map(|(_, t)| entries.get(&(t.to_string(), axis.to_string(), p.clone()))).collect();
                if tasks.is_empty() {
                    continue;
                }
                let papers: Vec<f64> = tasks.iter().filter_map(|e| e.paper).collect();
                let avg = Entry {
                    successes: tasks.iter().map(|e| e.successes).sum(),
                    episodes: tasks.iter().map(|e| e.episodes).sum(),
                    paper: (papers.len() == TASKS.len()).then(|| papers.iter().sum::<f64>() / papers.len() as f64),
                };
                entries.insert((AVERAGE.to_string(), axis.to_string(), p.clone()), avg);
            }
        }
        Self { policies, entries }
    }

    fn rows() -> impl Iterator<Item = &'static str> {
        TASKS.iter().map(|(_, t)| *t).chain([AVERAGE])
    }

    pub fn get(&self, row: &str, axis: &str, policy: &str) -> Option<&Entry> {
        self.entries.get(&(row.to_string(), axis.to_string(), policy.to_string()))
    }

    /// Long format, one line per (task or Average, axis, policy).
    pub fn csv(&self) -> String {
        let mut lines = vec!["task,axis,policy,successes,episodes,sr_percent,ci95_lo_percent,ci95_hi_percent,paper_sr_percent".to_string()];
        for row in Self::rows() {
            for (axis, _) in AXES {
                for p in &self.policies {
                    if let Some(e) = self.get(row, axis, p) {
                        let (lo, hi) = e.interval();
                        lines.push(format!(
                            "{row},{axis},{},{},{},{:.2},{:.2},{:.2},{}",
                            display_name(p),
                            e.successes,
                            e.episodes,
                            100.0 * e.sr(),
                            100.0 * lo,
                            100.0 * hi,
                            e.paper.map_or(String::new(), |v| format!("{v:.2}"))
                        ));
                    }
                }
            }
        }
        lines.join("\n") + "\n"
    }

    /// One Markdown table per axis: rows are the tasks and their average, columns the
    /// policies, each `ours (paper)`.
    pub fn markdown(&self) -> String {
        let mut md = String::from(
            "Success rate per cell: `SR% [Wilson 95% interval] (episodes)`; the paper's SR beside it (`-`: not in the paper).\n",
        );
        for (axis, title) in AXES {
            // Only the tasks and axes the experiment evaluated.
            let rows: Vec<&str> = Self::rows().filter(|row| self.policies.iter().any(|p| self.get(row, axis, p).is_some())).collect();
            if rows.is_empty() {
                continue;
            }
            md += &format!("\n### {title}\n\n| Task |");
            for p in &self.policies {
                md += &format!(" {} | paper |", display_name(p));
            }
            md += "\n|---|";
            md += &"---|---|".repeat(self.policies.len());
            md += "\n";
            for &row in &rows {
                let bold = |s: String| if row == AVERAGE { format!("**{s}**") } else { s };
                md += &format!("| {} |", bold(row.to_string()));
                for p in &self.policies {
                    match self.get(row, axis, p) {
                        Some(e) => md += &format!(" {} | {} |", bold(e.ours()), e.paper_text()),
                        None => md += " | |",
                    }
                }
                md += "\n";
            }
        }
        md
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn averages_pool_the_tasks_and_paper_numbers_line_up() {
        let cell = |task: &str, k, n| Cell { policy: "tenma".into(), task: task.into(), axis: "in_distribution".into(), successes: k, episodes: n };
        let cells = vec![cell("pour", 2, 4), cell("pick_cup", 4, 4), cell("place_pan", 0, 4), cell("stirring", 1, 4)];
        let mut paper = PaperTable::new();
        for (t, v) in [("Pour", 90.0), ("PickCup", 100.0), ("PlacePan", 80.0), ("Stirring", 70.0)] {
            paper.insert((t.into(), "in_distribution".into(), "Tenma".into()), v);
        }
        let table = SrTable::new(&cells, &paper);
        let avg = table.get(AVERAGE, "in_distribution", "tenma").unwrap();
        assert_eq!((avg.successes, avg.episodes), (7, 16));
        assert_eq!(avg.paper, Some(85.0));
        assert_eq!(table.get("PickCup", "in_distribution", "tenma").unwrap().paper, Some(100.0));
        let md = table.markdown();
        assert!(md.contains("| PickCup | 100% [51, 100] (4) | 100.0% |"), "{md}");
        assert!(table.csv().contains("Average,in_distribution,Tenma,7,16,43.75,"));
    }

    #[test]
    fn the_shipped_paper_table_reads() {
        let paper = read_paper(&crate::profiles::configs_dir().join("../results/paper/sr_table.csv")).unwrap();
        assert_eq!(paper.len(), 4 * 3 * 4);
        assert_eq!(paper[&("PickCup".into(), "in_distribution".into(), "Tenma".into())], 100.0);
    }
}
