//! `tenma`: the Tenma-sim driver.

mod bench;
mod render;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "tenma", version, about = "Tenma-sim: diffusion-transformer robot policies in MuJoCo")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render the four observation cameras side by side into one PNG.
    Render {
        /// The scene to render.
        #[arg(long, value_enum, default_value = "bimanual")]
        scene: render::SceneName,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Width and height of each camera view in pixels.
        #[arg(long, default_value_t = 256)]
        size: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// Benchmarks, printed as tables with ratios measured side by side in one run.
    Bench {
        #[command(subcommand)]
        what: bench::Bench,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Render { scene, seed, size, out } => render::run(scene, seed, size, &out),
        Command::Bench { what } => bench::run(what),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
