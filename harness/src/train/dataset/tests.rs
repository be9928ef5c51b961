use super::*;
use crate::train::augment::{hide_proprio, jitter_proprio, shift_images};
use rand::SeedableRng;
use tasks::layout::{self, ActionMode};
use tasks::{EpisodeMeta, Frame};

/// A synthetic episode in the real layouts: frame k has proprio/action values that encode
/// k, and each camera image is filled with the value k (and the camera index in green).
pub fn synthetic(task: TaskName, seed: u64, len: usize, size: usize) -> EpisodeRecord {
    let meta = EpisodeMeta {
        task: task.name().into(),
        variant: Variant::InDistribution.name().into(),
        seed,
        embodiment: EMBODIMENT.into(),
        prompt: task.create().prompts()[0].into(),
        control_hz: 10.0,
        action_mode: ActionMode::EndEffector.name().into(),
        cameras: tasks::CAMERAS.iter().map(|c| c.to_string()).collect(),
        proprio_names: layout::proprio_spec().element_names,
        action_names: layout::action_spec(ActionMode::EndEffector).element_names,
        success: true,
    };
    let frames = (0..len)
        .map(|k| Frame {
            time: k as f64 * 0.1,
            images: (0..tasks::CAMERAS.len())
                .map(|c| Image {
                    width: size,
                    height: size,
                    rgb: [k as u8, c as u8, 255].repeat(size * size),
                })
                .collect(),
            proprio: (0..layout::PROPRIO_DIM)
                .map(|d| k as f32 * 0.01 + d as f32 + seed as f32)
                .collect(),
            action: (0..20)
                .map(|d| (k as f32 * 0.1 + d as f32).sin() + seed as f32 * 0.1)
                .collect(),
        })
        .collect();
    EpisodeRecord { meta, frames }
}

#[test]
fn windows_clamp_at_the_start_and_pad_at_the_end() {
    let w = window(10, 0, 2, 4);
    assert_eq!(w.obs, vec![0, 0]);
    assert_eq!(w.actions, vec![0, 1, 2, 3]);
    assert_eq!(w.pad, vec![1.0; 4]);
    assert_eq!((w.history, w.history_pad), (vec![0], vec![0.0]));
    let w = window(10, 5, 3, 4);
    assert_eq!(w.obs, vec![3, 4, 5]);
    assert_eq!((w.history, w.history_pad), (vec![3, 4], vec![1.0, 1.0]));
    // Frame -1 is before the start, frame 0 is the episode's first.
    let w = window(10, 1, 3, 4);
    assert_eq!((w.obs, w.history, w.history_pad), (vec![0, 0, 1], vec![0, 0], vec![0.0, 1.0]));
    assert!(window(10, 4, 1, 4).history.is_empty());
    let w = window(10, 8, 2, 4);
    assert_eq!(w.obs, vec![7, 8]);
    assert_eq!(w.actions, vec![8, 9, 9, 9]);
    assert_eq!(w.pad, vec![1.0, 1.0, 0.0, 0.0]);
    let w = window(3, 2, 2, 4);
    assert_eq!((w.actions, w.pad), (vec![2, 2, 2, 2], vec![1.0, 0.0, 0.0, 0.0]));
}

#[test]
fn sampling_balances_tasks_whatever_their_episode_lengths() -> Result<()> {
    // pick_cup has 4 windows, pour 40: uniform windows would give pick_cup 1 in 11.
    let ds = Dataset::from_records(
        vec![synthetic(TaskName::PickCup, 0, 4, 8), synthetic(TaskName::Pour, 1, 40, 8)],
        StatsScope::Embodiment,
    )?;
    let samples = ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(7), 4000, 0.0);
    let pick_cup = samples.iter().filter(|s| s.window < 4).count();
    assert!((1800..2200).contains(&pick_cup), "{pick_cup} of 4000 draws from pick_cup");
    // Every window of both tasks is drawn.
    let distinct: std::collections::BTreeSet<usize> = samples.iter().map(|s| s.window).collect();
    assert_eq!(distinct.len(), 44);
    Ok(())
}

/// A reach episode of `robot` in its recorded layout, values varying with the frame.
fn synthetic_reach(
    robot: tasks::embodiment::Robot,
    seed: u64,
    len: usize,
    size: usize,
) -> EpisodeRecord {
    let spec = robot.spec();
    let (p, a) = (spec.proprio_names().len(), spec.action_names().len());
    let meta = EpisodeMeta {
        task: PretrainingTask::Reach.name().into(),
        variant: Variant::InDistribution.name().into(),
        seed,
        embodiment: robot.id().into(),
        prompt: PretrainingTask::Reach.prompts()[0].into(),
        control_hz: 20.0,
        action_mode: spec.action_mode.name().into(),
        cameras: spec.cameras.clone(),
        proprio_names: spec.proprio_names(),
        action_names: spec.action_names(),
        success: true,
    };
    let frames = (0..len)
        .map(|k| Frame {
            time: k as f64 * 0.05,
            images: (0..spec.cameras.len())
                .map(|c| Image {
                    width: size,
                    height: size,
                    rgb: [k as u8, c as u8, 9].repeat(size * size),
                })
                .collect(),
            proprio: (0..p).map(|d| (k + d) as f32 * 0.1 + seed as f32).collect(),
            action: (0..a).map(|d| (k as f32 * 0.2 + d as f32).cos() + seed as f32).collect(),
        })
        .collect();
    EpisodeRecord { meta, frames }
}

/// The corpus: every batch holds one embodiment, with that embodiment's cameras and its
/// own slots masked in; every embodiment is drawn.
#[test]
fn corpus_batches_hold_one_embodiment_each() -> Result<()> {
    use tasks::embodiment::Robot;
    let robots = [Robot::FrankaPanda, Robot::Ur5eRobotiq, Robot::KinovaJaco, Robot::Fr5Single];
    let records = robots
        .iter()
        .flat_map(|&r| (0..2).map(move |seed| synthetic_reach(r, seed, 5, 8)))
        .collect();
    let ds = Dataset::from_records(records, StatsScope::Embodiment)?;
    let labels: Vec<String> =
        ds.task_counts().into_iter().map(|(t, n)| format!("{t} {n}")).collect();
    assert_eq!(labels.len(), 4, "{labels:?}");
    assert!(labels.contains(&"kinova_jaco/reach 2".to_string()), "{labels:?}");
    let prompts = PromptEncoder::words_of_tasks();
    let mut seen = std::collections::BTreeSet::new();
    for seed in 0..40 {
        let samples = ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(seed), 6, 0.3);
        let e = ds.embodiment_of(samples[0]);
        assert!(samples.iter().all(|&s| ds.embodiment_of(s) == e));
        seen.insert(e);
        let batch = ds.batch(&samples, 2, 4, &prompts, &Device::Cpu)?;
        let spec = Robot::parse(&ds.embodiments[e].id).unwrap().spec();
        assert_eq!(batch.obs.cameras.len(), spec.cameras.len(), "{}", spec.robot.id());
        let want = ds.standardizer().get(spec.robot.id())?.state.mask();
        assert_eq!(batch.obs.proprio_mask.to_vec1::<f32>()?, want);
        assert!(samples.iter().all(|&s| PretrainingTask::Reach.prompts().contains(&ds.prompt(s))));
    }
    // Every word of reach's prompts is in the shared vocabulary (id 1 = unknown).
    let policies::policy::Prompt::Tokens { ids, .. } =
        prompts.encode(&PretrainingTask::Reach.prompts(), &Device::Cpu)?
    else {
        panic!("words encode to token ids")
    };
    assert!(!ids.flatten_all()?.to_vec1::<u32>()?.contains(&1));
    assert_eq!(seen.len(), 4, "every embodiment is drawn");
    // Mixing embodiments in one batch is refused; so is an embodiment nobody knows.
    let mixed = [
        Sample { window: 0, prompt: 0, copy: 0 },
        Sample { window: ds.num_windows() - 1, prompt: 0, copy: 0 },
    ];
    assert!(ds.batch(&mixed, 2, 4, &prompts, &Device::Cpu).is_err());
    let mut stranger = synthetic_reach(Robot::FrankaPanda, 0, 3, 8);
    stranger.meta.embodiment = "baxter".into();
    let err = format!(
        "{:#}",
        Dataset::from_records(vec![stranger], StatsScope::Embodiment).err().unwrap()
    );
    assert!(err.contains("baxter"), "{err}");
    Ok(())
}

#[test]
fn task_weights_set_each_tasks_share_of_the_draws() -> Result<()> {
    let records =
        || vec![synthetic(TaskName::PickCup, 0, 4, 8), synthetic(TaskName::Pour, 1, 40, 8)];
    let ds = Dataset::from_records(records(), StatsScope::Embodiment)?
        .with_task_weights(&BTreeMap::from([(TaskName::PickCup, 3.0)]))?;
    let samples = ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(7), 4000, 0.0);
    let pick_cup = samples.iter().filter(|s| s.window < 4).count();
    assert!(
        (2850..3150).contains(&pick_cup),
        "{pick_cup} of 4000 draws from pick_cup, weight 3 of 4"
    );
    // No weights: the draws are those of an unweighted dataset, sample for sample.
    let plain = Dataset::from_records(records(), StatsScope::Embodiment)?;
    let unweighted = plain.with_task_weights(&BTreeMap::new())?;
    let draw = |d: &Dataset| d.sample(&mut rand::rngs::SmallRng::seed_from_u64(9), 50, 0.3);
    assert_eq!(draw(&unweighted), draw(&Dataset::from_records(records(), StatsScope::Embodiment)?));
    // A weight for a task without episodes is refused.
    let err = Dataset::from_records(records(), StatsScope::Embodiment)?
        .with_task_weights(&BTreeMap::from([(TaskName::Stirring, 2.0)]))
        .err()
        .unwrap();
    assert!(err.to_string().contains("stirring"), "{err}");
    Ok(())
}

#[test]
fn shifted_images_move_whole_windows_by_at_most_the_given_pixels() -> Result<()> {
    let (b, t, h, w) = (64, 2, 8, 8);
    // Pixel (y, x) of frame k holds 100 k + 10 y + x, so a shift is readable from the values.
    let v: Vec<f32> = (0..b * t * 3 * h * w)
        .map(|i| ((i / (3 * h * w)) % t * 100 + (i % (h * w)) / w * 10 + i % w) as f32)
        .collect();
    let px = Tensor::from_vec(v, (b, t, 3, h, w), &Device::Cpu)?;
    let ds =
        Dataset::from_records(vec![synthetic(TaskName::PickCup, 0, 6, 8)], StatsScope::Embodiment)?;
    let mut rng = rand::rngs::SmallRng::seed_from_u64(4);
    let mut batch = ds.batch(
        &ds.sample(&mut rng, b, 0.0),
        t,
        4,
        &PromptEncoder::words_of_tasks(),
        &Device::Cpu,
    )?;
    batch.obs.cameras = vec![Camera::Pixels(px)];
    shift_images(&mut batch, 2, &mut rng)?;
    let Camera::Pixels(out) = &batch.obs.cameras[0] else { unreachable!() };
    let out = out.flatten_all()?.to_vec1::<f32>()?;
    let mut shifts = std::collections::BTreeSet::new();
    for (i, window) in out.chunks_exact(t * 3 * h * w).enumerate() {
        // Pixel (4, 4) is far enough from the edges to show the shift unclamped.
        let centre = window[4 * w + 4] as i64;
        let (dy, dx) = (centre / 10 - 4, centre % 10 - 4);
        assert!(dx.abs() <= 2 && dy.abs() <= 2, "window {i} moved by ({dx}, {dy})");
        shifts.insert((dx, dy));
        for (j, &got) in window.iter().enumerate() {
            let (k, y, x) = (j / (3 * h * w), (j % (h * w)) / w, j % w);
            let (sy, sx) = ((y as i64 + dy).clamp(0, 7), (x as i64 + dx).clamp(0, 7));
            assert_eq!(
                got,
                (k as i64 * 100 + sy * 10 + sx) as f32,
                "window {i}, frame {k}, pixel ({y}, {x})"
            );
        }
    }
    assert!(shifts.len() > 10, "only {} distinct shifts over {b} windows", shifts.len());
    Ok(())
}

#[test]
fn hidden_proprio_zeroes_whole_rows_of_the_mask_at_the_given_rate() -> Result<()> {
    let ds = Dataset::from_records(
        vec![synthetic(TaskName::PickCup, 0, 6, 16)],
        StatsScope::Embodiment,
    )?;
    let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
    let samples = ds.sample(&mut rng, 400, 0.0);
    let mut batch = ds.batch(&samples, 2, 4, &PromptEncoder::words_of_tasks(), &Device::Cpu)?;
    let full = batch.obs.proprio_mask.to_vec1::<f32>()?;
    hide_proprio(&mut batch, 0.3, &mut rng)?;
    let rows = batch.obs.proprio_mask.to_vec2::<f32>()?;
    assert_eq!(rows.len(), 400);
    assert!(
        rows.iter().all(|r| r == &full || r.iter().all(|&v| v == 0.0)),
        "rows are kept or hidden whole"
    );
    let hidden = rows.iter().filter(|r| r.iter().all(|&v| v == 0.0)).count();
    assert!((90..150).contains(&hidden), "{hidden} of 400 hidden at p = 0.3");
    Ok(())
}

#[test]
fn initial_state_spread_is_the_within_task_deviation_of_first_states() -> Result<()> {
    // Synthetic first states are d + seed in raw slot d, +0.01 per frame. With seeds 0, 1, 2
    // of pick_cup and seed 10 of pour (6 frames each) a slot's raw range is d..d + 10.05, so
    // min-max scaling multiplies by 2 / 10.05; pick_cup's three first states have a standard
    // deviation of 1 (raw), pour's single one adds an offset but no spread.
    let records = (0..3)
        .map(|s| synthetic(TaskName::PickCup, s, 6, 8))
        .chain([synthetic(TaskName::Pour, 10, 6, 8)])
        .collect();
    let ds = Dataset::from_records(records, StatsScope::Embodiment)?;
    let used = &ds.stats(&ds.episodes[0]).state.slots;
    let spreads = ds.initial_state_spread();
    assert_eq!(spreads.keys().collect::<Vec<_>>(), [EMBODIMENT]);
    let spread = &spreads[EMBODIMENT];
    assert_eq!(spread.len(), NUM_SLOTS);
    for (k, got) in spread.iter().enumerate() {
        let want = if used.contains(&k) { 2.0 / 10.05 } else { 0.0 };
        assert!((got - want).abs() < 1e-4, "slot {k}: {got} vs {want}");
    }
    Ok(())
}

#[test]
fn restandardized_episodes_read_as_under_the_given_statistics() -> Result<()> {
    // Episode 0 alone has its own min-max; given the statistics of episodes 0 and 1 its
    // batches must equal those the two-episode dataset makes of it.
    let both = Dataset::from_records(
        vec![synthetic(TaskName::PickCup, 0, 6, 8), synthetic(TaskName::PickCup, 1, 6, 8)],
        StatsScope::Embodiment,
    )?;
    let mut alone =
        Dataset::from_records(vec![synthetic(TaskName::PickCup, 0, 6, 8)], StatsScope::Embodiment)?;
    let prompts = PromptEncoder::words_of_tasks();
    let window = [Sample { window: 3, prompt: 0, copy: 0 }];
    let before = alone.batch(&window, 2, 4, &prompts, &Device::Cpu)?;
    alone.restandardize(both.standardizer().clone())?;
    let (got, want) = (
        alone.batch(&window, 2, 4, &prompts, &Device::Cpu)?,
        both.batch(&window, 2, 4, &prompts, &Device::Cpu)?,
    );
    let diff = |a: &Tensor, b: &Tensor| -> Result<f32> {
        Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
    };
    assert!(
        diff(&got.obs.proprio, &want.obs.proprio)? < 1e-5
            && diff(&got.action, &want.action)? < 1e-5
    );
    assert!(
        diff(&before.obs.proprio, &want.obs.proprio)? > 0.1,
        "the two statistics differ to begin with"
    );
    Ok(())
}

#[test]
fn per_task_statistics_scale_each_task_over_its_own_range() -> Result<()> {
    let records = vec![synthetic(TaskName::PickCup, 0, 6, 8), synthetic(TaskName::Pour, 1, 40, 8)];
    let ds = Dataset::from_records(records, StatsScope::Task)?;
    let keys = |m: &BTreeMap<String, Vec<f32>>| m.keys().cloned().collect::<Vec<_>>();
    assert_eq!(
        keys(&ds.initial_state_spread()),
        [format!("{EMBODIMENT}/pick_cup"), format!("{EMBODIMENT}/pour")]
    );
    for ep in &ds.episodes {
        // Each task is one episode here, so each of its action slots spans exactly [-1, 1].
        let rows = standardized_actions(&ds, ep)?;
        for &k in &ds.stats(ep).action.slots {
            let column = rows.iter().map(|row| row[k]);
            let (lo, hi) = column
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
            assert!(
                (lo + 1.0).abs() < 1e-5 && (hi - 1.0).abs() < 1e-5,
                "{} slot {k}: [{lo}, {hi}]",
                ep.id
            );
        }
    }
    // Under one scale for both tasks, the short pick_cup episode does not reach both ends.
    let shared = Dataset::from_records(
        vec![synthetic(TaskName::PickCup, 0, 6, 8), synthetic(TaskName::Pour, 1, 40, 8)],
        StatsScope::Embodiment,
    )?;
    let pick = &shared.episodes[0];
    let rows = standardized_actions(&shared, pick)?;
    assert!(shared.stats(pick).action.slots.iter().any(|&k| rows.iter().all(|row| row[k] < 0.9)));
    Ok(())
}

/// An episode's recorded actions in its statistics' standardized units, frame by frame.
fn standardized_actions(ds: &Dataset, ep: &Episode) -> Result<Vec<Vec<f32>>> {
    ep.action.iter().map(|a| Ok(ds.stats(ep).action.standardize(a)?)).collect()
}

#[test]
fn jittered_proprio_moves_each_window_by_one_offset_of_the_given_scale() -> Result<()> {
    let ds =
        Dataset::from_records(vec![synthetic(TaskName::PickCup, 0, 6, 8)], StatsScope::Embodiment)?;
    let mut rng = rand::rngs::SmallRng::seed_from_u64(5);
    let samples = ds.sample(&mut rng, 400, 0.0);
    let mut batch = ds.batch(&samples, 2, 4, &PromptEncoder::words_of_tasks(), &Device::Cpu)?;
    let before = batch.obs.proprio.clone();
    let mut scale = vec![0f32; 400 * NUM_SLOTS];
    (0..400).for_each(|w| scale[w * NUM_SLOTS + 3] = 0.5);
    jitter_proprio(&mut batch, &scale, &mut rng)?;
    let moved = (&batch.obs.proprio - &before)?.to_vec3::<f32>()?;
    let offsets: Vec<f32> = moved.iter().map(|w| w[0][3]).collect();
    for w in &moved {
        assert!(
            w[0].iter().zip(&w[1]).all(|(a, b)| (a - b).abs() < 1e-5),
            "both frames of a window move alike"
        );
        assert!(w[0].iter().enumerate().all(|(k, &v)| k == 3 || v == 0.0), "only slot 3 moves");
    }
    let std = (offsets.iter().map(|v| v * v).sum::<f32>() / offsets.len() as f32).sqrt();
    assert!((0.45..0.55).contains(&std), "offset deviation {std} for scale 0.5");
    assert!(jitter_proprio(&mut batch, &scale[..NUM_SLOTS], &mut rng).is_err());
    Ok(())
}

#[test]
fn batches_carry_the_window_frames_and_masks() -> Result<()> {
    let ds = Dataset::from_records(
        vec![synthetic(TaskName::PickCup, 0, 6, 16), synthetic(TaskName::Pour, 1, 5, 16)],
        StatsScope::Embodiment,
    )?;
    assert_eq!((ds.num_episodes(), ds.num_windows()), (2, 11));
    // Window 5 is frame 5 of episode 0 (its last), window 6 frame 0 of episode 1.
    let samples =
        [Sample { window: 5, prompt: 3, copy: 0 }, Sample { window: 6, prompt: 0, copy: 0 }];
    let prompts = PromptEncoder::words_of_tasks();
    let batch = ds.batch(&samples, 2, 4, &prompts, &Device::Cpu)?;
    assert_eq!(batch.action_pad.to_vec2::<f32>()?, vec![vec![1.0, 0.0, 0.0, 0.0], vec![1.0; 4]]);
    let Camera::Pixels(px) = &batch.obs.cameras[1] else { panic!("pixels") };
    assert_eq!(px.dims(), &[2, 2, 3, 16, 16]);
    // Red holds the frame index, green the camera, blue is 255: [0, 1] after scaling.
    let red = px.narrow(2, 0, 1)?.mean((2, 3, 4))?.flatten_all()?.to_vec1::<f32>()?;
    for (got, frame) in red.iter().zip([4.0, 5.0, 0.0, 0.0]) {
        assert!((got - frame / 255.0).abs() < 1e-6, "frames 4, 5 and clamped 0, 0: {red:?}");
    }
    assert_eq!(px.narrow(2, 1, 1)?.flatten_all()?.max(0)?.to_scalar::<f32>()?, 1.0 / 255.0);
    assert_eq!(px.narrow(2, 2, 1)?.flatten_all()?.min(0)?.to_scalar::<f32>()?, 1.0);
    // The padded action steps repeat the last real one.
    let a = batch.action.to_vec3::<f32>()?;
    assert_eq!(a[0][1], a[0][0]);
    assert_eq!(ds.prompt(samples[0]), TaskName::PickCup.create().prompts()[3]);
    let mask = batch.action_mask.unwrap().to_vec1::<f32>()?;
    assert_eq!(mask.iter().sum::<f32>(), 20.0);
    assert_eq!(batch.obs.proprio_mask.to_vec1::<f32>()?.iter().sum::<f32>(), 44.0);
    Ok(())
}

#[test]
fn batches_carry_the_actions_before_the_chunk() -> Result<()> {
    let ds =
        Dataset::from_records(vec![synthetic(TaskName::PickCup, 0, 6, 8)], StatsScope::Embodiment)?;
    let prompts = PromptEncoder::words_of_tasks();
    // Windows at frames 4, 0 and 1 of the episode, h = 3.
    let samples = [4, 0, 1].map(|window| Sample { window, prompt: 0, copy: 0 });
    let batch = ds.batch(&samples, 3, 2, &prompts, &Device::Cpu)?;
    let history = batch.action_history.as_ref().expect("h = 3 has a history");
    assert_eq!(history.action.dims(), &[3, 2, NUM_SLOTS]);
    assert_eq!(history.pad.to_vec2::<f32>()?, vec![vec![1.0, 1.0], vec![0.0, 0.0], vec![0.0, 1.0]]);
    let rows = history.action.to_vec3::<f32>()?;
    let action = standardized_actions(&ds, &ds.episodes[0])?;
    assert_eq!(rows[0], vec![action[2].clone(), action[3].clone()], "frames 2 and 3 before t = 4");
    assert_eq!(
        rows[1],
        vec![action[0].clone(), action[0].clone()],
        "before the start frame 0 repeats"
    );
    assert_eq!(
        rows[2],
        vec![action[0].clone(), action[0].clone()],
        "frame -1 clamped, then frame 0"
    );
    // The history continues into the chunk: the action at t follows.
    assert_eq!(batch.action.to_vec3::<f32>()?[0][0], action[4]);
    assert!(ds.batch(&samples, 1, 2, &prompts, &Device::Cpu)?.action_history.is_none());
    Ok(())
}

#[test]
fn attached_tokens_replace_the_pixels_frame_for_frame() -> Result<()> {
    let mut ds = Dataset::from_records(
        vec![synthetic(TaskName::PickCup, 0, 6, 16), synthetic(TaskName::Pour, 1, 5, 16)],
        StatsScope::Embodiment,
    )?;
    let root = std::env::temp_dir().join(format!("tenma-dataset-tokens-{}", std::process::id()));
    let encoder = crate::features::tests::PoolEncoder::new(1.0);
    ds.attach_tokens(&FeatureCache::new(&root, &encoder))?;
    let samples =
        [Sample { window: 5, prompt: 3, copy: 0 }, Sample { window: 6, prompt: 0, copy: 0 }];
    let batch = ds.batch(&samples, 2, 4, &PromptEncoder::words_of_tasks(), &Device::Cpu)?;
    let Camera::Tokens(t) = &batch.obs.cameras[1] else { panic!("tokens once attached") };
    assert_eq!(t.dims(), &[2, 2, 4, 3]);
    // The pooled red channel is the frame index: frames 4, 5 of episode 0, then 0, 0 of episode 1.
    let red = t.narrow(3, 0, 1)?.mean((2, 3))?.flatten_all()?.to_vec1::<f32>()?;
    for (got, frame) in red.iter().zip([4.0, 5.0, 0.0, 0.0]) {
        assert!((got - frame / 255.0).abs() < 1e-4, "{red:?}");
    }
    std::fs::remove_dir_all(&root)?;
    Ok(())
}

#[test]
fn standardizer_round_trips_the_dataset() -> Result<()> {
    let records =
        vec![synthetic(TaskName::PickCup, 0, 7, 16), synthetic(TaskName::Stirring, 3, 9, 16)];
    let ds = Dataset::from_records(records.clone(), StatsScope::Embodiment)?;
    let stats = ds.standardizer().get(EMBODIMENT)?;
    let json = Standardizer::from_json(&ds.standardizer().to_json()?)?;
    assert_eq!(&json, ds.standardizer());
    for (r, ep) in records.iter().zip(&ds.episodes) {
        for (f, (p, a)) in r.frames.iter().zip(ep.proprio.iter().zip(&ep.action)) {
            let a = &stats.action.standardize(a)?;
            assert!(
                p.iter().chain(a).all(|v| (-1.0 - 1e-5..=1.0 + 1e-5).contains(v)),
                "outside [-1, 1]"
            );
            for (raw, back) in [
                (&f.proprio, stats.state.destandardize(p)?),
                (&f.action, stats.action.destandardize(a)?),
            ] {
                for (x, y) in raw.iter().zip(back) {
                    assert!((x - y).abs() <= 1e-5 * x.abs().max(1.0), "{x} vs {y}");
                }
            }
        }
    }
    Ok(())
}

#[test]
fn first_frames_draws_that_share_of_windows_at_episode_starts() -> Result<()> {
    // Two pick_cup episodes of 20 frames and one pour episode of 40: uniform windows start an
    // episode 1 time in 20 (pick_cup) or 40 (pour).
    let ds = Dataset::from_records(
        vec![
            synthetic(TaskName::PickCup, 0, 20, 8),
            synthetic(TaskName::PickCup, 1, 20, 8),
            synthetic(TaskName::Pour, 2, 40, 8),
        ],
        StatsScope::Embodiment,
    )?;
    let starts = [0, 20, 40];
    let n = 8000;
    let at_start = |f| {
        ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(3), n, f)
            .iter()
            .filter(|s| starts.contains(&s.window))
            .count()
    };
    let uniform = at_start(0.0) as f64 / n as f64;
    assert!((0.02..0.05).contains(&uniform), "{uniform}");
    // 0.3 of the draws at a start, plus 0.7 of the uniform share.
    let emphasised = at_start(0.3) as f64 / n as f64;
    assert!((0.30..0.35).contains(&emphasised), "{emphasised}");
    // Both pick_cup starts are drawn, and tasks stay balanced.
    let samples = ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(4), n, 0.5);
    assert!(samples.iter().any(|s| s.window == 0) && samples.iter().any(|s| s.window == 20));
    let pick_cup = samples.iter().filter(|s| s.window < 40).count();
    assert!((3700..4300).contains(&pick_cup), "{pick_cup} of {n} draws from pick_cup");
    // One first frame per episode, with its episode's id, for `tenma readout`.
    let firsts = ds.first_frame_samples();
    assert_eq!(firsts.iter().map(|(_, s)| s.window).collect::<Vec<_>>(), starts);
    assert!(
        firsts.iter().all(|(_, s)| ds.window_of(*s, 2, 4).obs == [0, 0]),
        "every window at its episode's first frame"
    );
    let ids: Vec<&str> = firsts.iter().map(|(id, _)| *id).collect();
    assert!(
        ids[0].starts_with("pick_cup")
            && ids[0].ends_with('0')
            && ids[2].starts_with("pour")
            && ids[2].ends_with('2'),
        "{ids:?}"
    );
    Ok(())
}

#[test]
fn sampling_is_seeded() {
    let ds = Dataset::from_records(
        vec![synthetic(TaskName::PickCup, 0, 30, 16)],
        StatsScope::Embodiment,
    )
    .unwrap();
    let draw = |seed| ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(seed), 8, 0.0);
    assert_eq!(draw(1), draw(1));
    assert_ne!(draw(1), draw(2));
}

#[test]
fn loading_keeps_the_configured_tasks_seeds_and_variant() -> Result<()> {
    let dir = std::env::temp_dir().join(format!("tenma-windows-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let mut shifted = synthetic(TaskName::PickCup, 1, 4, 16);
    shifted.meta.variant = Variant::ObjectShift.name().into();
    let episodes = [
        synthetic(TaskName::PickCup, 0, 4, 16),
        synthetic(TaskName::PickCup, 1, 5, 16),
        synthetic(TaskName::PickCup, 2, 6, 16),
    ];
    for (k, e) in episodes.iter().chain([&shifted]).enumerate() {
        crate::episodes::write_episode(&dir.join(format!("{k}.mcap")), e)?;
    }
    let ds =
        Dataset::load(&dir, &BTreeMap::from([(TaskName::PickCup, 0..2)]), StatsScope::Embodiment)?;
    assert_eq!((ds.num_episodes(), ds.num_windows()), (2, 9));
    let three =
        Dataset::load(&dir, &BTreeMap::from([(TaskName::PickCup, 1..3)]), StatsScope::Embodiment)?;
    assert_eq!((three.num_episodes(), three.num_windows()), (2, 11));
    let err = Dataset::load(
        &dir,
        &BTreeMap::from([(TaskName::PickCup, 0..2), (TaskName::Pour, 0..2)]),
        StatsScope::Embodiment,
    )
    .err()
    .unwrap();
    assert!(format!("{err:#}").contains("no in_distribution episodes of task pour"), "{err:#}");
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

#[test]
fn episodes_in_another_layout_are_refused() {
    let mut r = synthetic(TaskName::PickCup, 0, 4, 16);
    r.meta.action_mode = "joint".into();
    let err = Dataset::from_records(vec![r], StatsScope::Embodiment).err().unwrap();
    assert!(format!("{err:#}").contains("pick_cup seed 0: action_mode 'joint'"), "{err:#}");
}

#[test]
fn relative_chunks_are_measured_from_the_windows_last_state() -> Result<()> {
    let records =
        vec![synthetic(TaskName::Stirring, 0, 9, 8), synthetic(TaskName::Stirring, 1, 7, 8)];
    let (h, n) = (2, 4);
    let ds = Dataset::from_records(records.clone(), StatsScope::Task)?
        .with_action_frame(ActionFrame::Relative, n)?;
    let stats = ds.standardizer().for_task(EMBODIMENT, "stirring")?;
    assert_eq!(stats.frame, ActionFrame::Relative);
    let prompts = PromptEncoder::words_of_tasks();
    let names = layout::action_spec(ActionMode::EndEffector).element_names;
    let state_names = layout::proprio_spec().element_names;
    let at = |names: &[String], name: &str| names.iter().position(|n| n == name).unwrap();
    let mut spans = vec![];
    for window in 0..ds.num_windows() {
        let batch =
            ds.batch(&[Sample { window, prompt: 0, copy: 0 }], h, n, &prompts, &Device::Cpu)?;
        let chunk = batch.action.to_vec3::<f32>()?.remove(0);
        let (e, t) = ds.windows[window];
        let win = window_of_episode(&ds, e, t, h, n);
        let now = &records[e].frames[t].proprio;
        for (row, &f) in chunk.iter().zip(&win) {
            assert!(row.iter().all(|v| (-1.0 - 1e-5..=1.0 + 1e-5).contains(v)), "{row:?}");
            // Back through the statistics and the window's last state: the recorded action.
            let back = stats.from_frame(&stats.action.destandardize(row)?, now)?;
            let raw = &records[e].frames[f].action;
            assert!(back.iter().zip(raw).all(|(a, b)| (a - b).abs() < 1e-5), "{back:?} vs {raw:?}");
            // In the relative frame a position is the recorded one minus the tool centre point.
            let x = stats.action.destandardize(row)?[at(&names, "left.ee_pos.x")];
            let want = raw[at(&names, "left.ee_pos.x")] - now[at(&state_names, "left.ee_pos.x")];
            assert!((x - want).abs() < 1e-5);
            spans.push(x);
        }
    }
    // The fitted range is the relative positions' own: its ends are reached.
    let (lo, hi) = spans.iter().fold((f32::MAX, f32::MIN), |(l, h), &x| (l.min(x), h.max(x)));
    let i = at(&names, "left.ee_pos.x");
    assert!((stats.action.min[i] - lo).abs() < 1e-5 && (stats.action.max[i] - hi).abs() < 1e-5);
    // Absolute statistics are left as they were.
    let plain = Dataset::from_records(records, StatsScope::Task)?;
    let before = plain.standardizer().clone();
    assert_eq!(&before, plain.with_action_frame(ActionFrame::Absolute, n)?.standardizer());
    Ok(())
}

fn window_of_episode(ds: &Dataset, e: usize, t: usize, h: usize, n: usize) -> Vec<usize> {
    window(ds.episodes[e].action.len(), t, h, n).actions
}
