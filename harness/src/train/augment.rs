//! Training-batch augmentations: hidden or jittered proprioception and shifted images, each
//! drawn from the step's random stream.

use anyhow::{Result, bail};
use candle_core::Tensor;
use policies::policy::{Batch, Camera};
use rand::Rng;

/// Hides each window's proprioception with probability `p`: its row of the now [B, P]
/// proprio mask is zeroed, as for an embodiment that reports no state. The idea it tests: a
/// window's own state and velocity predict most of its chunk (an arm in motion keeps moving),
/// so a model trained on full state may learn little from the cameras, which alone say where
/// the object is and which arm should go; on the hidden windows nothing else can.
pub fn hide_proprio(batch: &mut Batch, p: f64, rng: &mut impl Rng) -> Result<()> {
    let b = batch.action.dim(0)?;
    let keep: Vec<f32> = (0..b).map(|_| if rng.random_bool(p) { 0.0 } else { 1.0 }).collect();
    let keep = Tensor::from_vec(keep, (b, 1), batch.action.device())?;
    batch.obs.proprio_mask = keep.broadcast_mul(&batch.obs.proprio_mask.unsqueeze(0)?)?;
    Ok(())
}

/// Initial-state noise augmentation: each window's proprioception [B, h, slots] moves by its
/// own Gaussian offset, `scale[w * slots + k]` standard deviations in window w's slot k, the
/// same at all h frames (so the window's velocity, the difference between its frames, is
/// kept). With each window's scale a multiple of its statistics' row of
/// [`Dataset::initial_state_spread`](super::dataset::Dataset::initial_state_spread), a state says where the arm is, to within that spread, but
/// no longer which episode it came from.
pub fn jitter_proprio(batch: &mut Batch, scale: &[f32], rng: &mut impl Rng) -> Result<()> {
    let (b, _, p) = batch.obs.proprio.dims3()?;
    if scale.len() != b * p {
        bail!("proprio noise: {} slot scales for {b} windows of {p} proprio slots", scale.len());
    }
    let offsets: Vec<f32> = scale.iter().map(|s| s * policies::rng::normal_f32(rng)).collect();
    let offsets = Tensor::from_vec(offsets, (b, 1, p), batch.obs.proprio.device())?;
    batch.obs.proprio = batch.obs.proprio.broadcast_add(&offsets)?;
    Ok(())
}

/// Random-shift augmentation (DrQ; Diffusion Policy's random crop): every camera of every
/// window moves by its own (dx, dy), each drawn from [-max, max], the same for all h frames of
/// the window; pixels shifted in from outside repeat the edge. On 50 scenes per task the model
/// learned the scenes rather than where the object is (`results/ablations/pick_cup_long/`).
pub fn shift_images(batch: &mut Batch, max: usize, rng: &mut impl Rng) -> Result<()> {
    let m = max as i64;
    for cam in &mut batch.obs.cameras {
        let Camera::Pixels(px) = cam else {
            bail!("train.image_shift needs pixel cameras; this model takes frozen-encoder tokens");
        };
        let (b, t, c, h, w) = px.dims5()?;
        let src = px.flatten_all()?.to_vec1::<f32>()?;
        let mut dst = vec![0f32; src.len()];
        let window = t * c * h * w;
        for (s, d) in src.chunks_exact(window).zip(dst.chunks_exact_mut(window)) {
            let (dx, dy) = (rng.random_range(-m..=m), rng.random_range(-m..=m));
            let from =
                |i: usize, n: usize, by: i64| (i as i64 + by).clamp(0, n as i64 - 1) as usize;
            for (sp, dp) in s.chunks_exact(h * w).zip(d.chunks_exact_mut(h * w)) {
                for y in 0..h {
                    let row = &sp[from(y, h, dy) * w..][..w];
                    for (x, v) in dp[y * w..][..w].iter_mut().enumerate() {
                        *v = row[from(x, w, dx)];
                    }
                }
            }
        }
        *px = Tensor::from_vec(dst, (b, t, c, h, w), px.device())?;
    }
    Ok(())
}
