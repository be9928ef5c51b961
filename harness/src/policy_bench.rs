//! `tenma info` and `tenma bench policy`: parameter counts, and inference latency and training
//! throughput of Tenma with its factorized encoder against full attention, side by side.
//!
//! Inputs are synthetic tensors of the real shapes: at paper size 4 cameras of DINOv2-S tokens
//! (256 per camera at 224x224, 384 wide) and T5-small prompt embeddings (16 x 512); pixel inputs
//! at the camera size the profile's experiment records (`[demos] image_size`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use policies::inputs::{FrozenEncoder, LanguageInput};
use policies::optim::{OptimConfig, Trainer};
use policies::policy::{Batch, Camera, LoadablePolicy, ObsWindow, Policy, Prompt};
use policies::tenma::{EncoderAttention, Tenma, TenmaConfig, VisionInput};
use rand::SeedableRng;
use rand::rngs::SmallRng;

use crate::experiment::Experiment;
use crate::experiment::model;
use crate::profiles;
use policies::zoo::PolicyConfig;

pub const CAMERAS: usize = 4;
/// DINOv2-S at 224x224 with 14-pixel patches.
const DINO_TOKENS: usize = 256;
const PROMPT_TOKENS: usize = 16;

/// `tenma info`: the policy as the profile's experiment trains it: its resolved model
/// configuration, parameter count and training recipe.
pub fn info(policy: &str, profile: &str) -> Result<()> {
    let exp = Experiment::load(profile)?;
    let cfg = exp.model_config(policy)?;
    let model = cfg.build(&Device::Cpu)?;
    println!("{policy}, profile {profile}:");
    println!("{}", serde_json::to_string_pretty(&model.config_json())?);
    let shared = if exp.config.controlled.is_some() {
        "the controlled comparison's [train], shared by every policy"
    } else {
        "its own"
    };
    println!(
        "training recipe ({shared}):\n{}",
        serde_json::to_string_pretty(&exp.train_config(policy)?)?
    );
    println!(
        "trainable parameters: {} ({:.2}M)",
        model.num_params(),
        model.num_params() as f64 / 1e6
    );
    if let PolicyConfig::Tenma(TenmaConfig { vision: VisionInput::Tokens { .. }, .. }) = cfg {
        println!("plus the frozen image encoder (DINOv2-S: 22M) outside this count");
    }
    if let LanguageInput::Embeddings { dim } = model::language_of(&cfg) {
        let name = if dim == 512 { "T5-small encoder: 35M" } else { "all-MiniLM-L6-v2: 22M" };
        println!("plus the frozen language encoder ({name}) outside this count");
    }
    if let PolicyConfig::Tenma(tenma) = cfg {
        println!("\n{}", projector_growth(tenma)?);
    }
    Ok(())
}

/// Tenma's trainable parameters with the standardizer's one set of embodiment layers against one
/// set per embodiment (`embodiment_projectors`), for 1 to all of the embodiments the harness
/// knows: what each embodiment adds.
pub fn projector_growth(cfg: TenmaConfig) -> Result<String> {
    let params = |k: usize| -> Result<usize> {
        Ok(PolicyConfig::Tenma(TenmaConfig { embodiment_projectors: k, ..cfg })
            .build(&Device::Cpu)?
            .num_params())
    };
    let shared = params(0)?;
    let mut md = String::from(
        "| embodiments | standardizer (shared layers) | per-embodiment projectors | growth |\n|---|---|---|---|\n",
    );
    for k in 1..=crate::train::embodiment::ids().len() {
        let own = params(k)?;
        md += &format!(
            "| {k} | {shared} | {own} | +{} ({:+.1}%) |\n",
            own - shared,
            100.0 * (own - shared) as f64 / shared as f64
        );
    }
    Ok(md)
}

/// The camera side the profile's experiment records its demos at, which pixel inputs have.
fn image_size(profile: &str) -> Result<usize> {
    Ok(Experiment::load(profile)?.config.demos.image_size)
}

/// Tenma's inputs at batch `b`: `tokens` frozen-encoder tokens per camera frame, or pixels.
fn inputs(
    cfg: &TenmaConfig,
    b: usize,
    image: usize,
    tokens: usize,
    dev: &Device,
) -> Result<(ObsWindow, Prompt)> {
    let h = cfg.obs_horizon;
    let camera = || -> Result<Camera> {
        Ok(match cfg.vision {
            VisionInput::Tokens { dim, .. } => {
                Camera::Tokens(Tensor::randn(0f32, 1.0, (b, h, tokens, dim), dev)?)
            }
            VisionInput::Patch { .. } | VisionInput::Stem { .. } => {
                Camera::Pixels(Tensor::rand(0f32, 1.0, (b, h, 3, image, image), dev)?)
            }
        })
    };
    let obs = ObsWindow {
        cameras: (0..CAMERAS).map(|_| camera()).collect::<Result<_>>()?,
        proprio: Tensor::rand(-1f32, 1.0, (b, h, cfg.proprio_dim), dev)?,
        proprio_mask: Tensor::ones(cfg.proprio_dim, DType::F32, dev)?,
        embodiment: None,
    };
    let mask = Tensor::ones((b, PROMPT_TOKENS), DType::F32, dev)?;
    let prompt = match cfg.language {
        LanguageInput::Embeddings { dim } => Prompt::Embeddings {
            embeddings: Tensor::randn(0f32, 1.0, (b, PROMPT_TOKENS, dim), dev)?,
            mask,
        },
        LanguageInput::Learned { .. } => {
            Prompt::Tokens { ids: Tensor::zeros((b, PROMPT_TOKENS), DType::U32, dev)?, mask }
        }
    };
    Ok((obs, prompt))
}

/// Inputs of the real shapes for any policy at batch `b`: frozen-encoder tokens as its
/// encoder makes them from `image` px frames (DINOv2-S: its 224 px count), or pixels; the
/// prompt as its language input takes it.
fn policy_inputs(
    cfg: &PolicyConfig,
    b: usize,
    image: usize,
    dev: &Device,
) -> Result<(ObsWindow, Prompt)> {
    let vision = match (cfg, cfg.token_dim(), cfg.frozen_encoder()) {
        (PolicyConfig::Tenma(c), _, _) => c.vision,
        (_, Some(dim), Some(encoder)) => VisionInput::Tokens { dim, per_camera: None, encoder },
        _ => VisionInput::Patch { patch_size: 1 },
    };
    let tokens = match cfg.frozen_encoder() {
        Some(FrozenEncoder::EfficientnetLite0) => {
            (image / policies::encoders::efficientnet::STRIDE).pow(2)
        }
        _ => DINO_TOKENS,
    };
    let tenma_like = TenmaConfig {
        obs_horizon: cfg.obs_horizon(),
        vision,
        language: model::language_of(cfg),
        proprio_dim: policies::standardizer::NUM_SLOTS,
        ..TenmaConfig::paper()
    };
    inputs(&tenma_like, b, image, tokens, dev)
}

/// `tenma bench policies`: every policy of the zoo as the profile's experiment trains it (its
/// resolved configuration: in a controlled comparison the shared tokens and recipe), side by
/// side in one run: `act` at batch 1 and, unless `act_only`, one training step of the
/// experiment's batch in its shards (loss, backward, AdamW, EMA), each also as a ratio to Tenma's.
pub fn compare(profile: &str, reps: usize, act_only: bool) -> Result<()> {
    let dev = Device::Cpu;
    let exp = Experiment::load(profile)?;
    let image = exp.config.demos.image_size;
    let (batch, shards) = (exp.config.train.batch_size, exp.config.train.shards);
    if !batch.is_multiple_of(shards) {
        bail!("batch {batch} does not split into {shards} equal shards");
    }
    let controlled = exp.config.controlled.map_or(
        "each policy's own image encoder and recipe".to_string(),
        |c| {
            format!(
                "the shared {:?} tokens ({} per camera){}",
                c.encoder,
                c.tokens_per_camera,
                if c.recipe.is_some() { " and recipe" } else { "" }
            )
        },
    );
    println!(
        "policies at profile {profile} as its experiment trains them: {controlled}, {CAMERAS} cameras at {image} px (unless a model is \
         built for another size), act at batch 1, train step at batch {batch} in {shards} shards; {} threads, median of {reps}",
        candle_core::utils::get_num_threads()
    );
    let mut header = "| policy | trainable params | images | act (s) | act / Tenma |".to_string();
    if !act_only {
        header += " train step (s) | samples/s | step / Tenma |";
    }
    println!("{header}\n|{}", "---|".repeat(header.matches('|').count() - 1));
    let mut tenma: Option<(f64, f64)> = None;
    for policy in policies::zoo::POLICIES {
        let cfg = exp.model_config(policy)?;
        let model = cfg.build(&dev)?;
        let image = cfg.image_size().unwrap_or(image);
        let (obs, prompt) = policy_inputs(&cfg, 1, image, &dev)?;
        let act_s = time_median(reps, || model.act(&obs, &prompt).map(|_| ()).map_err(Into::into))?;
        let step_s = if act_only {
            f64::NAN
        } else {
            let parts = (0..shards)
                .map(|_| random_batch(&cfg, batch / shards, image, &dev))
                .collect::<Result<Vec<_>>>()?;
            let mut trainer = Trainer::new(model.varmap(), OptimConfig::paper())?;
            time_median(reps, || {
                let (loss, grads) = trainer.sharded_gradients(shards, |i| {
                    model.loss(&parts[i], &mut SmallRng::seed_from_u64(i as u64))
                })?;
                trainer.apply(grads, loss)?;
                Ok(())
            })?
        };
        let (tenma_act, tenma_step) = *tenma.get_or_insert((act_s, step_s));
        let images =
            if cfg.token_dim().is_some() { "tokens".to_string() } else { format!("{image} px") };
        let mut row = format!(
            "| {policy} | {:.3}M | {images} | {act_s:.4} | {:.2}x |",
            model.num_params() as f64 / 1e6,
            act_s / tenma_act
        );
        if !act_only {
            row += &format!(
                " {step_s:.4} | {:.1} | {:.2}x |",
                batch as f64 / step_s,
                step_s / tenma_step
            );
        }
        println!("{row}");
    }
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median seconds of `reps` calls of `f`, after one untimed warm-up call.
fn time_median(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64());
    }
    Ok(median(times))
}

/// One observation's tokens through the profile's widest linear layer ([rows, d] x [d, out]):
/// candle's own matmul (the `gemm` crate) against the models' (`policies::nn::matmul`, OpenBLAS).
fn matmul_line(rows: usize, d: usize, out: usize, reps: usize, dev: &Device) -> Result<String> {
    let x = Tensor::randn(0f32, 1.0, (rows, d), dev)?;
    let w = Tensor::randn(0f32, 1.0, (out, d), dev)?.t()?;
    let reps = reps.max(5);
    let candle_s = time_median(reps, || x.matmul(&w).map(|_| ()).map_err(Into::into))?;
    let blas_s =
        time_median(reps, || policies::nn::matmul(&x, &w).map(|_| ()).map_err(Into::into))?;
    let gflops = |s: f64| 2.0 * (rows * d * out) as f64 / s / 1e9;
    Ok(format!(
        "matmul [{rows}, {d}] x [{d}, {out}], median of {reps}: candle's (gemm crate) {:.1} GFLOP/s, OpenBLAS {:.1} GFLOP/s: {:.2}x faster",
        gflops(candle_s),
        gflops(blas_s),
        candle_s / blas_s
    ))
}

/// Seconds of one `act` (batch 1) and of one training step (loss, backward, AdamW, EMA) per
/// batch, the step as one pass and, for candle, as `shards` parallel passes over parts of it.
struct Measured {
    params: usize,
    act_s: f64,
    train_step_s: Vec<f64>,
    sharded_step_s: Vec<f64>,
}

/// A random training batch of the real shapes for `cfg`.
fn random_batch(cfg: &PolicyConfig, b: usize, image: usize, dev: &Device) -> Result<Batch> {
    let (obs, prompt) = policy_inputs(cfg, b, image, dev)?;
    let (n, a) = (cfg.action_horizon(), policies::standardizer::NUM_SLOTS);
    Ok(Batch {
        obs,
        prompt,
        action: Tensor::rand(-1f32, 1.0, (b, n, a), dev)?,
        action_pad: Tensor::ones((b, n), DType::F32, dev)?,
        action_mask: None,
        action_history: None,
    })
}

fn measure(
    cfg: TenmaConfig,
    image: usize,
    batches: &[usize],
    shards: usize,
    reps: usize,
    dev: &Device,
) -> Result<Measured> {
    let model = Tenma::new(cfg, dev)?;
    let zoo = PolicyConfig::Tenma(cfg);
    let (obs, prompt) = policy_inputs(&zoo, 1, image, dev)?;
    let act_s = time_median(reps, || model.act(&obs, &prompt).map(|_| ()).map_err(Into::into))?;
    let (mut train_step_s, mut sharded_step_s) = (Vec::new(), Vec::new());
    let rng = &mut SmallRng::seed_from_u64(0);
    for &batch in batches {
        if !batch.is_multiple_of(shards) {
            bail!("batch {batch} does not split into {shards} equal shards (one per thread)");
        }
        let whole = random_batch(&zoo, batch, image, dev)?;
        let mut trainer = Trainer::new(model.varmap(), OptimConfig::paper())?;
        train_step_s.push(time_median(reps, || {
            trainer.step(&model.loss(&whole, rng)?).map(|_| ()).map_err(Into::into)
        })?);
        let parts = (0..shards)
            .map(|_| random_batch(&zoo, batch / shards, image, dev))
            .collect::<Result<Vec<_>>>()?;
        sharded_step_s.push(time_median(reps, || {
            let (loss, grads) = trainer.sharded_gradients(shards, |i| {
                model.loss(&parts[i], &mut SmallRng::seed_from_u64(i as u64))
            })?;
            trainer.apply(grads, loss)?;
            Ok(())
        })?);
    }
    Ok(Measured { params: model.num_params(), act_s, train_step_s, sharded_step_s })
}

/// The same shapes in PyTorch eager (harness/bench/tenma_torch.py), one process per batch size
/// (no batches: one process that times `act` only).
fn measure_torch(
    python: &Path,
    cfg: &TenmaConfig,
    image: usize,
    batches: &[usize],
    reps: usize,
    threads: usize,
) -> Result<Measured> {
    let script = crate::checkout::root()?.join("harness/bench/tenma_torch.py");
    let mut act_s = Vec::new();
    let mut train_step_s = Vec::new();
    let mut params = 0;
    let runs: Vec<Option<usize>> =
        if batches.is_empty() { vec![None] } else { batches.iter().copied().map(Some).collect() };
    for batch in runs {
        let out = Command::new(python)
            .arg(&script)
            .args(["--config", &serde_json::to_string(cfg)?])
            .args(match batch {
                Some(b) => vec!["--batch".to_string(), b.to_string()],
                None => vec!["--act-only".to_string()],
            })
            .args(["--reps", &reps.to_string()])
            .args(["--cameras", &CAMERAS.to_string(), "--tokens", &DINO_TOKENS.to_string()])
            .args(["--image", &image.to_string(), "--prompt-tokens", &PROMPT_TOKENS.to_string()])
            .args(["--threads", &threads.to_string()])
            .output()
            .with_context(|| format!("running {}", python.display()))?;
        if !out.status.success() {
            bail!(
                "{} {} failed: {}",
                python.display(),
                script.display(),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        let v: serde_json::Value =
            serde_json::from_slice(&out.stdout).context("tenma_torch.py output")?;
        let field =
            |k: &str| v[k].as_f64().with_context(|| format!("tenma_torch.py printed no {k}"));
        act_s.push(field("act_s")?);
        if batch.is_some() {
            train_step_s.push(field("train_step_s")?);
        }
        params = field("params")? as usize;
    }
    Ok(Measured { params, act_s: median(act_s), train_step_s, sharded_step_s: vec![] })
}

/// The python for the PyTorch reference: `--torch`, else $TENMA_BENCH_PYTHON, else none.
fn torch_python(arg: Option<PathBuf>) -> Option<PathBuf> {
    arg.or_else(|| std::env::var_os("TENMA_BENCH_PYTHON").map(PathBuf::from))
}

pub fn bench(
    profiles: &[String],
    batches: &[usize],
    reps: usize,
    torch: Option<PathBuf>,
) -> Result<()> {
    let dev = Device::Cpu;
    let threads = candle_core::utils::get_num_threads();
    let torch = torch_python(torch);
    println!(
        "policy benchmark: tenma, {CAMERAS} cameras, h = 2 observation steps, act = encoder + all DDIM steps at batch 1, \
         train step = loss + backward + AdamW + EMA; {threads} threads, median of {reps}"
    );
    match &torch {
        Some(p) => println!(
            "PyTorch eager f32 reference: {} (same shapes, {threads} threads)",
            p.display()
        ),
        None => println!(
            "PyTorch reference: skipped (pass --torch PYTHON or set TENMA_BENCH_PYTHON to a python with torch)"
        ),
    }
    let mut header = "| profile | encoder | trainable params | act (s) | act Hz |".to_string();
    if torch.is_some() {
        header += " act PyTorch (s) | candle / PyTorch |";
    }
    // One part per core, as a profile with `[train] shards` = the core count trains.
    let shards = threads;
    for b in batches {
        header += &format!(" train step b={b} (s) | samples/s | {shards} shards (s) | samples/s |");
        if torch.is_some() {
            header +=
                &format!(" b={b} PyTorch (s) | candle / PyTorch | {shards} shards / PyTorch |");
        }
    }
    let mut rows = Vec::new();
    for profile in profiles {
        let PolicyConfig::Tenma(base) = profiles::policy_config("tenma", profile)? else {
            unreachable!("tenma's config")
        };
        let image = image_size(profile)?;
        let tokens = base.vision.patch_size().map_or(DINO_TOKENS, |p| (image / p).pow(2))
            + base.vision.keypoint_tokens();
        println!(
            "{profile}: d = {}, {} heads, {} + {} blocks, {image} px cameras, {tokens} tokens per camera, n = {}, {} DDIM steps",
            base.dim,
            base.num_heads,
            base.encoder_layers,
            base.decoder_layers,
            base.action_horizon,
            base.sampler.num_inference_steps
        );
        let obs_tokens = CAMERAS * tokens * base.obs_horizon;
        println!(
            "{profile}: {}",
            matmul_line(obs_tokens, base.dim, base.mlp_ratio * base.dim, reps, &dev)?
        );
        let mut per_encoder = Vec::new();
        for (name, attention) in [
            ("factorized", EncoderAttention::Factorized),
            ("full attention", EncoderAttention::Full),
        ] {
            let cfg = TenmaConfig { encoder_attention: attention, ..base };
            let m = measure(cfg, image, batches, shards, reps, &dev)?;
            let t = torch
                .as_deref()
                .map(|p| measure_torch(p, &cfg, image, batches, reps, threads))
                .transpose()?;
            if let Some(t) = &t
                && t.params != m.params
            {
                bail!(
                    "{profile} {name}: the PyTorch model has {} parameters, candle's {}: not the same model",
                    t.params,
                    m.params
                );
            }
            let mut row = format!(
                "| {profile} | {name} | {:.2}M | {:.3} | {:.2} |",
                m.params as f64 / 1e6,
                m.act_s,
                1.0 / m.act_s
            );
            if let Some(t) = &t {
                row += &format!(" {:.3} | {:.2}x |", t.act_s, m.act_s / t.act_s);
            }
            for (i, b) in batches.iter().enumerate() {
                let (one, sharded) = (m.train_step_s[i], m.sharded_step_s[i]);
                row += &format!(
                    " {one:.3} | {:.2} | {sharded:.3} | {:.2} |",
                    *b as f64 / one,
                    *b as f64 / sharded
                );
                if let Some(t) = &t {
                    let py = t.train_step_s[i];
                    row += &format!(" {py:.3} | {:.2}x | {:.2}x |", one / py, sharded / py);
                }
            }
            rows.push(row);
            per_encoder.push(m);
        }
        let (f, full) = (&per_encoder[0], &per_encoder[1]);
        let ratios = |of: &dyn Fn(usize) -> f64| {
            batches
                .iter()
                .enumerate()
                .map(|(i, b)| format!("b={b} {:.2}x", of(i)))
                .collect::<Vec<_>>()
                .join(", ")
        };
        println!("{profile}, full / factorized: act latency {:.2}x", full.act_s / f.act_s);
        if !batches.is_empty() {
            println!(
                "{profile}, full / factorized: train step {}",
                ratios(&|i| full.train_step_s[i] / f.train_step_s[i])
            );
            println!(
                "{profile}, {shards} shards / 1 pass, train step: factorized {}; full attention {}",
                ratios(&|i| f.sharded_step_s[i] / f.train_step_s[i]),
                ratios(&|i| full.sharded_step_s[i] / full.train_step_s[i])
            );
        }
    }
    println!();
    println!("{header}");
    println!("|{}", "---|".repeat(header.matches('|').count() - 1));
    for row in rows {
        println!("{row}");
    }
    Ok(())
}
