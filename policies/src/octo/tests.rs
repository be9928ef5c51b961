use rand::SeedableRng;

use super::*;
use crate::diffusion::timestep_tensor;
use crate::policy::LoadablePolicy;
use crate::testing::{self, Sizes, max_diff};

const SIZES: Sizes = Sizes {
    cameras: 2,
    image: 32,
    obs_horizon: 2,
    action_horizon: 4,
    proprio_dim: 5,
    action_dim: 3,
    vocab: 9,
};

fn tiny() -> OctoConfig {
    OctoConfig {
        dim: 16,
        num_heads: 2,
        layers: 2,
        mlp_dim: 32,
        obs_horizon: 2,
        action_horizon: 4,
        proprio_dim: 5,
        action_dim: 3,
        num_cameras: 2,
        image_size: 32,
        stem_widths: [4, 4, 8, 8],
        stem_features: 8,
        language: LanguageInput::Learned { vocab_size: 9, dim: 8 },
        head_dim: 16,
        head_blocks: 2,
        time_dim: 8,
        ..OctoConfig::paper()
    }
}

#[test]
fn octo_paper_size_and_sampler() -> Result<()> {
    let model = Octo::new(OctoConfig::paper(), &Device::Cpu)?;
    println!("Octo paper: {} parameters", model.num_params());
    // Octo-Base is 93M; ours adds a proprio token, has 4 camera stems and a wider action chunk.
    assert!((85_000_000..100_000_000).contains(&model.num_params()), "{}", model.num_params());
    assert_eq!(model.sampler.timesteps(), (0..20).rev().collect::<Vec<_>>().as_slice());
    Ok(())
}

#[test]
fn octo_block_causal_mask() -> Result<()> {
    // 2 prompt tokens, 2 steps of [obs, obs, readout].
    let m = block_causal(2, 2, 3);
    let rows: Vec<String> =
        m.iter().map(|r| r.iter().map(|&a| if a { '1' } else { '.' }).collect()).collect();
    assert_eq!(
        rows,
        [
            "11......", // prompt: prompt only
            "11......", "1111....", // obs step 0: prompt, obs of step 0
            "1111....", "11111...", // readout 0: prompt, obs step 0, itself
            "1111.11.", // obs step 1: prompt, obs of steps 0 and 1
            "1111.11.", "11111111", // readout 1: ... and the readouts of steps 0 and 1
        ]
    );
    // And the model obeys it: changing step 1's images leaves every step-0 output alone.
    let model = Octo::new(tiny(), &Device::Cpu)?;
    let b = testing::batch(&SIZES, 2, 1, 3)?;
    let other = testing::batch(&SIZES, 2, 1, 4)?;
    let mut obs = b.obs.clone();
    obs.cameras[0] = match (&b.obs.cameras[0], &other.obs.cameras[0]) {
        (crate::policy::Camera::Pixels(a), crate::policy::Camera::Pixels(o)) => {
            crate::policy::Camera::Pixels(Tensor::cat(
                &[a.narrow(1, 0, 1)?, o.narrow(1, 1, 1)?],
                1,
            )?)
        }
        _ => unreachable!(),
    };
    let (x0, x1) =
        (model.transformer(&b.obs, &b.prompt, None)?, model.transformer(&obs, &b.prompt, None)?);
    let s = tiny().tokens_per_step(3);
    let l = 3;
    assert_eq!(max_diff(&x0.narrow(1, 0, l + s)?, &x1.narrow(1, 0, l + s)?), 0.0);
    assert!(max_diff(&x0.narrow(1, l + s, s)?, &x1.narrow(1, l + s, s)?) > 1e-4);
    Ok(())
}

#[test]
fn octo_mask_groups_with_and_without_repeated_task_tokens() -> Result<()> {
    // One camera of one token, a two-token prompt whose second token is padding, h = 2.
    let dev = Device::Cpu;
    let vision = BaselineVision::Tokens { dim: 4, per_camera: 1, encoder: Default::default() };
    let obs = ObsWindow {
        cameras: vec![crate::policy::Camera::Tokens(Tensor::ones((1, 2, 1, 4), DType::F32, &dev)?)],
        proprio: Tensor::zeros((1, 2, 5), DType::F32, &dev)?,
        proprio_mask: Tensor::ones(5, DType::F32, &dev)?,
        embodiment: None,
    };
    let prompt = Prompt::Tokens {
        ids: Tensor::new(&[[1u32, 2]], &dev)?,
        mask: Tensor::new(&[[1f32, 0.0]], &dev)?,
    };
    let groups = |repeat_task_tokens: bool| -> Result<Vec<String>> {
        let cfg = OctoConfig { num_cameras: 1, vision, repeat_task_tokens, ..tiny() };
        let (_, mask) = Octo::new(cfg, &dev)?.sequence(&obs, &prompt)?;
        Ok(mask
            .squeeze(0)?
            .squeeze(0)?
            .to_vec2::<f32>()?
            .iter()
            .map(|r| r.iter().map(|&v| if v == 0.0 { '1' } else { '.' }).collect())
            .collect())
    };
    // Columns: prompt T0 T1(pad); step 0: image, proprio, readout; step 1: the same.
    assert_eq!(
        groups(false)?,
        [
            "1.......", "1.......", // the prompt sees its real token
            "1.11....", "1.11....", // step 0's observations
            "1.111...", // readout 0
            "1.11.11.", "1.11.11.", // step 1's observations
            "1.111111", // readout 1: every observation and both readouts
        ]
    );
    // Octo's pretraining layout: each step's observations are followed by a copy of the
    // prompt, [image, proprio, T0', T1'(pad)], then the readout; the copies are observation
    // tokens of their step.
    assert_eq!(
        groups(true)?,
        [
            "1...........",
            "1...........",
            "1.111.......",
            "1.111.......",
            "1.111.......",
            "1.111.......",
            "1.111.1.....",
            "1.111..111..",
            "1.111..111..",
            "1.111..111..",
            "1.111..111..",
            "1.111.1111.1",
        ]
    );
    Ok(())
}

#[test]
fn octo_every_variable_learns() -> Result<()> {
    let model = Octo::new(tiny(), &Device::Cpu)?;
    testing::every_variable_learns(&model, &testing::batch(&SIZES, 3, 1, 7)?)
}

#[test]
fn octo_overfits_a_tiny_dataset() -> Result<()> {
    let cfg = OctoConfig { num_cameras: 1, dim: 32, head_dim: 64, time_dim: 16, ..tiny() };
    let model = Octo::new(cfg, &Device::Cpu)?;
    let sizes = Sizes { cameras: 1, ..SIZES };
    // Full 20-step chains are not checked: the first step multiplies the eps error by
    // 1 / sqrt(alpha_19) = 31.6 (beta clipped at 0.999), and after 600 steps its RMS is
    // ~0.25, so samples hit the +-5 clip. One-step x0 estimates from t = 10 are checked.
    testing::overfits(&model, &sizes, 600, 3e-3, 4.0, false)?;
    let eval = testing::batch(&sizes, 3, 1, 42)?;
    let emb = model.readout_embedding(&eval.obs, &eval.prompt, None)?;
    let mut rng = SmallRng::seed_from_u64(1);
    let noise = crate::rng::randn(&mut rng, eval.action.shape(), &Device::Cpu)?;
    let t = 10;
    let abar = model.schedule.alphas_cumprod()[t] as f64;
    let x_t = model.schedule.add_noise(&eval.action, &noise, &[t; 3])?;
    let eps = model.predict_noise(&emb, &x_t, &timestep_tensor(t, 3, &Device::Cpu)?, None)?;
    let x0 = ((x_t - (eps * (1.0 - abar).sqrt())?)? / abar.sqrt())?;
    for i in 0..3 {
        let row: Vec<f32> = (0..3)
            .map(|j| Ok(max_diff(&x0.get(i)?, &eval.action.get(j)?)))
            .collect::<Result<_>>()?;
        println!("x0 estimate {i}: max |err| to each chunk {row:?}");
        assert!(
            (0..3).all(|j| j == i || row[j] > row[i]),
            "estimate {i} is not nearest its own chunk"
        );
    }
    Ok(())
}

#[test]
fn octo_noise_copies_equal_repeated_windows() -> Result<()> {
    let dev = Device::Cpu;
    let cfg = |k| OctoConfig { recipe: Some(testing::recipe(k)), ..tiny() };
    let b = testing::batch(&SIZES, 2, 1, 3)?;
    let (copies, plain) = (Octo::new(cfg(3), &dev)?, Octo::new(cfg(1), &dev)?);
    assert_eq!(copies.sampler.timesteps(), &[84, 72, 60, 48, 36, 24, 12, 0]);
    testing::noise_copies_equal_repeated_windows(&copies, &plain, &b, 3)
}

#[test]
fn octo_trains_every_window_step_on_its_own_chunk() -> Result<()> {
    // h = 2: step 0's chunk is [history action, chunk[..n-1]], step 1's the batch's chunk.
    // Changing the history moves the loss (so step 0's readout is trained); where step 0's
    // observation is before the episode start its chunk is masked out.
    let model = Octo::new(tiny(), &Device::Cpu)?;
    let b = testing::batch(&SIZES, 2, 1, 3)?;
    let loss = |b: &Batch| -> Result<f32> {
        Ok(model.loss(b, &mut SmallRng::seed_from_u64(1))?.to_scalar::<f32>()?)
    };
    let with_history = |action: &Tensor, pad: &Tensor| Batch {
        action_history: Some(ActionHistory { action: action.clone(), pad: pad.clone() }),
        ..b.clone()
    };
    let hist = b.action_history.as_ref().expect("h = 2 has a history");
    let moved = (&hist.action + 0.5)?;
    let (base, changed) = (loss(&b)?, loss(&with_history(&moved, &hist.pad))?);
    assert!((base - changed).abs() > 1e-6, "step 0's chunk does not reach the loss");
    let padded = Tensor::zeros((2, 1), DType::F32, &Device::Cpu)?;
    let (a, c) =
        (loss(&with_history(&hist.action, &padded))?, loss(&with_history(&moved, &padded))?);
    assert_eq!(a, c, "a padded step's chunk still counts");
    assert!((a - base).abs() > 1e-6, "padding step 0 changes nothing");
    // A wrongly shaped history is refused, naming the field.
    let short = hist.action.narrow(2, 0, 2)?;
    let err = model.loss(&with_history(&short, &hist.pad), &mut SmallRng::seed_from_u64(1));
    let msg = err.err().unwrap().to_string();
    assert!(msg.contains("action_history") && msg.contains("got"), "{msg}");
    Ok(())
}

#[test]
fn octo_save_load_round_trip() -> Result<()> {
    let dev = Device::Cpu;
    testing::save_load_round_trip(&Octo::new(tiny(), &dev)?, &Octo::new(tiny(), &dev)?, &SIZES)
}
