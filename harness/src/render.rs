//! `tenma render`: a picture of a scene, for people to look at.

use std::path::Path;

use anyhow::{Context, Result};
use tasks::{Env, EnvConfig, Image};

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum SceneName {
    /// The bare bimanual robot at its kitchen table.
    Bimanual,
}

pub fn run(scene: SceneName, seed: u64, size: usize, out: &Path) -> Result<()> {
    let SceneName::Bimanual = scene;
    let cfg = EnvConfig { image_width: size, image_height: size, ..EnvConfig::default() };
    let mut env = Env::new(cfg).context("building the bimanual scene")?;
    let ts = env.reset(seed)?;
    let sheet = Image::grid(&[ts.observation.images]);
    sheet.save_png(out).with_context(|| format!("writing {}", out.display()))?;
    tracing::info!("wrote {} ({}x{}: {})", out.display(), sheet.width, sheet.height, tasks::CAMERAS.join(", "));
    Ok(())
}
