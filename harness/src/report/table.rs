//! The SR table in the paper's layout (its Table III): rows are the tasks and their average,
//! columns are (axis, policy) in the paper's policy order, then our expert and no-op bounds;
//! each of our cells reads `SR% [lo, hi] (n)`, the paper's number beside it as printed.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

use anyhow::{Context, Result, bail};
use polars_core::prelude::{DataType, Series, StringChunked};
use polars_io::prelude::{CsvReader, SerReader};

use super::{Cell, wilson};

/// z of a two-sided 95% interval.
pub const Z95: f64 = 1.959_964;

/// The paper's row order and names.
pub const TASKS: [(&str, &str); 4] = [
    ("pour", "Pour"),
    ("pick_cup", "PickCup"),
    ("place_pan", "PlacePan"),
    ("stirring", "Stirring"),
];
pub const AXES: [(&str, &str); 3] = [
    ("in_distribution", "In-distribution"),
    ("object_shift", "Object shift"),
    ("scene_shift", "Scene shift"),
];

/// Our policy names and the paper's; `expert` and `noop` are our bounds (not in the paper).
/// A pretrained row (`tenma_pretrained`) is its policy's name with " (pretrained)".
pub fn display_name(policy: &str) -> String {
    let base = crate::experiment::config::base_policy(policy);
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
    let df = CsvReader::new(file)
        .finish()
        .map_err(anyhow::Error::from)
        .with_context(|| format!("reading {}", path.display()))?;
    let col = |name: &str| -> Result<Series> {
        Ok(df
            .column(name)
            .with_context(|| format!("{}: no column '{name}'", path.display()))?
            .as_materialized_series()
            .clone())
    };
    let (task, axis, policy) = (col("task")?, col("axis")?, col("policy")?);
    let sr = col("sr_percent")?.cast(&DataType::Float64)?;
    let (task, axis, policy, sr) = (task.str()?, axis.str()?, policy.str()?, sr.f64()?);
    let mut table = PaperTable::new();
    for i in 0..df.height() {
        let text = |s: &StringChunked| {
            s.get(i)
                .map(str::to_string)
                .with_context(|| format!("{}: empty field on row {}", path.display(), i + 1))
        };
        let value = sr.get(i).with_context(|| {
            format!("{}: row {}: sr_percent is not a number", path.display(), i + 1)
        })?;
        table.insert((text(task)?, text(axis)?, text(policy)?), value);
    }
    Ok(table)
}

/// The paper's Average row as printed in its table, and the average its text states where
/// the text gives one: (axis, policy) in the paper's names -> (printed, text).
pub type PaperAverages = BTreeMap<(String, String), (f64, Option<f64>)>;

/// Reads `sr_average.csv` (axis, policy, printed_percent, text_percent; text may be empty).
pub fn read_paper_averages(path: &Path) -> Result<PaperAverages> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header = "axis,policy,printed_percent,text_percent";
    if lines.next() != Some(header) {
        bail!("{}: the first line must be '{header}'", path.display());
    }
    let mut out = PaperAverages::new();
    for (i, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let number = |s: &str, name: &str| -> Result<f64> {
            s.parse().with_context(|| {
                format!("{}: line {}: {name} must be a number, got '{s}'", path.display(), i + 2)
            })
        };
        let [axis, policy, printed, stated] = f[..] else {
            bail!("{}: line {} must have 4 fields, got {}", path.display(), i + 2, f.len());
        };
        let stated = if stated.is_empty() { None } else { Some(number(stated, "text_percent")?) };
        out.insert(
            (axis.to_string(), policy.to_string()),
            (number(printed, "printed_percent")?, stated),
        );
    }
    Ok(out)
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
        format!(
            "{:.0}% [{:.0}, {:.0}] ({})",
            100.0 * self.sr(),
            100.0 * lo,
            100.0 * hi,
            self.episodes
        )
    }
    /// As the paper prints its numbers: two decimals.
    fn paper_text(&self) -> String {
        self.paper.map_or("-".into(), |p| format!("{p:.2}%"))
    }
}

pub struct SrTable {
    /// Policies in column order (the paper's, then any others, then the bounds).
    pub policies: Vec<String>,
    /// (row, axis, policy) -> entry; rows are the task names of [`TASKS`] and "Average".
    pub entries: BTreeMap<(String, String, String), Entry>,
    /// Where the paper's printed averages disagree with the mean of its own cells or with its
    /// text, one sentence each.
    pub paper_notes: Vec<String>,
}

/// The paper's column order; a pretrained row follows its policy.
const PAPER_ORDER: [&str; 4] = ["tenma", "dit_policy", "diffusion_policy", "octo"];

fn column_key(policy: &str) -> (usize, bool, String) {
    let base = crate::experiment::config::base_policy(policy);
    let rank = match PAPER_ORDER.iter().position(|p| *p == base) {
        Some(i) => i,
        None if base == "expert" => PAPER_ORDER.len() + 1,
        None if base == "noop" => PAPER_ORDER.len() + 2,
        None => PAPER_ORDER.len(),
    };
    (rank, base != policy, policy.to_string())
}

pub const AVERAGE: &str = "Average";

impl SrTable {
    pub fn new(cells: &[Cell], paper: &PaperTable, averages: &PaperAverages) -> Self {
        let mut policies: Vec<String> = Vec::new();
        for c in cells {
            if !policies.contains(&c.policy) {
                policies.push(c.policy.clone());
            }
        }
        policies.sort_by_key(|p| column_key(p));
        let mut entries = BTreeMap::new();
        for c in cells {
            let Some(&(_, task)) = TASKS.iter().find(|(n, _)| *n == c.task) else { continue };
            let paper = paper
                .get(&(
                    task.to_string(),
                    c.axis.clone(),
                    display_name(crate::experiment::config::base_policy(&c.policy)),
                ))
                .copied();
            entries.insert(
                (task.to_string(), c.axis.clone(), c.policy.clone()),
                Entry { successes: c.successes, episodes: c.episodes, paper },
            );
        }
        // The average pools the tasks' episodes (equal counts per task make it the mean of the
        // task SRs, as the paper's); beside it the paper's Average as printed.
        for (axis, _) in AXES {
            for p in &policies {
                let tasks: Vec<&Entry> = TASKS
                    .iter()
                    .filter_map(|(_, t)| entries.get(&(t.to_string(), axis.to_string(), p.clone())))
                    .collect();
                if tasks.is_empty() {
                    continue;
                }
                let name = display_name(crate::experiment::config::base_policy(p));
                let avg = Entry {
                    successes: tasks.iter().map(|e| e.successes).sum(),
                    episodes: tasks.iter().map(|e| e.episodes).sum(),
                    paper: averages.get(&(axis.to_string(), name)).map(|&(printed, _)| printed),
                };
                entries.insert((AVERAGE.to_string(), axis.to_string(), p.clone()), avg);
            }
        }
        Self { policies, entries, paper_notes: paper_notes(paper, averages) }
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
            let rows: Vec<&str> = Self::rows()
                .filter(|row| self.policies.iter().any(|p| self.get(row, axis, p).is_some()))
                .collect();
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
        if !self.paper_notes.is_empty() {
            md += "\nThe paper's Average rows are shown as printed. Where they disagree:\n\n";
            for note in &self.paper_notes {
                md += &format!("- {note}\n");
            }
        }
        md
    }
}

/// Sentences on each printed paper average that differs from the mean of its four task cells
/// by more than the rounding of two decimals, or from the average the paper's text states.
fn paper_notes(paper: &PaperTable, averages: &PaperAverages) -> Vec<String> {
    let mut notes = Vec::new();
    for (axis, axis_title) in AXES {
        for ((_, policy), &(printed, stated)) in averages.iter().filter(|((a, _), _)| a == axis) {
            let cells: Vec<f64> = TASKS
                .iter()
                .filter_map(|(_, t)| {
                    paper.get(&(t.to_string(), axis.to_string(), policy.clone())).copied()
                })
                .collect();
            if cells.len() == TASKS.len() {
                let mean = cells.iter().sum::<f64>() / cells.len() as f64;
                if (mean - printed).abs() > 0.005 + 1e-9 {
                    notes.push(format!("{policy}, {axis_title}: printed {printed:.2}, the mean of its task cells is {mean:.3}."));
                }
            }
            if let Some(text) = stated
                && (text - printed).abs() > 1e-9
            {
                notes.push(format!(
                    "{policy}, {axis_title}: printed {printed:.2}, the text states {text:.2}."
                ));
            }
        }
    }
    notes
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn averages_pool_the_tasks_and_paper_numbers_line_up() {
        let cell = |task: &str, k, n| Cell {
            policy: "tenma".into(),
            task: task.into(),
            axis: "in_distribution".into(),
            successes: k,
            episodes: n,
        };
        let cells = vec![
            cell("pour", 2, 4),
            cell("pick_cup", 4, 4),
            cell("place_pan", 0, 4),
            cell("stirring", 1, 4),
        ];
        let mut paper = PaperTable::new();
        for (t, v) in [("Pour", 90.0), ("PickCup", 100.0), ("PlacePan", 80.0), ("Stirring", 70.0)] {
            paper.insert((t.into(), "in_distribution".into(), "Tenma".into()), v);
        }
        // A printed average of 84.99 (the cells' mean is 85) is rounding, 86 is not; the text's
        // 80 differs too.
        let averages = |printed: f64| {
            PaperAverages::from([(
                ("in_distribution".into(), "Tenma".into()),
                (printed, Some(80.0)),
            )])
        };
        let table = SrTable::new(&cells, &paper, &averages(84.995));
        let avg = table.get(AVERAGE, "in_distribution", "tenma").unwrap();
        assert_eq!((avg.successes, avg.episodes), (7, 16));
        assert_eq!(avg.paper, Some(84.995));
        assert_eq!(table.get("PickCup", "in_distribution", "tenma").unwrap().paper, Some(100.0));
        assert_eq!(
            table.paper_notes,
            vec!["Tenma, In-distribution: printed 85.00, the text states 80.00."]
        );
        let md = table.markdown();
        assert!(md.contains("| PickCup | 100% [51, 100] (4) | 100.00% |"), "{md}");
        assert!(table.csv().contains("Average,in_distribution,Tenma,7,16,43.75,"));
        let off = SrTable::new(&cells, &paper, &averages(86.0));
        assert_eq!(
            off.paper_notes[0],
            "Tenma, In-distribution: printed 86.00, the mean of its task cells is 85.000."
        );
    }

    #[test]
    fn columns_follow_the_paper_then_the_bounds() {
        let cell = |policy: &str| Cell {
            policy: policy.into(),
            task: "pour".into(),
            axis: "in_distribution".into(),
            successes: 1,
            episodes: 2,
        };
        let names = [
            "noop",
            "octo",
            "expert",
            "diffusion_policy",
            "tenma_pretrained",
            "dit_policy",
            "tenma",
        ];
        let table = SrTable::new(&names.map(cell), &PaperTable::new(), &PaperAverages::new());
        assert_eq!(
            table.policies,
            [
                "tenma",
                "tenma_pretrained",
                "dit_policy",
                "diffusion_policy",
                "octo",
                "expert",
                "noop"
            ]
        );
    }

    /// The shipped averages: Octo's printed in-distribution average is not the mean of its
    /// cells, and the text's DiT-Policy and Diffusion Policy averages are not the table's.
    #[test]
    fn the_shipped_paper_averages_and_their_disagreements() {
        let dir = crate::checkout::root().unwrap().join("results/paper");
        let paper = read_paper(&dir.join("sr_table.csv")).unwrap();
        let averages = read_paper_averages(&dir.join("sr_average.csv")).unwrap();
        assert_eq!(averages[&("scene_shift".into(), "Tenma".into())].0, 81.13);
        let notes = paper_notes(&paper, &averages);
        assert_eq!(
            notes,
            [
                "DiT-Policy, In-distribution: printed 18.12, the text states 16.87.",
                "Diffusion Policy, In-distribution: printed 16.25, the text states 14.25.",
                "Octo, In-distribution: printed 11.91, the mean of its task cells is 12.662.",
            ]
        );
    }

    #[test]
    fn the_shipped_paper_table_reads() {
        let paper =
            read_paper(&crate::checkout::root().unwrap().join("results/paper/sr_table.csv"))
                .unwrap();
        assert_eq!(paper.len(), 4 * 3 * 4);
        assert_eq!(paper[&("PickCup".into(), "in_distribution".into(), "Tenma".into())], 100.0);
    }
}
