//! How well a trained policy reproduces its demonstrations: sampled action chunks against the
//! recorded ones on training windows, in standardized units. A learning check that needs no
//! simulator; success rates come from the eval stage.
//!
//! Samples are draws, not means: a model that ignores its observations and samples the actions'
//! marginal scores about twice the all-zero baseline; only a well-conditioned one goes below it.

use anyhow::Result;
use candle_core::{Device, Tensor};
use policies::policy::{Batch, Policy};
use rand::SeedableRng;
use rand::rngs::SmallRng;

use super::dataset::Dataset;
use super::language::PromptEncoder;

/// Windows scored (one batch, drawn with a fixed seed).
pub const WINDOWS: usize = 32;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitError {
    /// Mean squared error of the sampled chunks over real steps and active slots.
    pub mse: f32,
    /// The same for an all-zero prediction (the mean of the standardized range): the scale.
    pub zero_mse: f32,
}

/// Masked mean of (a - b)^2 over the batch's real action steps and active slots.
fn masked_mse(a: &Tensor, b: &Tensor, batch: &Batch) -> Result<f32> {
    let (n, s) = (batch.action.dim(0)?, batch.action.dim(1)?);
    let mut w = batch.action_pad.reshape((n, s, 1))?;
    if let Some(m) = &batch.action_mask {
        w = w.broadcast_mul(&m.reshape((1, 1, m.elem_count()))?)?;
    }
    let w = w.broadcast_as(a.shape())?;
    let err = (a - b)?.sqr()?.mul(&w)?.sum_all()?.to_scalar::<f32>()?;
    Ok(err / w.sum_all()?.to_scalar::<f32>()?.max(1.0))
}

/// Samples chunks with `policy`'s current weights on [`WINDOWS`] windows of `data`.
pub fn fit_error(
    policy: &dyn Policy,
    data: &Dataset,
    prompts: &PromptEncoder,
    h: usize,
    n: usize,
    seed: u64,
) -> Result<FitError> {
    let dev = Device::Cpu;
    let samples = data.sample(&mut SmallRng::seed_from_u64(seed), WINDOWS, 0.0);
    let batch = data.batch(&samples, h, n, prompts, &dev)?;
    let chunk = policy.act(&batch.obs, &batch.prompt)?;
    let zeros = batch.action.zeros_like()?;
    Ok(FitError {
        mse: masked_mse(&chunk, &batch.action, &batch)?,
        zero_mse: masked_mse(&zeros, &batch.action, &batch)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use policies::policy::{Camera, ObsWindow, Prompt};

    #[test]
    fn mse_counts_only_real_steps_and_active_slots() -> Result<()> {
        let dev = Device::Cpu;
        let z = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &dev);
        let batch = Batch {
            obs: ObsWindow {
                cameras: vec![Camera::Pixels(z(&[1, 1, 3, 2, 2])?)],
                proprio: z(&[1, 1, 2])?,
                proprio_mask: z(&[2])?,
                embodiment: None,
            },
            prompt: Prompt::Tokens {
                ids: Tensor::zeros((1, 1), DType::U32, &dev)?,
                mask: z(&[1, 1])?,
            },
            action: z(&[1, 2, 2])?,
            action_pad: Tensor::new(&[[1f32, 0.0]], &dev)?,
            action_mask: Some(Tensor::new(&[1f32, 0.0], &dev)?),
            action_history: None,
        };
        // Only entry [0, 0, 0] counts: step 1 is padding, slot 1 inactive.
        let pred = Tensor::new(&[[[2f32, 9.0], [9.0, 9.0]]], &dev)?;
        assert_eq!(masked_mse(&pred, &batch.action, &batch)?, 4.0);
        Ok(())
    }
}
