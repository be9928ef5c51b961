//! `tenma readout`: what a trained Tenma holds, at its first decision, about the scene. For
//! every demo episode's first-frame window it writes each camera's tokens as they enter the
//! encoder and the encoder's output at the same tokens (last observation step, flattened over
//! the camera's tokens) to one safetensors file; `scripts/analysis/first_frame_side.py --features` fits
//! the same cross-validated linear read-out on them as on the raw pixels. Where the read-out of
//! the arm falls below the pixels' is where the model loses the cup's side. Beside them it
//! writes the chunk the model samples from each of these windows and the demonstrated one (env
//! actions), so the script can say whether the model picks the demo's arm offline, on the very
//! windows it trained on, apart from any difference between training and evaluation.

use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use policies::policy::{LoadablePolicy, Policy};
use policies::tenma::Tenma;
use tasks::task::TaskName;

use super::Checkpoint;
use crate::experiment::Experiment;
use crate::train::dataset::Dataset;

/// Windows per forward pass.
const CHUNK: usize = 16;

/// `same_proprio`: every window gets the first episode's proprioception.
pub fn run(
    exp: &Experiment,
    checkpoint: &Path,
    demos: &Path,
    task: TaskName,
    out: &Path,
    same_proprio: bool,
) -> Result<()> {
    let ckpt = Checkpoint::open("tenma", checkpoint)?;
    let model = Tenma::load(checkpoint, &Device::Cpu)
        .with_context(|| format!("loading {}", checkpoint.display()))?;
    let c = &exp.config.demos;
    let mut data = Dataset::load(demos, &c.seeds_of(&[task]), exp.config.train.stats_scope)?;
    data.restandardize(crate::train::checkpoint::read(checkpoint)?.standardizer)?;
    let samples = data.first_frame_samples();
    if samples.is_empty() {
        bail!("{}: no first frames of {}", demos.display(), task.name());
    }
    let (h, n) = (ckpt.config.obs_horizon(), ckpt.config.action_horizon());
    let dev = Device::Cpu;
    let (mut stem, mut encoded): (Vec<Vec<Tensor>>, Vec<Vec<Tensor>>) = (Vec::new(), Vec::new());
    let (mut sampled, mut demo, mut proprio_token) = (Vec::new(), Vec::new(), Vec::new());
    let mut first_proprio: Option<Tensor> = None;
    let stats = ckpt.stats(task)?;
    let env_actions = |t: &Tensor| stats.action.destandardize_tensor(t);
    for (k, chunk) in samples.chunks(CHUNK).enumerate() {
        let picks: Vec<_> = chunk.iter().map(|(_, s)| *s).collect();
        let mut batch = data.batch(&picks, h, n, &ckpt.prompts, &dev)?;
        if same_proprio {
            let first = first_proprio.get_or_insert(batch.obs.proprio.narrow(0, 0, 1)?);
            batch.obs.proprio = first.broadcast_as(batch.obs.proprio.shape())?.contiguous()?;
        }
        let enc = model.encode(&batch.obs, &batch.prompt)?;
        model.reseed(k as u64);
        sampled.push(env_actions(&model.act(&batch.obs, &batch.prompt)?)?);
        demo.push(env_actions(&batch.action)?);
        let last = enc.dim(1)? - 1;
        // A timestep's tokens: each camera's block followed by its modality token, then proprio.
        let mut at = 0;
        let (mut s_row, mut e_row) = (Vec::new(), Vec::new());
        for cam in &batch.obs.cameras {
            let tokens = model.camera_tokens(cam)?;
            let k = tokens.dim(2)?;
            s_row.push(tokens.narrow(1, last, 1)?.flatten_from(1)?);
            e_row.push(enc.narrow(1, last, 1)?.narrow(2, at, k)?.flatten_from(1)?);
            at += k + 1;
        }
        proprio_token.push(enc.narrow(1, last, 1)?.narrow(2, at, 1)?.flatten_from(1)?);
        stem.push(s_row);
        encoded.push(e_row);
    }
    let mut tensors = Vec::new();
    tensors.push(("encoder.proprio".into(), Tensor::cat(&proprio_token, 0)?));
    for cam in 0..stem[0].len() {
        let cat = |rows: &[Vec<Tensor>]| {
            Tensor::cat(&rows.iter().map(|r| r[cam].clone()).collect::<Vec<_>>(), 0)
        };
        tensors.push((format!("stem.{cam}"), cat(&stem)?));
        tensors.push((format!("encoder.{cam}"), cat(&encoded)?));
    }
    let seeds: Vec<u32> = samples
        .iter()
        .map(|(id, _)| {
            id.rsplit('_')
                .next()
                .and_then(|s| s.parse().ok())
                .with_context(|| format!("episode id '{id}' does not end in its seed"))
        })
        .collect::<Result<_>>()?;
    tensors.push(("chunk".into(), Tensor::cat(&sampled, 0)?));
    tensors.push(("demo_chunk".into(), Tensor::cat(&demo, 0)?));
    tensors.push(("seed".into(), Tensor::new(seeds.as_slice(), &dev)?));
    crate::fsutil::save_safetensors_atomic(out, &tensors.into_iter().collect())?;
    println!(
        "{} first frames of {}: per camera {} stem and encoder features -> {}",
        seeds.len(),
        task.name(),
        stem[0][0].dim(1)?,
        out.display()
    );
    Ok(())
}
