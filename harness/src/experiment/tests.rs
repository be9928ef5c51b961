use tasks::EnvConfig;
use tasks::scene::CameraPose;
use tasks::task::TaskName;

use super::config::LrSchedule;
use super::*;

#[test]
fn shipped_experiments_load() {
    for p in profiles::PROFILES {
        let exp = Experiment::load(p).unwrap();
        assert_eq!(exp.model_profile(), p);
        assert!(exp.config.train.warmup_steps < exp.config.train.steps, "{p}");
    }
    // Ablations, one folder per study.
    let ablations = checkout::configs().unwrap().join("experiment/ablations");
    let mut files = 0;
    for study in std::fs::read_dir(&ablations).unwrap() {
        for entry in std::fs::read_dir(study.unwrap().path()).unwrap() {
            let path = entry.unwrap().path();
            let exp = Experiment::from_file(&path).unwrap();
            assert!(profiles::PROFILES.contains(&exp.model_profile()), "{}", path.display());
            files += 1;
        }
    }
    assert!(files > 20, "{files} ablation files under {}", ablations.display());
    // The pretraining comparison's scratch row is the quick profile's Tenma.
    let quick = Experiment::load("quick").unwrap().config;
    let tenma_alone = ExperimentConfig { policies: vec!["tenma".into()], ..quick.clone() };
    let pretraining = Experiment::from_file(&ablations.join("pretraining/quick_pretraining.toml"));
    let pretraining = pretraining.unwrap();
    assert_eq!(pretraining.model_profile(), "quick");
    let mut pretraining = pretraining.config;
    assert!(pretraining.pretraining.take().is_some());
    assert_eq!(pretraining, tenma_alone);
    // The second training seed changes the seed and nothing else.
    let tenma = ablations.join("quick/quick_tenma.toml");
    let seed1 = Experiment::with_overrides(&tenma, &[Override::parse("seed=1").unwrap()]);
    let seed1 = seed1.unwrap();
    assert_eq!((seed1.config.seed, seed1.model_profile()), (1, "quick"));
    let mut seed1 = seed1.config;
    seed1.seed = 0;
    assert_eq!(seed1, tenma_alone);
    // The projector variant's comparison: the pretraining one with a projector set per
    // embodiment the harness numbers.
    let projectors =
        Experiment::from_file(&ablations.join("pretraining/quick_projectors.toml")).unwrap();
    let PolicyConfig::Tenma(tenma) = projectors.policy_config("tenma").unwrap() else {
        panic!("tenma's config is Tenma's")
    };
    assert_eq!(tenma.embodiment_projectors, crate::train::embodiment::ids().len());
    let mut without = projectors.config.clone();
    without.model.get_mut("tenma").unwrap().remove("embodiment_projectors");
    without.model.retain(|_, table| !table.is_empty());
    assert_eq!(
        without,
        Experiment::from_file(&ablations.join("pretraining/quick_pretraining.toml"))
            .unwrap()
            .config
    );
}

/// The paper profile trains each baseline with its authors' recipe (the `[paper.train]`
/// table of its policy file), Tenma with the experiment's `[train]`; a controlled comparison
/// gives every policy the experiment's `[train]`.
#[test]
fn the_paper_profile_resolves_each_policys_own_recipe() {
    let paper = Experiment::load("paper").unwrap();
    let t = |p: &str| paper.train_config(p).unwrap();
    assert_eq!(t("tenma"), paper.config.train);
    let dit = t("dit_policy");
    assert_eq!(
        (dit.lr, dit.beta1, dit.beta2, dit.weight_decay, dit.warmup_steps, dit.ema_decay),
        (3e-4, 0.95, 0.999, 1e-6, 2000, 0.0)
    );
    assert_eq!(
        (dit.lr_schedule, dit.batch_size, dit.steps),
        (LrSchedule::Cosine, 150, paper.config.train.steps)
    );
    let dp = t("diffusion_policy");
    assert_eq!(
        (dp.lr, dp.beta1, dp.beta2, dp.weight_decay, dp.warmup_steps),
        (1e-4, 0.9, 0.95, 1e-3, 500)
    );
    assert_eq!((dp.ema_decay, dp.ema_power, dp.batch_size), (0.9999, Some(0.75), 64));
    let octo = t("octo");
    assert_eq!(
        (octo.lr, octo.weight_decay, octo.grad_clip, octo.warmup_steps, octo.ema_decay),
        (3e-4, 0.01, Some(1.0), 2000, 0.0)
    );
    assert_eq!(octo.batch_size, 256);
    let quick = Experiment::load("quick").unwrap();
    assert!(quick.config.controlled.is_some());
    for p in policies::zoo::POLICIES {
        assert_eq!(quick.train_config(p).unwrap(), quick.config.train, "{p}");
    }
}

/// A temporary folder holding the given experiment files.
fn experiment_files(name: &str, files: &[(&str, &str)]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tenma-extends-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("sub")).unwrap();
    for (file, text) in files {
        std::fs::write(dir.join(file), text).unwrap();
    }
    dir
}

#[test]
fn an_extending_file_changes_only_what_it_sets() {
    let base = "tasks = [\"pick_cup\", \"pour\"]\nseed = 3\n[demos]\nper_task = 7\ntask_episodes = { pick_cup = 9 }\n[train]\nsteps = 500\nlr = 0.01\n[model.tenma]\nnoise_samples = 2\n";
    let child = "extends = \"../base.toml\"\nmodel_profile = \"quick\"\n[train]\nsteps = 800\n[pretraining]\npolicies = [\"tenma\"]\n";
    let dir = experiment_files("merge", &[("base.toml", base), ("sub/child.toml", child)]);
    let exp = Experiment::from_file(&dir.join("sub/child.toml")).unwrap();
    assert_eq!(exp.sources, vec![dir.join("sub/../base.toml"), dir.join("sub/child.toml")]);
    let c = &exp.config;
    assert_eq!(
        (
            c.seed,
            c.demos.per_task,
            c.demos.episodes(TaskName::PickCup),
            c.demos.episodes(TaskName::Pour)
        ),
        (3, 7, 9, 7)
    );
    assert_eq!((c.train.steps, c.train.lr), (800, 0.01));
    assert_eq!(c.model["tenma"]["noise_samples"].as_integer(), Some(2));
    assert_eq!(c.pretraining.as_ref().map(|p| p.policies.clone()), Some(vec!["tenma".to_string()]));
    assert_eq!(exp.profile, "child");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A file that extends another without naming a model profile trains its base's models, down
/// the chain; one that names a profile trains that profile's.
#[test]
fn an_extending_file_takes_its_bases_model_profile() {
    let smoke = checkout::configs().unwrap().join("experiment/smoke.toml");
    let extends = format!("extends = {:?}\n[train]\nsteps = 3\n", smoke.display().to_string());
    let dir = experiment_files(
        "models",
        &[
            ("other.toml", &extends),
            ("again.toml", "extends = \"other.toml\"\n"),
            (
                "named.toml",
                "extends = \"other.toml\"\nmodel_profile = \"quick\"\n[demos]\nimage_size = 64\n",
            ),
        ],
    );
    let shipped = Experiment::load("smoke").unwrap();
    for file in ["other.toml", "again.toml"] {
        let exp = Experiment::from_file(&dir.join(file)).unwrap();
        assert_eq!((exp.profile.as_str(), exp.model_profile()), (&file[..file.len() - 5], "smoke"));
        assert_eq!(exp.config.train.steps, 3);
        for p in &exp.config.policies {
            assert_eq!(exp.policy_config(p).unwrap(), shipped.policy_config(p).unwrap(), "{p}");
        }
    }
    let named = Experiment::from_file(&dir.join("named.toml")).unwrap();
    assert_eq!(named.model_profile(), "quick");
    assert_eq!(named.policy_config("octo").unwrap().image_size(), Some(64));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_chain_names_the_file_at_fault() {
    let cases: [(&[(&str, &str)], &str); 3] = [
        (&[("a.toml", "extends = \"b.toml\"\n"), ("b.toml", "[train]\nstepz = 1\n")], "b.toml"),
        (&[("a.toml", "extends = \"missing.toml\"\n")], "missing.toml, which"),
        (
            &[("a.toml", "extends = \"b.toml\"\n"), ("b.toml", "extends = \"a.toml\"\n")],
            "already in its chain",
        ),
    ];
    for (k, (files, want)) in cases.into_iter().enumerate() {
        let dir = experiment_files(&format!("bad{k}"), files);
        let err = Experiment::from_file(&dir.join("a.toml")).unwrap_err();
        assert!(format!("{err:#}").contains(want), "{err:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// `--set` changes the keys it names and nothing else, and the resolved file it prints
/// reads back, on its own, to the same experiment.
#[test]
fn set_changes_one_key_and_names_itself_when_wrong() {
    let smoke = checkout::configs().unwrap().join("experiment/smoke.toml");
    let args = [
        "seed=4",
        "train.steps = 9",
        "tasks=[\"stirring\"]",
        "train.action_frame=relative",
        "train.image_augment.copies=0",
        "train.steps=11",
    ];
    let sets: Vec<Override> = args.iter().map(|a| Override::parse(a).unwrap()).collect();
    let exp = Experiment::with_overrides(&smoke, &sets).unwrap();
    let mut want = Experiment::from_file(&smoke).unwrap().config;
    want.seed = 4;
    want.train.steps = 11;
    want.tasks = vec![TaskName::Stirring];
    want.train.action_frame = policies::standardizer::ActionFrame::Relative;
    want.train.image_augment.copies = 0;
    assert_eq!(exp.config, want);
    assert_eq!(
        exp.run_name(),
        "smoke-seed4-train.steps9-tasksstirring-train.action_framerelative-train.image_augment.copies0-train.steps11"
    );
    let text = exp.resolved_toml().unwrap();
    assert!(text.contains("# --set train.image_augment.copies=0\n"), "{text}");
    let back: ExperimentConfig = toml::from_str(&text).unwrap();
    assert_eq!(back, ExperimentConfig { model_profile: Some("smoke".into()), ..want });
    for (arg, blame) in [
        ("train.stepz=1", "with --set train.stepz=1: invalid experiment config"),
        ("train.steps=x", "with --set train.steps=\"x\": invalid"),
        ("train.steps=0", "with --set train.steps=0: train.steps must be at least 1"),
        ("seed", "KEY=VALUE"),
        ("extends=a.toml", "cannot change extends"),
        ("train..steps=1", "dotted names"),
    ] {
        let err = Override::parse(arg)
            .and_then(|o| Experiment::with_overrides(&smoke, &[o]))
            .unwrap_err();
        assert!(format!("{err:#}").contains(blame), "{arg}: {err:#}");
    }
}

#[test]
fn defaults_fill_missing_keys() {
    let exp = Experiment::parse("[train]\nsteps = 7\n", Path::new("smoke.toml"), "smoke").unwrap();
    assert_eq!(exp.config.train.steps, 7);
    assert_eq!(exp.config.train.lr, 1e-4);
    assert_eq!(exp.config.tasks, TaskName::ALL.to_vec());
    assert_eq!(exp.model_profile(), "smoke");
    assert_eq!(exp.config.controlled, None);
    assert_eq!(
        exp.config.demos.env().initial_joint_noise,
        EnvConfig::default().initial_joint_noise
    );
    let jittered = Experiment::parse(
        "[demos]\nimage_size = 32\nreset_joint_noise = 0.03\n",
        Path::new("smoke.toml"),
        "smoke",
    )
    .unwrap();
    let env = jittered.config.demos.env();
    assert_eq!((env.image_width, env.image_height, env.initial_joint_noise), (32, 32, 0.03));
    assert_eq!(env.scene.high_camera, tasks::SceneParams::default().high_camera);
    let zoomed =
        "[demos.high_camera]\npos = [-0.3, 0.0, 1.9]\ntarget = [0.0, 0.0, 0.75]\nfovy = 30.0\n";
    let zoomed = Experiment::parse(zoomed, Path::new("smoke.toml"), "smoke").unwrap();
    assert_eq!(
        zoomed.config.demos.env().scene.high_camera,
        CameraPose { pos: [-0.3, 0.0, 1.9], target: [0.0, 0.0, 0.75], fovy: 30.0 }
    );
    let controlled = Experiment::parse(
        "[controlled]\ntokens_per_camera = 4\n",
        Path::new("smoke.toml"),
        "smoke",
    )
    .unwrap();
    assert_eq!(controlled.config.controlled.map(|c| c.tokens_per_camera), Some(4));
    assert_eq!(exp.config.train.image_augment.copies, 0, "off unless asked for");
    // The ranges' limits are allowed.
    let text = "[demos]\nimage_size = 32\n[train.image_augment]\ncopies = 2\nbrightness = 1.0\nhue = 0.5\nshift = 15\nerase_prob = 1.0\nerase_area = [0.1, 0.1]\n";
    let a = Experiment::parse(text, Path::new("smoke.toml"), "smoke")
        .unwrap()
        .config
        .train
        .image_augment;
    assert_eq!((a.copies, a.brightness, a.contrast, a.hue, a.shift), (2, 1.0, 0.0, 0.5, 15));
    assert_eq!((a.erase_prob, a.erase_area), (1.0, [0.1, 0.1]));
}

#[test]
fn a_model_table_changes_only_its_keys_of_the_profile() {
    let text = "model_profile = \"quick\"\n[model.tenma]\nnoise_samples = 1\n";
    let exp = Experiment::parse(text, Path::new("e.toml"), "e").unwrap();
    let (PolicyConfig::Tenma(got), PolicyConfig::Tenma(mut want)) =
        (exp.policy_config("tenma").unwrap(), profiles::policy_config("tenma", "quick").unwrap())
    else {
        panic!("tenma's config")
    };
    assert_ne!(want.noise_samples, 1, "the profile must differ for this test to mean anything");
    want.noise_samples = 1;
    assert_eq!(got, want);
}

#[test]
fn a_policy_built_for_other_images_is_refused_at_load() {
    // Octo's smoke stem is built for 32x32 images.
    let octo = |size: usize| {
        format!("model_profile = \"smoke\"\npolicies = [\"octo\"]\n[demos]\nimage_size = {size}\n")
    };
    assert!(Experiment::parse(&octo(32), Path::new("e.toml"), "e").is_ok());
    let err = Experiment::parse(&octo(48), Path::new("e.toml"), "e").unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("e.toml: octo is built for 32x32 images")
            && msg.contains("demos.image_size is 48"),
        "{msg}"
    );
}

#[test]
fn a_misspelt_key_names_the_file_and_key() {
    for (text, key) in [
        ("[train]\nstepz = 3\n", "stepz"),
        ("seeed = 1\n", "seeed"),
        ("[eval]\nepisodes = 3\n", "episodes"),
        ("tasks = [\"pick_cups\"]\n", "pick_cups"),
        ("[controlled]\ntokens = 4\n", "tokens"),
        ("[controlled]\ntokens_per_camera = 0\n", "controlled.tokens_per_camera"),
        ("[controlled]\ntokens_per_camera = 4\nencoder = \"dinov3\"\n", "dinov3"),
        ("[train]\nproprio_dropout = 1.0\n", "train.proprio_dropout"),
        ("[train]\nfirst_frames = -0.1\n", "train.first_frames"),
        ("[train]\ntask_weights = { pick_cup = 0.0 }\n", "train.task_weights"),
        ("[demos]\ntask_episodes = { pick_cup = 0 }\n", "demos.task_episodes"),
        ("tasks = [\"pour\"]\n[demos]\ntask_episodes = { pick_cup = 5 }\n", "demos.task_episodes"),
        ("tasks = [\"pour\"]\n[train]\ntask_weights = { pick_cup = 2.0 }\n", "train.task_weights"),
        ("[train]\ntask_weights = { juggle = 2.0 }\n", "juggle"),
        ("[pretraining]\npolicies = [\"octo\"]\n", "pretraining.policies"),
        ("[pretraining]\nsteps = 0\n", "pretraining.steps"),
        ("[pretraining]\nepisode = 3\n", "episode"),
        ("[train]\nimage_shift = 48\n", "train.image_shift"),
        ("[train]\nproprio_noise = -1.0\n", "train.proprio_noise"),
        ("[demos]\nreset_joint_noise = -0.01\n", "demos.reset_joint_noise"),
        (
            "[demos.high_camera]\npos = [0.0, 0.0, 2.0]\ntarget = [0.0, 0.0, 0.75]\nfovy = 30.0\n",
            "demos.high_camera",
        ),
        (
            "[demos.high_camera]\npos = [-0.3, 0.0, 2.0]\ntarget = [0.0, 0.0, 0.75]\nfovy = 0.0\n",
            "demos.high_camera",
        ),
        (
            "[demos.high_camera]\npos = [-0.3, 0.0, 2.0]\ntarget = [0.0, 0.0, 0.75]\nfov = 30.0\n",
            "fov",
        ),
        ("[train]\nbatch_size = 16\nshards = 3\n", "train.shards"),
        ("[train.image_augment]\nbrightnes = 0.2\n", "brightnes"),
        ("[train.image_augment]\nbrightness = 1.5\n", "train.image_augment.brightness"),
        ("[train.image_augment]\ncontrast = -0.1\n", "train.image_augment.contrast"),
        ("[train.image_augment]\nsaturation = nan\n", "train.image_augment.saturation"),
        ("[train.image_augment]\nhue = 0.6\n", "train.image_augment.hue"),
        ("[train.image_augment]\nshift = 48\n", "train.image_augment.shift"),
        ("[train.image_augment]\nerase_prob = 1.5\n", "train.image_augment.erase_prob"),
        ("[train.image_augment]\nerase_area = [0.4, 0.2]\n", "train.image_augment.erase_area"),
        ("[train.image_augment]\nerase_area = [0.0, 0.2]\n", "train.image_augment.erase_area"),
        ("[train.image_augment]\ncopies = 2\n", "train.image_augment.copies"),
        ("model_profile = \"quick\"\n[model.tenma]\nnoise_sample = 1\n", "noise_sample"),
        ("model_profile = \"quick\"\n[model.octo]\nnoise_samples = 1\n", "model.octo"),
    ] {
        let err = Experiment::parse(text, Path::new("configs/experiment/x.toml"), "x").unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains("configs/experiment/x.toml") && msg.contains(key), "{msg}");
    }
    let err = Experiment::parse("[train]\nbatch_size = 0\n", Path::new("x.toml"), "x").unwrap_err();
    assert!(format!("{err:#}").contains("x.toml: train.batch_size"), "{err:#}");
}
