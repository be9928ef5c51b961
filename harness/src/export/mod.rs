//! `tenma export`: recorded demonstrations in other projects' dataset formats.

mod lerobot;
mod parquet;
mod stats;

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;

#[derive(Subcommand)]
pub enum Export {
    /// The MCAP episodes of DEMOS (`tenma demos`) as a LeRobotDataset v3.0 in OUT (a new or empty
    /// folder): states, actions, prompts as tasks, and every camera as PNG images in the parquet.
    Lerobot {
        /// Folder of MCAP episodes.
        #[arg(long)]
        demos: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// The frame rate to declare (default: the episodes' control rate, if a whole number).
        #[arg(long)]
        fps: Option<u32>,
    },
}

pub fn run(what: Export) -> Result<()> {
    match what {
        Export::Lerobot { demos, out, fps } => {
            let s = lerobot::export(&demos, &out, fps)?;
            println!(
                "{}: {} episodes, {} frames, {} tasks (LeRobotDataset v3.0)",
                out.display(),
                s.episodes,
                s.frames,
                s.tasks
            );
            Ok(())
        }
    }
}
