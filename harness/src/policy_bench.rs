//! `tenma info` and `tenma bench policy`: parameter counts, and inference latency and training
//! throughput of Tenma with its factorized encoder against full attention, side by side.
//!
//! Inputs are synthetic tensors of the real shapes: at paper size 4 cameras of DINOv2-S tokens
//! (256 per camera at 224x224, 384 wide) and T5-small prompt embeddings (16 x 512).

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use policies::policy::{Batch, Camera, LoadablePolicy, ObsWindow, Policy, Prompt};
use policies::tenma::{EncoderAttention, LanguageInput, Tenma, TenmaConfig, VisionInput};
use policies::train::{OptimConfig, Trainer};

use crate::profiles;

pub const CAMERAS: usize = 4;
/// DINOv2-S at 224x224 with 14-pixel patches.
const DINO_TOKENS: usize = 256;
/// Image side for the weight-free patch path: the env's default camera resolution.
const PATCH_IMAGE: usize = 96;
const PROMPT_TOKENS: usize = 16;

pub fn info(profile: &str) -> Result<()> {
    let cfg = profiles::tenma_config(profile)?;
    let model = Tenma::new(cfg, &Device::Cpu)?;
    println!("tenma, profile {profile}:");
    println!("{}", serde_json::to_string_pretty(&model.config_json())?);
    println!("trainable parameters: {} ({:.2}M)", model.num_params(), model.num_params() as f64 / 1e6);
    if let VisionInput::Tokens { .. } = cfg.vision {
        println!("plus the frozen image encoder (DINOv2-S: 22M) outside this count");
    }
    if let LanguageInput::Embeddings { dim } = cfg.language {
        let name = if dim == 512 { "T5-small encoder: 35M" } else { "all-MiniLM-L6-v2: 22M" };
        println!("plus the frozen language encoder ({name}) outside this count");
    }
    Ok(())
}

fn inputs(cfg: &TenmaConfig, b: usize, dev: &Device) -> Result<(ObsWindow, Prompt)> {
    let h = cfg.obs_horizon;
    let camera = || -> Result<Camera> {
        Ok(match cfg.vision {
            VisionInput::Tokens { dim } => Camera::Tokens(Tensor::randn(0f32, 1.0, (b, h, DINO_TOKENS, dim), dev)?),
            VisionInput::Patch { .. } => Camera::Pixels(Tensor::rand(0f32, 1.0, (b, h, 3, PATCH_IMAGE, PATCH_IMAGE), dev)?),
        })
    };
    let obs = ObsWindow {
        cameras: (0..CAMERAS).map(|_| camera()).collect::<Result<_>>()?,
        proprio: Tensor::rand(-1f32, 1.0, (b, h, cfg.proprio_dim), dev)?,
        proprio_mask: Tensor::ones(cfg.proprio_dim, DType::F32, dev)?,
    };
    let mask = Tensor::ones((b, PROMPT_TOKENS), DType::F32, dev)?;
    let prompt = match cfg.language {
        LanguageInput::Embeddings { dim } => {
            Prompt::Embeddings { embeddings: Tensor::randn(0f32, 1.0, (b, PROMPT_TOKENS, dim), dev)?, mask }
        }
        LanguageInput::Learned { .. } => Prompt::Tokens { ids: Tensor::zeros((b, PROMPT_TOKENS), DType::U32, dev)?, mask },
    };
    Ok((obs, prompt))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

struct Measured {
    params: usize,
    act_s: f64,
    train_step_s: f64,
}

fn measure(cfg: TenmaConfig, batch: usize, reps: usize, dev: &Device) -> Result<Measured> {
    let model = Tenma::new(cfg, dev)?;
    let (obs, prompt) = inputs(&cfg, 1, dev)?;
    model.act(&obs, &prompt)?; // warm-up: allocations, thread pool
    let mut act = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        model.act(&obs, &prompt)?;
        act.push(t.elapsed().as_secs_f64());
    }
    let (obs, prompt) = inputs(&cfg, batch, dev)?;
    let batch_data = Batch {
        obs,
        prompt,
        action: Tensor::rand(-1f32, 1.0, (batch, cfg.action_horizon, cfg.action_dim), dev)?,
        action_pad: Tensor::ones((batch, cfg.action_horizon), DType::F32, dev)?,
        action_mask: None,
    };
    let mut trainer = Trainer::new(model.varmap(), OptimConfig::paper())?;
    trainer.step(&model.loss(&batch_data)?)?; // warm-up
    let mut train = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        trainer.step(&model.loss(&batch_data)?)?;
        train.push(t.elapsed().as_secs_f64());
    }
    Ok(Measured { params: model.num_params(), act_s: median(act), train_step_s: median(train) })
}

pub fn bench(profile: &str, batch: usize, reps: usize) -> Result<()> {
    let dev = Device::Cpu;
    let base = profiles::tenma_config(profile)?;
    let factorized = measure(TenmaConfig { encoder_attention: EncoderAttention::Factorized, ..base }, batch, reps, &dev)?;
    let full = measure(TenmaConfig { encoder_attention: EncoderAttention::Full, ..base }, batch, reps, &dev)?;
    let tokens = match base.vision {
        VisionInput::Tokens { .. } => DINO_TOKENS,
        VisionInput::Patch { patch_size } => (PATCH_IMAGE / patch_size).pow(2),
    };
    println!(
        "policy benchmark: tenma, profile {profile}, d = {}, {} + {} blocks, {CAMERAS} cameras x {tokens} tokens x h = {}, \
         n = {}, {} DDIM steps; {} threads, median of {reps}",
        base.dim,
        base.encoder_layers,
        base.decoder_layers,
        base.obs_horizon,
        base.action_horizon,
        base.sampler.num_inference_steps,
        candle_core::utils::get_num_threads()
    );
    println!("| encoder | trainable params | act latency (s) | act Hz | train step, batch {batch} (s) | train samples/s |");
    println!("|---|---|---|---|---|---|");
    for (name, m) in [("factorized (Joint State-Time)", &factorized), ("full attention", &full)] {
        println!(
            "| {name} | {:.2}M | {:.3} | {:.2} | {:.2} | {:.2} |",
            m.params as f64 / 1e6,
            m.act_s,
            1.0 / m.act_s,
            m.train_step_s,
            batch as f64 / m.train_step_s
        );
    }
    println!(
        "full / factorized: act latency {:.2}x, train step {:.2}x",
        full.act_s / factorized.act_s,
        full.train_step_s / factorized.train_step_s
    );
    Ok(())
}
