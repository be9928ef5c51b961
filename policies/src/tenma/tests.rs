use super::masks::action_obs_timestep;
use rand::SeedableRng;

use super::*;
use crate::inputs::FrozenEncoder;
use crate::optim::{OptimConfig, Trainer};
use crate::policy::{Batch, LoadablePolicy, full_action_pad};
use crate::rng::randn;
use crate::testing::{self, max_diff};

fn tiny(attention: EncoderAttention) -> TenmaConfig {
    TenmaConfig {
        dim: 16,
        num_heads: 2,
        encoder_layers: 1,
        decoder_layers: 1,
        mlp_ratio: 2,
        action_horizon: 4,
        proprio_dim: 6,
        action_dim: 3,
        vision: VisionInput::Patch { patch_size: 4 },
        language: LanguageInput::Learned { vocab_size: 11, dim: 8 },
        encoder_attention: attention,
        timestep_freq_dim: 16,
        ..TenmaConfig::paper()
    }
}

/// Random observations for `b` samples with cameras of the given (H, W).
fn inputs(
    cfg: &TenmaConfig,
    b: usize,
    cams: &[(usize, usize)],
    seed: u64,
) -> Result<(ObsWindow, Prompt)> {
    let dev = Device::Cpu;
    let mut rng = SmallRng::seed_from_u64(seed);
    let t = cfg.obs_horizon;
    let cameras = cams
        .iter()
        .map(|&(h, w)| {
            Ok(Camera::Pixels(
                randn(&mut rng, (b, t, 3, h, w), &dev)?.affine(0.25, 0.5)?.clamp(0f32, 1f32)?,
            ))
        })
        .collect::<Result<_>>()?;
    let proprio = (randn(&mut rng, (b, t, cfg.proprio_dim), &dev)? * 0.5)?;
    let mut mask = vec![1f32; cfg.proprio_dim];
    mask[cfg.proprio_dim - 1] = 0.0;
    let proprio_mask = Tensor::from_vec(mask, cfg.proprio_dim, &dev)?;
    let ids: Vec<u32> = (0..b * 3).map(|i| ((i as u64 * 7 + seed) % 11) as u32).collect();
    let mut pmask = vec![1f32; b * 3];
    pmask[2] = 0.0; // sample 0 has a padded prompt
    let prompt = Prompt::Tokens {
        ids: Tensor::from_vec(ids, (b, 3), &dev)?,
        mask: Tensor::from_vec(pmask, (b, 3), &dev)?,
    };
    Ok((ObsWindow { cameras, proprio, proprio_mask, embodiment: None }, prompt))
}

fn batch(cfg: &TenmaConfig, b: usize, cams: &[(usize, usize)], seed: u64) -> Result<Batch> {
    let (obs, prompt) = inputs(cfg, b, cams, seed)?;
    let mut rng = SmallRng::seed_from_u64(seed + 100);
    let action = (randn(&mut rng, (b, cfg.action_horizon, cfg.action_dim), &Device::Cpu)? * 0.3)?;
    let action_pad = full_action_pad(b, cfg.action_horizon, &Device::Cpu)?;
    Ok(Batch { obs, prompt, action, action_pad, action_mask: None, action_history: None })
}

/// Replaces timestep 1 of every camera and of the proprioception with other values.
fn change_timestep_1(obs: &ObsWindow, other: &ObsWindow) -> Result<ObsWindow> {
    let mix = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
        Ok(Tensor::cat(&[a.narrow(1, 0, 1)?, b.narrow(1, 1, 1)?], 1)?)
    };
    let cameras = obs
        .cameras
        .iter()
        .zip(&other.cameras)
        .map(|(a, b)| match (a, b) {
            (Camera::Pixels(a), Camera::Pixels(b)) => Ok(Camera::Pixels(mix(a, b)?)),
            _ => unreachable!("tests use pixels"),
        })
        .collect::<Result<_>>()?;
    Ok(ObsWindow {
        cameras,
        proprio: mix(&obs.proprio, &other.proprio)?,
        proprio_mask: obs.proprio_mask.clone(),
        embodiment: obs.embodiment,
    })
}

#[test]
fn noise_samples_equal_training_on_repeated_windows() -> Result<()> {
    // K noisy copies per window must be exactly the K = 1 loss on a batch where every window
    // appears K times in a row (same weights, same noise stream), and give the same gradients;
    // with the pooled conditioning too, which is repeated per copy like the keys and values.
    for pooled_condition in [false, true] {
        let cfg = TenmaConfig {
            noise_samples: 3,
            pooled_condition,
            ..tiny(EncoderAttention::Factorized)
        };
        let copies = Tenma::new(cfg, &Device::Cpu)?;
        let plain = Tenma::new(TenmaConfig { noise_samples: 1, ..cfg }, &Device::Cpu)?;
        let b = batch(&cfg, 2, &[(8, 8), (8, 8)], 3)?;
        testing::noise_copies_equal_repeated_windows(&copies, &plain, &b, 3)?;
    }
    Ok(())
}

#[test]
fn a_stem_without_keypoints_serialises_as_before_keypoints_existed() {
    let plain =
        VisionInput::Stem { patch_size: 16, width: 16, keypoints: 0, grid_positions: false };
    let json = serde_json::to_value(plain).unwrap();
    assert_eq!(json, serde_json::json!({ "kind": "stem", "patch_size": 16, "width": 16 }));
    assert_eq!(serde_json::from_value::<VisionInput>(json).unwrap(), plain);
    let with = VisionInput::Stem { patch_size: 16, width: 16, keypoints: 8, grid_positions: false };
    assert_eq!(
        serde_json::from_value::<VisionInput>(serde_json::to_value(with).unwrap()).unwrap(),
        with
    );
}

/// The per-embodiment variant: each embodiment's windows go through its own proprio
/// tokenizer, action embedder and head (named `.k`), so the same window as another
/// embodiment's gives another chunk; each embodiment adds exactly one set's parameters, and
/// a window that names no embodiment, or one past the count, is refused.
#[test]
fn per_embodiment_projectors_route_each_embodiment_through_its_own_layers() -> Result<()> {
    let shared = Tenma::new(tiny(EncoderAttention::Factorized), &Device::Cpu)?;
    let per = |k| {
        Tenma::new(
            TenmaConfig { embodiment_projectors: k, ..tiny(EncoderAttention::Factorized) },
            &Device::Cpu,
        )
    };
    let (one, three) = (per(1)?, per(3)?);
    let set = shared.projectors_params();
    assert_eq!(one.num_params(), shared.num_params());
    assert_eq!(three.num_params(), shared.num_params() + 2 * set);
    let names: Vec<String> = three.varmap().data().lock().unwrap().keys().cloned().collect();
    assert!(
        names.iter().any(|n| n.starts_with("head.2."))
            && !names.iter().any(|n| n.starts_with("head.3")),
        "{names:?}"
    );
    let mut b = batch(&tiny(EncoderAttention::Factorized), 2, &[(8, 8)], 1)?;
    let chunk = |m: &Tenma, obs: &ObsWindow| -> Result<Vec<f32>> {
        m.reseed(5);
        Ok(m.act(obs, &b.prompt)?.flatten_all()?.to_vec1()?)
    };
    b.obs.embodiment = Some(0);
    let first = chunk(&three, &b.obs)?;
    let mut other = b.obs.clone();
    other.embodiment = Some(2);
    assert_ne!(first, chunk(&three, &other)?, "embodiments 0 and 2 share their layers");
    assert_eq!(first, chunk(&three, &b.obs)?);
    for bad in [None, Some(3)] {
        let obs = ObsWindow { embodiment: bad, ..b.obs.clone() };
        let err = three.act(&obs, &b.prompt).unwrap_err().to_string();
        assert!(err.contains("embodiment"), "{err}");
    }
    // The shared model ignores which embodiment a window names.
    let plain = ObsWindow { embodiment: None, ..b.obs.clone() };
    assert_eq!(chunk(&shared, &b.obs)?, chunk(&shared, &plain)?);
    Ok(())
}

#[test]
fn shapes_for_1_2_and_4_cameras() -> Result<()> {
    let stem = |keypoints| TenmaConfig {
        vision: VisionInput::Stem { patch_size: 4, width: 4, keypoints, grid_positions: false },
        ..tiny(EncoderAttention::Factorized)
    };
    for cfg in [tiny(EncoderAttention::Factorized), tiny(EncoderAttention::Full), stem(0), stem(3)]
    {
        let attention = cfg.encoder_attention;
        let model = Tenma::new(cfg, &Device::Cpu)?;
        let extra = cfg.vision.keypoint_tokens();
        for cams in [vec![(8, 8)], vec![(8, 8), (8, 12)], vec![(8, 8); 4]] {
            let b = batch(&cfg, 2, &cams, 1)?;
            let tokens: Vec<usize> = cams.iter().map(|(h, w)| (h / 4) * (w / 4) + extra).collect();
            let enc = model.encode(&b.obs, &b.prompt)?;
            assert_eq!(enc.dims(), &[2, 2, Tenma::tokens_per_timestep(&tokens), 16]);
            let act = model.act(&b.obs, &b.prompt)?;
            assert_eq!(act.dims(), &[2, 4, 3]);
            let loss = model.loss(&b, &mut SmallRng::seed_from_u64(0))?.to_scalar::<f32>()?;
            assert!(
                loss.is_finite() && loss > 0.0,
                "{attention:?} {} cameras: loss {loss}",
                cams.len()
            );
        }
    }
    Ok(())
}

#[test]
fn precomputed_tokens_embeddings_and_per_sample_masks() -> Result<()> {
    let cfg = TenmaConfig {
        vision: VisionInput::Tokens {
            dim: 12,
            per_camera: None,
            encoder: FrozenEncoder::Dinov2Small,
        },
        language: LanguageInput::Embeddings { dim: 6 },
        ..tiny(EncoderAttention::Factorized)
    };
    let model = Tenma::new(cfg, &Device::Cpu)?;
    let dev = Device::Cpu;
    let mut rng = SmallRng::seed_from_u64(8);
    let cameras = vec![
        Camera::Tokens(randn(&mut rng, (2, 2, 5, 12), &dev)?),
        Camera::Tokens(randn(&mut rng, (2, 2, 3, 12), &dev)?),
    ];
    let masks = Tensor::new(&[[1f32, 1., 1., 0., 0., 0.], [1., 1., 1., 1., 1., 1.]], &dev)?;
    let obs = ObsWindow {
        cameras,
        proprio: randn(&mut rng, (2, 2, 6), &dev)?,
        proprio_mask: masks,
        embodiment: None,
    };
    let prompt = Prompt::Embeddings {
        embeddings: randn(&mut rng, (2, 4, 6), &dev)?,
        mask: Tensor::ones((2, 4), DType::F32, &dev)?,
    };
    assert_eq!(
        model.encode(&obs, &prompt)?.dims(),
        &[2, 2, Tenma::tokens_per_timestep(&[5, 3]), 16]
    );
    assert_eq!(model.act(&obs, &prompt)?.dims(), &[2, 4, 3]);
    let action_mask = Some(Tensor::new(&[[1f32, 0., 1.], [1., 1., 1.]], &dev)?);
    let action = randn(&mut rng, (2, 4, 3), &dev)?;
    let batch = Batch {
        obs: obs.clone(),
        prompt: prompt.clone(),
        action,
        action_pad: full_action_pad(2, 4, &dev)?,
        action_mask,
        action_history: None,
    };
    assert!(model.loss(&batch, &mut SmallRng::seed_from_u64(0))?.to_scalar::<f32>()?.is_finite());
    // Inputs that do not match the configuration are refused with a reason.
    let (pixels, _) = inputs(&tiny(EncoderAttention::Factorized), 2, &[(8, 8)], 0)?;
    let m = model
        .encode(&ObsWindow { cameras: pixels.cameras, ..obs.clone() }, &prompt)
        .err()
        .unwrap()
        .to_string();
    assert!(m.contains("pixels") && m.contains("Tokens"), "{m}");
    let bad =
        ObsWindow { proprio_mask: Tensor::ones(5, DType::F32, &dev)?, embodiment: None, ..obs };
    assert!(model.encode(&bad, &prompt).err().unwrap().to_string().contains("proprio mask"));
    Ok(())
}

#[test]
fn encoder_is_causal_in_time() -> Result<()> {
    for attention in [EncoderAttention::Factorized, EncoderAttention::Full] {
        let cfg = TenmaConfig { encoder_layers: 2, ..tiny(attention) };
        let model = Tenma::new(cfg, &Device::Cpu)?;
        let cams = [(8, 8), (4, 8)];
        let (obs, prompt) = inputs(&cfg, 2, &cams, 3)?;
        let (other, _) = inputs(&cfg, 2, &cams, 4)?;
        let changed = change_timestep_1(&obs, &other)?;
        let (a, b) = (model.encode(&obs, &prompt)?, model.encode(&changed, &prompt)?);
        let past = max_diff(&a.narrow(1, 0, 1)?, &b.narrow(1, 0, 1)?);
        let present = max_diff(&a.narrow(1, 1, 1)?, &b.narrow(1, 1, 1)?);
        assert!(past < 1e-6, "{attention:?}: a later timestep changed an earlier output by {past}");
        assert!(present > 1e-3, "{attention:?}: the changed timestep did not change ({present})");
    }
    Ok(())
}

#[test]
fn decoder_cross_attention_sees_only_its_timestep() -> Result<()> {
    assert_eq!(
        (0..16).map(|j| action_obs_timestep(ObsAlignment::Chunked, j, 16, 2)).sum::<usize>(),
        8
    );
    assert_eq!(action_obs_timestep(ObsAlignment::Chunked, 7, 16, 2), 0);
    assert_eq!(action_obs_timestep(ObsAlignment::Chunked, 8, 16, 2), 1);
    for (alignment, sees) in
        [(ObsAlignment::Chunked, [0, 0, 1, 1]), (ObsAlignment::Latest, [1, 1, 1, 1])]
    {
        let cfg = TenmaConfig { obs_alignment: alignment, ..tiny(EncoderAttention::Factorized) };
        let model = Tenma::new(cfg, &Device::Cpu)?;
        let s = 3;
        let mut rng = SmallRng::seed_from_u64(5);
        let dev = Device::Cpu;
        let x = randn(&mut rng, (1, 4, 16), &dev)?;
        let ctx = randn(&mut rng, (1, 2 * s, 16), &dev)?;
        let mask = alignment_mask(&cfg, s, &dev)?;
        let cross = &model.decoder[0].cross;
        let base = cross.forward(&x, Some(&ctx), Some(&mask))?;
        for changed_t in 0..2 {
            let noise = randn(&mut rng, (1, s, 16), &dev)?;
            let parts = (0..2)
                .map(|t| if t == changed_t { Ok(noise.clone()) } else { ctx.narrow(1, t * s, s) });
            let ctx2 = Tensor::cat(&parts.collect::<candle_core::Result<Vec<_>>>()?, 1)?;
            let out = cross.forward(&x, Some(&ctx2), Some(&mask))?;
            for (j, &tau) in sees.iter().enumerate() {
                let d = max_diff(&base.narrow(1, j, 1)?, &out.narrow(1, j, 1)?);
                if tau == changed_t {
                    assert!(d > 1e-4, "{alignment:?}: action {j} ignores its timestep {tau}");
                } else {
                    assert!(d < 1e-6, "{alignment:?}: action {j} saw timestep {changed_t} ({d})");
                }
            }
        }
    }
    Ok(())
}

#[test]
fn every_variable_receives_a_gradient() -> Result<()> {
    let stem = VisionInput::Stem { patch_size: 4, width: 4, keypoints: 3, grid_positions: false };
    for (attention, vision, pooled_condition) in [
        (EncoderAttention::Factorized, tiny(EncoderAttention::Factorized).vision, false),
        (EncoderAttention::Full, tiny(EncoderAttention::Full).vision, false),
        (EncoderAttention::Factorized, stem, true),
    ] {
        let cfg = TenmaConfig {
            encoder_layers: 2,
            decoder_layers: 2,
            vision,
            pooled_condition,
            ..tiny(attention)
        };
        let model = Tenma::new(cfg, &Device::Cpu)?;
        let b = batch(&cfg, 3, &[(8, 8), (4, 4)], 7)?;
        testing::every_variable_learns(&model, &b)?;
        let vars = model.varmap().data().lock().unwrap();
        assert!(vars.len() > 50, "{} variables", vars.len());
        let stem_vars = vars.keys().filter(|k| k.starts_with("vision_stem.")).count();
        // Two merge steps (linear weight and bias, norm weight) and the keypoint logits.
        assert_eq!(stem_vars, if vision == stem { 8 } else { 0 }, "{vision:?}: stem variables");
        let keypoint_vars = vars.keys().filter(|k| k.starts_with("keypoint_tokenizer.")).count();
        assert_eq!(keypoint_vars > 0, vision == stem, "{vision:?}: keypoint tokenizer variables");
        let pooled_vars = vars.keys().filter(|k| k.starts_with("pooled_condition.")).count();
        assert_eq!(pooled_vars, if pooled_condition { 4 } else { 0 }, "pooled condition variables");
    }
    Ok(())
}

#[test]
fn gradients_match_finite_differences() -> Result<()> {
    let cfg = tiny(EncoderAttention::Factorized);
    let model = Tenma::new(cfg, &Device::Cpu)?;
    let b = batch(&cfg, 2, &[(8, 8)], 4)?;
    let opt = OptimConfig { lr: 1e-2, warmup_steps: 0, ema_decay: None, ..OptimConfig::paper() };
    Trainer::new(model.varmap(), opt)?.step(&model.loss(&b, &mut SmallRng::seed_from_u64(0))?)?; // open the AdaLN-zero gates
    let noise = || SmallRng::seed_from_u64(1); // the same timesteps and noise every time
    let loss =
        |m: &Tenma| -> Result<f64> { Ok(m.loss(&b, &mut noise())?.to_scalar::<f32>()? as f64) };
    let grads = model.loss(&b, &mut noise())?.backward()?;
    let vars = model.varmap().data().lock().unwrap().clone();
    for name in [
        "encoder.0.temporal.attn.q.weight",
        "encoder.0.state.attn.k_norm.weight",
        "encoder.0.language.attn.v.weight",
        "decoder.0.ada.weight",
        "decoder.0.cross.attn.k.weight",
        "modality_token",
        "vision_tokenizer.norm.weight",
        "language_embedding.weight",
        "timestep_embedder.fc1.weight",
        "head.fc2.bias",
    ] {
        let var = &vars[name];
        let g = grads.get(var.as_tensor()).unwrap().flatten_all()?.to_vec1::<f32>()?;
        let i = (0..g.len()).max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs())).unwrap();
        let orig = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        let h = 1e-2f32;
        let at = |delta: f32| -> Result<f64> {
            let mut v = orig.clone();
            v[i] += delta;
            var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu)?)?;
            loss(&model)
        };
        let fd = (at(h)? - at(-h)?) / (2.0 * h as f64);
        at(0.0)?;
        let an = g[i] as f64;
        assert!(
            (fd - an).abs() <= 0.01 * an.abs() + 1e-4,
            "{name}[{i}]: backward {an}, finite difference {fd}"
        );
    }
    Ok(())
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("tenma-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn save_and_load_give_identical_outputs() -> Result<()> {
    let cfg = tiny(EncoderAttention::Factorized);
    let dev = Device::Cpu;
    let model = Tenma::new(cfg, &dev)?;
    // Move the weights away from the seeded init so a silently fresh model would differ.
    let b = batch(&cfg, 2, &[(8, 8)], 2)?;
    let mut trainer = Trainer::new(
        model.varmap(),
        OptimConfig { lr: 1e-2, warmup_steps: 0, ..OptimConfig::paper() },
    )?;
    let rng = &mut SmallRng::seed_from_u64(0);
    for _ in 0..3 {
        trainer.step(&model.loss(&b, rng)?)?;
    }
    let dir = temp_dir("roundtrip");
    model.save(&dir)?;
    let loaded = Tenma::load(&dir, &dev)?;
    // The harness holds policies as trait objects.
    let boxed: Box<dyn Policy> = Box::new(Tenma::load(&dir, &dev)?);
    assert_eq!(boxed.kind(), "tenma");
    assert_eq!(boxed.config_json(), model.config_json());
    assert_eq!(loaded.config(), model.config());
    assert_eq!(loaded.num_params(), model.num_params());
    let fresh = Tenma::new(cfg, &dev)?;
    let t = Tensor::new(&[500f32, 3.0], &dev)?;
    let x = (b.action.clone() * 2.0)?;
    let out = |m: &Tenma| {
        m.denoise(
            &m.context(&m.encode(&b.obs, &b.prompt).unwrap(), b.obs.embodiment).unwrap(),
            &x,
            &t,
        )
        .unwrap()
    };
    assert_eq!(max_diff(&out(&model), &out(&loaded)), 0.0);
    assert!(max_diff(&out(&model), &out(&fresh)) > 1e-4, "training did not change the weights");
    model.reseed(9);
    loaded.reseed(9);
    assert_eq!(max_diff(&model.act(&b.obs, &b.prompt)?, &loaded.act(&b.obs, &b.prompt)?), 0.0);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

#[test]
fn mismatched_checkpoints_are_refused() -> Result<()> {
    let cfg = tiny(EncoderAttention::Factorized);
    let dev = Device::Cpu;
    let dir = temp_dir("mismatch");
    Tenma::new(cfg, &dev)?.save(&dir)?;
    let write_cfg = |c: &TenmaConfig| {
        let doc = serde_json::json!({ "policy": "tenma", "config": c });
        std::fs::write(dir.join("config.json"), doc.to_string()).unwrap();
    };
    let msg = |r: Result<Tenma>| r.err().expect("load must fail").to_string();

    let other = TenmaConfig { decoder_layers: 2, ..cfg };
    let m = msg(Tenma::load_expecting(&dir, &dev, &other));
    assert!(m.contains("config.json") && m.contains("differs"), "{m}");

    write_cfg(&TenmaConfig { dim: 32, num_heads: 2, ..cfg });
    let m = msg(Tenma::load(&dir, &dev));
    assert!(
        m.contains("model.safetensors") && m.contains("shape") && m.contains("expects [32"),
        "{m}"
    );

    write_cfg(&other);
    let m = msg(Tenma::load(&dir, &dev));
    assert!(
        m.contains("model.safetensors") && m.contains("decoder.1.") && m.contains("missing"),
        "{m}"
    );

    write_cfg(&TenmaConfig { decoder_layers: 0, ..cfg });
    let m = msg(Tenma::load(&dir, &dev));
    assert!(m.contains("decoder.0.") && m.contains("not part of the model"), "{m}");

    std::fs::write(dir.join("config.json"), r#"{"policy": "dit", "config": {}}"#).unwrap();
    assert!(msg(Tenma::load(&dir, &dev)).contains("\"dit\""));

    write_cfg(&cfg);
    std::fs::remove_file(dir.join("model.safetensors")).unwrap();
    let m = msg(Tenma::load(&dir, &dev));
    assert!(m.contains("model.safetensors") && m.contains("not found"), "{m}");
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
