//! The eval journal, `episodes.jsonl`: one JSON line per finished episode, appended and synced
//! as each episode ends, so a killed eval loses at most the episodes in flight.
//!
//! Reading tolerates what a kill can leave: a torn last line is dropped (and cut off before the
//! next append). Rows are keyed by (policy, task, variant, seed); a key written twice (two evals
//! racing on one folder) counts once, so a resumed eval never counts an episode twice.

use std::collections::BTreeSet;
use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::provenance::ModelProvenance;

pub const FILE: &str = "episodes.jsonl";

/// One evaluated episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRow {
    pub policy: String,
    pub task: String,
    pub variant: String,
    pub seed: u64,
    pub success: bool,
    /// Control steps taken (to success or the task's step limit).
    pub steps: usize,
    /// The first stage not reached; absent for a success.
    pub failed_stage: Option<String>,
    /// Wall-clock seconds of the episode, inference included.
    pub wall_s: f64,
    /// Mean seconds per predicted chunk (policies only).
    pub act_s: Option<f64>,
    /// The Rerun recording of a failed episode, relative to the eval folder.
    pub rrd: Option<String>,
    /// The code revision that ran the episode, `<commit>` or `<commit>-dirty` (empty in
    /// journals written before it was recorded).
    #[serde(default)]
    pub revision: String,
    /// What produced the policy's weights; absent for the expert and no-op bounds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelProvenance>,
}

/// (policy, task, variant, seed)
pub type Key = (String, String, String, u64);

impl EpisodeRow {
    pub fn key(&self) -> Key {
        (self.policy.clone(), self.task.clone(), self.variant.clone(), self.seed)
    }
}

pub struct Journal {
    path: PathBuf,
    file: std::fs::File,
}

impl Journal {
    /// Opens (creating) the journal in `dir` and returns the rows already in it, one per key.
    pub fn open(dir: &Path) -> Result<(Self, Vec<EpisodeRow>)> {
        let path = dir.join(FILE);
        let (rows, good_len) = if path.exists() { read_rows(&path)? } else { (vec![], 0) };
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        // Cut a torn last line off, so the next row starts on a line of its own.
        file.set_len(good_len).with_context(|| format!("truncating {}", path.display()))?;
        Ok((Self { path, file }, rows))
    }

    /// Appends one row and syncs it to disk.
    pub fn append(&mut self, row: &EpisodeRow) -> Result<()> {
        let mut line = serde_json::to_string(row)?;
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.sync_data())
            .with_context(|| format!("appending to {}", self.path.display()))
    }
}

/// The rows of a journal (first of each key) and the byte length of its whole lines.
pub fn read_rows(path: &Path) -> Result<(Vec<EpisodeRow>, u64)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let (mut rows, mut seen, mut good) = (Vec::new(), BTreeSet::new(), 0u64);
    let mut lines = text.split_inclusive('\n').enumerate().peekable();
    while let Some((i, line)) = lines.next() {
        let last = lines.peek().is_none();
        if last && !line.ends_with('\n') {
            tracing::warn!("{}: dropping a torn last line (an interrupted write)", path.display());
            break;
        }
        let row: EpisodeRow = serde_json::from_str(line.trim_end())
            .with_context(|| format!("{}: line {} is not an episode row", path.display(), i + 1))?;
        good += line.len() as u64;
        if seen.insert(row.key()) {
            rows.push(row);
        }
    }
    Ok((rows, good))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(seed: u64, success: bool) -> EpisodeRow {
        EpisodeRow {
            policy: "tenma".into(),
            task: "pick_cup".into(),
            variant: "in_distribution".into(),
            seed,
            success,
            steps: 10,
            failed_stage: (!success).then(|| "grasp".into()),
            wall_s: 0.5,
            act_s: Some(0.01),
            rrd: None,
            revision: "abc".into(),
            model: None,
        }
    }

    #[test]
    fn torn_lines_and_duplicates_are_not_counted() -> Result<()> {
        let dir = std::env::temp_dir().join(format!("tenma-journal-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let (mut j, rows) = Journal::open(&dir)?;
        assert!(rows.is_empty());
        j.append(&row(0, true))?;
        j.append(&row(1, false))?;
        j.append(&row(0, false))?; // a second writer's copy of seed 0
        drop(j);
        // A kill in the middle of a write.
        let mut f = OpenOptions::new().append(true).open(dir.join(FILE))?;
        f.write_all(br#"{"policy":"tenma","task":"pi"#)?;
        drop(f);
        let (mut j, rows) = Journal::open(&dir)?;
        assert_eq!(rows, vec![row(0, true), row(1, false)]);
        j.append(&row(2, true))?;
        let (rows, _) = read_rows(&dir.join(FILE))?;
        assert_eq!(rows.iter().map(|r| r.seed).collect::<Vec<_>>(), vec![0, 1, 2]);
        // A damaged line in the middle is an error naming the file and line, not a silent skip.
        std::fs::write(dir.join(FILE), "garbage\n")?;
        let err = format!("{:#}", Journal::open(&dir).err().unwrap());
        assert!(err.contains("episodes.jsonl: line 1"), "{err}");
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }
}
