use super::*;
use crate::experiment::model::language_of;
use crate::train::checkpoint::latest;
use policies::inputs::FrozenEncoder;
use policies::tenma::TenmaConfig;
use policies::tenma::VisionInput;
use tasks::task::{TaskName, Variant};

#[test]
fn a_cosine_schedule_reaches_zero_at_the_configured_steps() -> Result<()> {
    let mut exp = Experiment::load("smoke")?;
    let t = &mut exp.config.train;
    (t.lr_schedule, t.steps, t.warmup_steps) = (LrSchedule::Cosine, 110, 10);
    let (lr, optim) = (t.lr, optim_config(&exp));
    assert_eq!(optim.lr_at(9), lr);
    assert!((optim.lr_at(60) - lr / 2.0).abs() < 1e-12, "{}", optim.lr_at(60));
    assert!(optim.lr_at(110) < 1e-15);
    exp.config.train.lr_schedule = LrSchedule::Constant;
    assert_eq!(optim_config(&exp).lr_at(110), lr);
    Ok(())
}

#[test]
fn the_hash_ignores_the_run_length_but_not_the_scene() -> Result<()> {
    let mut exp = Experiment::load("smoke")?;
    let model = exp.policy_config("tenma")?;
    let base = config_hash(&exp, "tenma", &model);
    // Smoke's schedule is constant; a cosine one ends at train.steps, so there the length is
    // part of the schedule.
    exp.config.train.steps += 100;
    assert_eq!(config_hash(&exp, "tenma", &model), base, "a longer run resumes");
    exp.config.demos.reset_joint_noise = 0.03;
    let reset = config_hash(&exp, "tenma", &model);
    assert_ne!(reset, base, "demos from another reset do not");
    let mut cam = tasks::SceneParams::default().high_camera;
    cam.fovy /= 2.0;
    exp.config.demos.high_camera = Some(cam);
    assert_ne!(config_hash(&exp, "tenma", &model), reset, "nor demos seen through another camera");
    Ok(())
}

#[test]
fn the_hash_covers_the_image_augmentation_when_on() -> Result<()> {
    use crate::experiment::config::ImageAugmentConfig;
    let mut exp = Experiment::load("smoke")?;
    let model = exp.policy_config("tenma")?;
    exp.config.train.image_augment = ImageAugmentConfig::default();
    let off = config_hash(&exp, "tenma", &model);
    // Ranges without copies do nothing, so runs from before the option still resume.
    exp.config.train.image_augment.brightness = 0.2;
    assert_eq!(config_hash(&exp, "tenma", &model), off);
    exp.config.train.image_augment.copies = 1;
    let on = config_hash(&exp, "tenma", &model);
    assert_ne!(on, off);
    exp.config.train.image_augment.hue = 0.1;
    assert_ne!(config_hash(&exp, "tenma", &model), on, "another range, another run");
    exp.config.train.image_augment.hue = 0.0;
    exp.config.train.image_augment.copies = 2;
    assert_ne!(config_hash(&exp, "tenma", &model), on, "more copies, another run");
    Ok(())
}

/// A step's windows and their copies follow from (seed, step) alone; with the augmentation off
/// they are the windows drawn before it existed.
#[test]
fn a_windows_copy_follows_the_seed_and_step() -> Result<()> {
    use crate::train::dataset::tests::synthetic;
    use policies::standardizer::StatsScope;
    let records = vec![synthetic(TaskName::PickCup, 0, 30, 8), synthetic(TaskName::Pour, 1, 30, 8)];
    let data = Dataset::from_records(records, StatsScope::Embodiment)?;
    let mut t = TrainConfig { batch_size: 64, ..Default::default() };
    t.image_augment.copies = 3;
    let draw = |t: &TrainConfig, seed: u64, step: usize| {
        step_samples(&data, t, &mut SmallRng::seed_from_u64(step_seed(seed, step)))
    };
    let copies = |s: &[Sample]| s.iter().map(|s| s.copy).collect::<Vec<_>>();
    let step5 = draw(&t, 0, 5);
    assert_eq!(draw(&t, 0, 5), step5);
    assert_ne!(copies(&draw(&t, 0, 6)), copies(&step5), "steps 5 and 6 drew the same copies");
    assert_ne!(copies(&draw(&t, 1, 5)), copies(&step5), "seeds 0 and 1 drew the same copies");
    let seen: std::collections::BTreeSet<usize> = copies(&step5).into_iter().collect();
    assert_eq!(seen, (0..=3).collect(), "each of the recorded images and copies 1..=3");
    t.image_augment.copies = 0;
    let plain = data.sample(&mut SmallRng::seed_from_u64(step_seed(0, 5)), 64, 0.0);
    assert_eq!(draw(&t, 0, 5), plain);
    assert!(plain.iter().all(|s| s.copy == 0));
    // The windows are those the augmentation draws copies for.
    assert!(plain.iter().zip(&step5).all(|(a, b)| (a.window, a.prompt) == (b.window, b.prompt)));
    Ok(())
}

#[test]
fn divergence_names_the_step() {
    assert!(finite(3, "the loss", 0.5).is_ok());
    let msg = finite(17, "the loss", f32::NAN).unwrap_err().to_string();
    assert!(msg.contains("NaN at step 17"), "{msg}");
    assert!(
        finite(2, "the gradient norm", f32::INFINITY)
            .unwrap_err()
            .to_string()
            .contains("inf at step 2")
    );
}

/// The controlled comparison: every policy, configured by the experiment, takes the same
/// pooled frozen-encoder tokens in place of its own image encoder, and trains on them.
#[test]
fn controlled_policies_see_only_the_shared_tokens() -> Result<()> {
    use crate::experiment::config::ControlledConfig;
    use candle_core::Tensor;
    use policies::policy::{Batch, Camera, ObsWindow};
    use policies::standardizer::NUM_SLOTS;
    let mut exp = Experiment::load("smoke")?;
    let dev = Device::Cpu;
    for name in policies::zoo::POLICIES {
        let own = crate::profiles::policy_config(name, "smoke")?;
        assert_eq!((own.token_dim(), own.frozen_encoder()), (None, None), "{name}");
        // Every policy gets the encoder the experiment names, DINOv2-S unless it names one.
        for (encoder, dim) in
            [(FrozenEncoder::Dinov2Small, 384), (FrozenEncoder::EfficientnetLite0, 112)]
        {
            exp.config.controlled =
                Some(ControlledConfig { tokens_per_camera: 2, encoder, recipe: None });
            let cfg = exp.model_config(name)?;
            assert_eq!(
                (cfg.token_dim(), cfg.frozen_encoder()),
                (Some(dim), Some(encoder)),
                "{name}"
            );
        }
        // Shared tokens 6 wide, 4 per frame (a 2x2 grid) pooled to 1, for the four cameras.
        let cfg = own.with_controlled_vision(FrozenEncoder::Dinov2Small, 6, 1).with_seed(1);
        let model = cfg.build(&dev)?;
        let names: Vec<String> = model.varmap().data().lock().unwrap().keys().cloned().collect();
        assert!(
            !names.iter().any(|n| ["backbone", "stem", "conv", "vision_proj", "pool.", "layer1"]
                .iter()
                .any(|k| n.contains(k))),
            "{name} kept image-encoder weights: {names:?}"
        );
        let (b, h, n) = (2, cfg.obs_horizon(), cfg.action_horizon());
        let tokens = || Tensor::randn(0f32, 1.0, (b, h, 4, 6), &dev);
        let obs = ObsWindow {
            cameras: (0..4).map(|_| Ok(Camera::Tokens(tokens()?))).collect::<Result<_>>()?,
            proprio: Tensor::randn(0f32, 1.0, (b, h, NUM_SLOTS), &dev)?,
            proprio_mask: Tensor::ones(NUM_SLOTS, candle_core::DType::F32, &dev)?,
            embodiment: None,
        };
        let prompt = PromptEncoder::for_model(language_of(&cfg), &dev)?
            .encode(&["pick up the cup", "pour the beans"], &dev)?;
        let batch = Batch {
            obs,
            prompt,
            action: Tensor::randn(0f32, 1.0, (b, n, NUM_SLOTS), &dev)?,
            action_pad: Tensor::ones((b, n), candle_core::DType::F32, &dev)?,
            action_mask: None,
            action_history: None,
        };
        let loss = model.loss(&batch, &mut SmallRng::seed_from_u64(3))?;
        let grads = loss.backward()?;
        let vars = model.varmap().data().lock().unwrap();
        let missing: Vec<&String> = vars
            .iter()
            .filter(|(_, v)| grads.get(v.as_tensor()).is_none())
            .map(|(k, _)| k)
            .collect();
        assert!(missing.is_empty(), "{name}: no gradient for {missing:?}");
        drop(vars);
        assert_eq!(model.act(&batch.obs, &batch.prompt)?.dims(), &[b, n, NUM_SLOTS], "{name}");
        // Pixels are refused, naming what the model expects.
        let px = Camera::Pixels(Tensor::zeros((b, h, 3, 32, 32), candle_core::DType::F32, &dev)?);
        let pixels = ObsWindow { cameras: vec![px; 4], ..batch.obs.clone() };
        assert!(model.act(&pixels, &batch.prompt).is_err(), "{name} took pixels");
    }
    Ok(())
}

/// A policy on frozen-encoder tokens: training fills the cache once and reuses it, the
/// checkpoint names the encoder, and the policy acts from live frames through the same
/// encoder, encoding only the frames it plans from.
#[test]
fn trains_on_cached_tokens_and_acts_through_the_encoder() -> Result<()> {
    use crate::eval::controller::PolicyController;
    use crate::features::tests::PoolEncoder;
    use std::sync::atomic::Ordering;
    let root = std::env::temp_dir().join(format!("tenma-train-tokens-{}", std::process::id()));
    let (demos, exp) = pick_cup_smoke(&root)?;
    let PolicyConfig::Tenma(base) = exp.model_config("tenma")? else { unreachable!("tenma") };
    let cfg = PolicyConfig::Tenma(TenmaConfig {
        vision: VisionInput::Tokens {
            dim: 3,
            per_camera: None,
            encoder: FrozenEncoder::Dinov2Small,
        },
        ..base
    });
    let encoder = PoolEncoder::new(1.0);
    // One augmented copy of every frame, encoded and cached beside it.
    let mut exp = exp;
    exp.config.train.image_augment = crate::experiment::config::ImageAugmentConfig {
        copies: 1,
        brightness: 0.3,
        erase_prob: 0.5,
        ..Default::default()
    };
    let frames: usize = std::fs::read_dir(&demos)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .map(|p| crate::episodes::read_episode(&p).map(|r| r.frames.len()))
        .sum::<Result<usize>>()?;

    let run = root.join("run");
    let model = Model { config: &cfg, encoder: Some(&encoder) };
    train_with(&exp, "tenma", model, &demos, &run, Some(2), Stage::Scratch)?;
    let calls = encoder.calls.load(Ordering::SeqCst);
    assert!(
        calls > 0 && calls <= 2 * ((frames * 4).div_ceil(32) + 2),
        "{calls} encoder calls for {frames} frames and their copies"
    );
    let episodes = std::fs::read_dir(&demos)?
        .filter(|e| e.as_ref().is_ok_and(|e| e.path().extension().is_some_and(|x| x == "mcap")))
        .count();
    let cached = crate::features::tests::walk(&demos.join(features::DIR));
    assert_eq!(cached.len(), 2 * episodes, "recorded and augmented tokens: {cached:?}");
    assert_eq!(EncoderSpec::read(&run.join("final"))?.as_ref(), Some(encoder.spec()));
    // A second run reads the cache instead of encoding again.
    train_with(&exp, "tenma", model, &demos, &root.join("again"), Some(1), Stage::Scratch)?;
    assert_eq!(encoder.calls.load(Ordering::SeqCst), calls, "the cache was not reused");
    // Resuming with another encoder's tokens is refused.
    let other = PoolEncoder::new(2.0);
    let err = train_with(
        &exp,
        "tenma",
        Model { encoder: Some(&other), ..model },
        &demos,
        &run,
        Some(3),
        Stage::Scratch,
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("encoded differently"), "{err:#}");

    let model = cfg.load(&run.join("final"), &Device::Cpu)?;
    let stats = checkpoint::read(&run.join("final"))?
        .standardizer
        .for_task(crate::train::embodiment::EMBODIMENT, TaskName::PickCup.name())?
        .clone();
    let prompts = PromptEncoder::for_model(language_of(&cfg), &Device::Cpu)?;
    let execute = exp.config.eval.execute_steps;
    let mut ctl = PolicyController::new(
        model.as_ref(),
        &stats,
        &prompts,
        Some(&encoder),
        cfg.obs_horizon(),
        execute,
    );
    let env_cfg = tasks::EnvConfig::with_image_size(32);
    let mut env = tasks::task::TaskEnv::new(
        TaskName::PickCup,
        Variant::InDistribution,
        env_cfg,
        tasks::task::Catalog::builtin(),
    )?;
    let before = encoder.calls.load(Ordering::SeqCst);
    let ended = crate::eval::rollout(&mut env, &mut ctl, 7, None)?;
    let (_, replans) = crate::eval::controller::Controller::inference(&ctl);
    let encoded = encoder.calls.load(Ordering::SeqCst) - before;
    assert!(
        ended.steps > execute && replans == ended.steps.div_ceil(execute),
        "{} steps, {replans} chunks",
        ended.steps
    );
    assert!(
        encoded >= replans && encoded <= replans * cfg.obs_horizon(),
        "{encoded} frames encoded for {replans} chunks"
    );
    std::fs::remove_dir_all(&root)?;
    Ok(())
}

/// Real expert demonstrations, a few smoke steps, a checkpoint, and resumes that do not redo
/// finished steps.
/// Two recorded pick_cup demos at 32 px in `root/demos`, and the smoke experiment narrowed
/// to them with batches of 4, its policies on their own pixel encoders (the frozen-token
/// path has its own test below).
fn pick_cup_smoke(root: &Path) -> Result<(PathBuf, Experiment)> {
    let _ = std::fs::remove_dir_all(root);
    let demos = root.join("demos");
    crate::demos::run(
        TaskName::PickCup,
        Variant::InDistribution,
        2,
        0,
        &tasks::EnvConfig::with_image_size(32),
        &demos,
        &crate::workers::Recorder::InProcess,
    )?;
    let mut exp = Experiment::load("smoke")?;
    exp.config.controlled = None;
    exp.config.tasks = vec![TaskName::PickCup];
    exp.config.demos.image_size = 32;
    exp.config.train.batch_size = 4;
    Ok((demos, exp))
}

#[test]
fn trains_checkpoints_and_resumes() -> Result<()> {
    let root = std::env::temp_dir().join(format!("tenma-train-{}", std::process::id()));
    let (demos, mut exp) = pick_cup_smoke(&root)?;
    let out = root.join("run");
    exp.config.train.checkpoint_every = 2;

    let first = train(&exp, "tenma", &demos, &out, Some(3), Stage::Scratch)?;
    assert_eq!((first.start_step, first.log.len()), (0, 3));
    assert!(first.log.iter().all(|r| r.loss.is_finite() && r.grad_norm.is_finite()));
    for dir in [checkpoint::step_dir(&out, 2), checkpoint::step_dir(&out, 3), out.join("final")] {
        for f in [
            "config.json",
            "model.safetensors",
            "live.safetensors",
            "optimizer.safetensors",
            "standardizer.json",
            "language.json",
            "train_state.json",
        ] {
            assert!(dir.join(f).is_file(), "{}", dir.join(f).display());
        }
    }
    let cfg = exp.model_config("tenma")?;
    let reloaded = cfg.load(&out.join("final"), &Device::Cpu)?;
    assert_eq!(reloaded.num_params(), cfg.build(&Device::Cpu)?.num_params());
    assert!(first.fit.mse.is_finite() && first.fit.zero_mse > 0.0, "{:?}", first.fit);

    // Longer: resumes at 3 and adds steps 4 and 5 only.
    let more = train(&exp, "tenma", &demos, &out, Some(5), Stage::Scratch)?;
    assert_eq!(more.start_step, 3);
    let steps: Vec<usize> =
        checkpoint::read_log(&out.join("train_log.csv"))?.iter().map(|r| r.step).collect();
    assert_eq!(steps, vec![1, 2, 3, 4, 5]);
    let key = |r: &LogRow| (r.step, r.loss, r.grad_norm, r.lr);
    assert!(
        first.log.iter().map(key).eq(more.log[..3].iter().map(key)),
        "earlier rows kept as they were"
    );
    assert_eq!(latest(&out)?.map(|(s, _)| s), Some(5));

    // A run killed after step 4's checkpoint restarts there; a finished one does nothing.
    std::fs::remove_dir_all(checkpoint::step_dir(&out, 5))?;
    std::fs::remove_dir_all(out.join("final"))?;
    let again = train(&exp, "tenma", &demos, &out, Some(5), Stage::Scratch)?;
    assert_eq!((again.start_step, again.log.len()), (4, 5));
    let state = checkpoint::read(&out.join("final"))?.state;
    assert_eq!((state.step, state.resumed_at.clone()), (5, vec![3, 4]));
    let done = train(&exp, "tenma", &demos, &out, Some(5), Stage::Scratch)?;
    assert_eq!((done.start_step, done.log.len()), (5, 5));

    // The interrupted-and-resumed run took the very steps of an uninterrupted one.
    let straight = train(&exp, "tenma", &demos, &root.join("straight"), Some(5), Stage::Scratch)?;
    assert!(
        straight
            .log
            .iter()
            .map(key)
            .eq(checkpoint::read_log(&out.join("train_log.csv"))?.iter().map(key)),
        "resumed != straight"
    );

    // Another schedule is refused rather than mixed into this run.
    exp.config.train.lr *= 2.0;
    let err = train(&exp, "tenma", &demos, &out, Some(6), Stage::Scratch).unwrap_err();
    assert!(format!("{err:#}").contains("another configuration"), "{err:#}");
    std::fs::remove_dir_all(&root)?;
    Ok(())
}
/// The curriculum: pretraining on a recorded corpus of every embodiment, then a fine-tune
/// that starts from the pretrained EMA weights exactly (a run from scratch starts
/// elsewhere), refusing a pretrained model of another configuration.
#[test]
fn pretrains_on_the_corpus_then_fine_tunes_from_it() -> Result<()> {
    use crate::experiment::config::PretrainingConfig;
    let root = std::env::temp_dir().join(format!("tenma-curriculum-{}", std::process::id()));
    let (demos, mut exp) = pick_cup_smoke(&root)?;
    let corpus = root.join("corpus");
    let recorded =
        crate::pretraining::run(1, 0, 32, &corpus, &crate::workers::Recorder::InProcess)?;
    // At full rate from the first step, so that pretraining moves the weights well away from
    // their initialisation (which a run from scratch shares).
    exp.config.train.warmup_steps = 0;
    exp.config.pretraining =
        Some(PretrainingConfig { episodes: 1, steps: 4, ..Default::default() });

    let pre = train(
        &exp.pretraining_stage().unwrap(),
        "tenma",
        &corpus,
        &root.join("pre"),
        None,
        Stage::Pretrain,
    )?;
    assert_eq!((pre.start_step, pre.steps), (0, 4));
    let stats = checkpoint::read(&pre.final_dir)?.standardizer;
    for (robot, _, _) in &recorded {
        stats.get(robot.id())?;
    }
    // Zero steps: the final weights are those training starts from.
    let ft = train(
        &exp,
        "tenma",
        &demos,
        &root.join("ft"),
        Some(0),
        Stage::FineTune { from: &pre.final_dir },
    )?;
    let scratch = train(&exp, "tenma", &demos, &root.join("scratch"), Some(0), Stage::Scratch)?;
    let weights =
        |dir: &Path| candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu);
    let (pre_w, ft_w, scratch_w) =
        (weights(&pre.final_dir)?, weights(&ft.final_dir)?, weights(&scratch.final_dir)?);
    let dist = |a: &std::collections::HashMap<String, candle_core::Tensor>| -> Result<f32> {
        let mut sum = 0f32;
        for (name, t) in &pre_w {
            sum += (t - &a[name])?.sqr()?.sum_all()?.to_scalar::<f32>()?;
        }
        Ok(sum.sqrt())
    };
    let (near, far) = (dist(&ft_w)?, dist(&scratch_w)?);
    assert!(
        near == 0.0 && far > 0.1,
        "fine-tune {near} and scratch {far} from the pretrained weights"
    );
    // The fine-tune resumes and trains on; a pretrained model of another size is refused.
    let more = train(
        &exp,
        "tenma",
        &demos,
        &root.join("ft"),
        Some(2),
        Stage::FineTune { from: &pre.final_dir },
    )?;
    assert_eq!((more.start_step, more.log.len()), (0, 2));
    exp.config.model.insert("tenma".into(), toml::toml! { dim = 16 });
    let err = train(
        &exp,
        "tenma",
        &demos,
        &root.join("ft2"),
        Some(1),
        Stage::FineTune { from: &pre.final_dir },
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("configuration differs"), "{err:#}");
    std::fs::remove_dir_all(&root)?;
    Ok(())
}
