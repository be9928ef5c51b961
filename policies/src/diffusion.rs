//! Diffusion: the `squaredcos_cap_v2` schedule, DDPM forward noising with the epsilon-prediction
//! loss, and two samplers whose formulas follow diffusers' `DDIMScheduler` (eta = 0) and
//! `DDPMScheduler` (fixed_small or fixed_large variance) exactly, including their timestep quirks.

use candle_core::{Device, Result, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Cumulative signal levels abar_t of a training schedule.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSchedule {
    betas: Vec<f32>,
    alphas_cumprod: Vec<f32>,
}

impl NoiseSchedule {
    /// diffusers' `betas_for_alpha_bar` with the cosine alpha-bar (Nichol & Dhariwal 2021):
    /// betas and abar = cumprod(1 - beta) in f64, both stored as f32. This reproduces the reference
    /// values in baselines.md (abar_999 = 2.428767e-9); a cumprod over f32-rounded betas (torch's
    /// float32 path) gives 2.428735e-9: 1.3e-5 relative at t = 999, at most 1.4e-6 elsewhere.
    pub fn squaredcos_cap_v2(num_train_timesteps: usize) -> Self {
        let n = num_train_timesteps as f64;
        let abar = |s: f64| ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let betas64: Vec<f64> = (0..num_train_timesteps)
            .map(|i| (1.0 - abar((i + 1) as f64 / n) / abar(i as f64 / n)).min(0.999))
            .collect();
        let betas = betas64.iter().map(|&b| b as f32).collect();
        let mut acc = 1f64;
        let alphas_cumprod = betas64
            .iter()
            .map(|b| {
                acc *= 1.0 - b;
                acc as f32
            })
            .collect();
        Self { betas, alphas_cumprod }
    }

    pub fn num_train_timesteps(&self) -> usize {
        self.betas.len()
    }

    pub fn betas(&self) -> &[f32] {
        &self.betas
    }

    pub fn alphas_cumprod(&self) -> &[f32] {
        &self.alphas_cumprod
    }

    /// Forward process q(x_t | x_0): sqrt(abar_t) x0 + sqrt(1 - abar_t) noise, one timestep per
    /// batch element (`x0`, `noise`: [B, ...]).
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, timesteps: &[usize]) -> Result<Tensor> {
        let b = x0.dim(0)?;
        if timesteps.len() != b {
            candle_core::bail!("add_noise: {} timesteps for a batch of {b}", timesteps.len());
        }
        let mut shape = vec![1; x0.rank()];
        shape[0] = b;
        let coef = |f: fn(f32) -> f32| -> Result<Tensor> {
            let v: Vec<f32> = timesteps.iter().map(|&t| f(self.alphas_cumprod[t])).collect();
            Tensor::from_vec(v, shape.as_slice(), x0.device())?.to_dtype(x0.dtype())
        };
        x0.broadcast_mul(&coef(f32::sqrt)?)? + noise.broadcast_mul(&coef(|a| (1.0 - a).sqrt())?)?
    }

    /// Training timesteps in [0, N): t = floor(N u^(1/power)) for uniform u. Power 1 is DDPM's
    /// uniform draw (the same draws as ever); power > 1 favours the noisiest steps, with density
    /// rising as (t/N)^(power - 1), the Beta(power, 1) that pi0 draws its flow-matching times
    /// from. There the noisy chunk tells the network nothing and the observation everything.
    pub fn sample_timesteps<R: Rng + ?Sized>(
        &self,
        rng: &mut R,
        batch: usize,
        power: f64,
    ) -> Vec<usize> {
        let n = self.num_train_timesteps();
        if power == 1.0 {
            return (0..batch).map(|_| rng.random_range(0..n)).collect();
        }
        (0..batch)
            .map(|_| {
                let u: f64 = rng.random();
                ((n as f64 * u.powf(1.0 / power)) as usize).min(n - 1)
            })
            .collect()
    }
}

/// The MSE between the network's output and its target (the noise, or x0: [`Prediction`]),
/// averaged over the entries where `weight` (broadcastable to `pred`, e.g. an action padding
/// mask [B, n, 1]) is non-zero.
pub fn denoising_loss(pred: &Tensor, target: &Tensor, weight: Option<&Tensor>) -> Result<Tensor> {
    let sq = (pred - target)?.sqr()?;
    match weight {
        None => sq.mean_all(),
        Some(w) => {
            let w = w.to_dtype(sq.dtype())?.broadcast_as(sq.shape())?;
            (sq * &w)?.sum_all()? / w.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64
        }
    }
}

/// How inference timesteps are chosen among the training timesteps (diffusers' names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Spacing {
    Leading,
    Trailing,
    Linspace,
}

/// What the denoising network outputs (diffusers' `prediction_type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prediction {
    /// The added noise eps (DDPM; the paper's and the baselines' choice).
    #[default]
    Epsilon,
    /// The clean sample x0 itself: early in training a plain regression target, so a short
    /// schedule gets usable chunks sooner.
    Sample,
}

impl Prediction {
    /// The training target for the network output given the clean sample and the noise.
    pub fn target<'a>(self, x0: &'a Tensor, noise: &'a Tensor) -> &'a Tensor {
        match self {
            Prediction::Epsilon => noise,
            Prediction::Sample => x0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DdimConfig {
    pub num_inference_steps: usize,
    /// What the network predicts; absent in older configs, which predicted eps.
    #[serde(default)]
    pub prediction: Prediction,
    pub spacing: Spacing,
    pub steps_offset: usize,
    pub clip_sample: bool,
    pub clip_sample_range: f32,
    pub set_alpha_to_one: bool,
}

impl DdimConfig {
    /// `num_inference_steps` steps spaced as `spacing` says, with diffusers' DDIMScheduler
    /// defaults otherwise: no offset, samples clipped to [-1, 1], the final alpha set to one.
    pub fn diffusers(num_inference_steps: usize, prediction: Prediction, spacing: Spacing) -> Self {
        Self {
            num_inference_steps,
            prediction,
            spacing,
            steps_offset: 0,
            clip_sample: true,
            clip_sample_range: 1.0,
            set_alpha_to_one: true,
        }
    }
}

/// The diffusion settings every policy of the controlled comparison trains and samples with, in
/// place of its authors' own, so that the comparison varies the networks and not the recipe.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionRecipe {
    /// Steps of the squaredcos_cap_v2 training schedule ([`NoiseSchedule::squaredcos_cap_v2`]).
    pub train_timesteps: usize,
    /// Training timesteps are drawn by [`NoiseSchedule::sample_timesteps`] with this power:
    /// 1 is uniform, above 1 favours the noisiest steps.
    pub timestep_power: f64,
    /// Noisy copies of each window's chunk per training step, each with its own timestep and
    /// noise; the observation is encoded once and only the conditioning it yields is repeated.
    pub noise_samples: usize,
    /// The DDIM sampler at act. Its `prediction` (eps, or x0 "sample") is also the training
    /// target.
    pub sampler: DdimConfig,
}

impl DiffusionRecipe {
    /// Refuses settings no policy can train with.
    pub fn validate(&self) -> crate::error::Result<()> {
        use crate::error::invalid;
        if self.train_timesteps == 0 {
            return Err(invalid("recipe.train_timesteps", "must be at least 1, got 0"));
        }
        if !(self.timestep_power.is_finite() && self.timestep_power > 0.0) {
            let got = self.timestep_power;
            return Err(invalid("recipe.timestep_power", format!("must be positive, got {got}")));
        }
        if self.noise_samples == 0 {
            return Err(invalid("recipe.noise_samples", "must be at least 1, got 0"));
        }
        let (s, n) = (self.sampler.num_inference_steps, self.train_timesteps);
        if s == 0 || s > n {
            return Err(invalid(
                "recipe.sampler.num_inference_steps",
                format!("must be in 1..={n} (recipe.train_timesteps), got {s}"),
            ));
        }
        Ok(())
    }
}

/// Deterministic DDIM (eta = 0).
#[derive(Debug, Clone)]
pub struct Ddim {
    alphas_cumprod: Vec<f32>,
    timesteps: Vec<usize>,
    final_alpha_cumprod: f32,
    step_stride: usize,
    cfg: DdimConfig,
}

/// diffusers' `set_timesteps` for N training and S inference steps.
fn inference_timesteps(n: usize, s: usize, spacing: Spacing, steps_offset: usize) -> Vec<usize> {
    match spacing {
        Spacing::Leading => (0..s).rev().map(|j| j * (n / s) + steps_offset).collect(),
        Spacing::Trailing => {
            let ratio = n as f64 / s as f64;
            // np.round(np.arange(N, 0, -N/S)) - 1
            (0..s).map(|j| round_half_even(n as f64 - j as f64 * ratio) as usize - 1).collect()
        }
        Spacing::Linspace => (0..s)
            .rev()
            .map(|j| round_half_even(j as f64 * (n - 1) as f64 / (s - 1).max(1) as f64) as usize)
            .collect(),
    }
}

/// numpy's round (half to even).
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 { 2.0 * (x / 2.0).round() } else { r }
}

impl Ddim {
    pub fn new(schedule: &NoiseSchedule, cfg: DdimConfig) -> Result<Self> {
        let n = schedule.num_train_timesteps();
        if cfg.num_inference_steps == 0 || cfg.num_inference_steps > n {
            candle_core::bail!(
                "DDIM: {} inference steps for {n} training steps",
                cfg.num_inference_steps
            );
        }
        let timesteps =
            inference_timesteps(n, cfg.num_inference_steps, cfg.spacing, cfg.steps_offset);
        if let Some(&t) = timesteps.iter().find(|&&t| t >= n) {
            candle_core::bail!(
                "DDIM: timestep {t} out of range for {n} training steps (steps_offset too large)"
            );
        }
        let abar = schedule.alphas_cumprod();
        Ok(Self {
            alphas_cumprod: abar.to_vec(),
            final_alpha_cumprod: if cfg.set_alpha_to_one { 1.0 } else { abar[0] },
            step_stride: n / cfg.num_inference_steps,
            timesteps,
            cfg,
        })
    }

    /// The inference timesteps, from noisiest to cleanest.
    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    /// abar at the step after `t`: diffusers takes prev = t - N // S for every spacing.
    pub fn alpha_cumprod_prev(&self, t: usize) -> f32 {
        match t.checked_sub(self.step_stride) {
            Some(prev) => self.alphas_cumprod[prev],
            None => self.final_alpha_cumprod,
        }
    }

    /// One step x_t -> x_prev given the network output (`prediction`: eps or x0).
    pub fn step(&self, out: &Tensor, t: usize, x: &Tensor) -> Result<Tensor> {
        let a_t = self.alphas_cumprod[t] as f64;
        let a_prev = self.alpha_cumprod_prev(t) as f64;
        let (mut x0, eps) = match self.cfg.prediction {
            Prediction::Epsilon => {
                (((x - (out * (1.0 - a_t).sqrt())?)? / a_t.sqrt())?, out.clone())
            }
            Prediction::Sample => (out.clone(), ((x - (out * a_t.sqrt())?)? / (1.0 - a_t).sqrt())?),
        };
        if self.cfg.clip_sample {
            let c = self.cfg.clip_sample_range as f64;
            x0 = x0.clamp(-c, c)?;
        }
        // eta = 0: sigma = 0, and eps is not recomputed from the clipped x0 (as diffusers).
        (x0 * a_prev.sqrt())? + (eps * (1.0 - a_prev).sqrt())?
    }

    /// Runs the full chain from `x` (pure noise); `eps_fn(x_t, t)` predicts the noise.
    pub fn sample<E: From<candle_core::Error>>(
        &self,
        mut x: Tensor,
        mut eps_fn: impl FnMut(&Tensor, usize) -> std::result::Result<Tensor, E>,
    ) -> std::result::Result<Tensor, E> {
        for &t in &self.timesteps {
            let eps = eps_fn(&x, t)?;
            x = self.step(&eps, t, &x)?;
        }
        Ok(x)
    }
}

/// The variance of each ancestral step (diffusers' `variance_type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DdpmVariance {
    /// The posterior variance (1 - abar_prev) / (1 - abar_t) beta_t (Diffusion Policy).
    FixedSmall,
    /// beta_t itself (Octo's sampler).
    FixedLarge,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DdpmConfig {
    pub num_inference_steps: usize,
    pub variance: DdpmVariance,
    pub clip_sample: bool,
    pub clip_sample_range: f32,
    /// Octo clips the running sample to +-c after every step.
    pub clip_x: Option<f32>,
}

/// Ancestral DDPM sampling, "leading" timesteps. With `clip_sample` off, the posterior mean
/// equals Octo's 1/sqrt(alpha_t) (x_t - beta_t / sqrt(1 - abar_t) eps).
#[derive(Debug, Clone)]
pub struct Ddpm {
    alphas_cumprod: Vec<f32>,
    timesteps: Vec<usize>,
    step_stride: usize,
    cfg: DdpmConfig,
}

impl Ddpm {
    pub fn new(schedule: &NoiseSchedule, cfg: DdpmConfig) -> Result<Self> {
        let n = schedule.num_train_timesteps();
        if cfg.num_inference_steps == 0 || cfg.num_inference_steps > n {
            candle_core::bail!(
                "DDPM: {} inference steps for {n} training steps",
                cfg.num_inference_steps
            );
        }
        Ok(Self {
            alphas_cumprod: schedule.alphas_cumprod().to_vec(),
            timesteps: inference_timesteps(n, cfg.num_inference_steps, Spacing::Leading, 0),
            step_stride: n / cfg.num_inference_steps,
            cfg,
        })
    }

    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    /// One ancestral step; `noise` ~ N(0, I) is used only when t > 0.
    pub fn step(&self, eps: &Tensor, t: usize, x: &Tensor, noise: &Tensor) -> Result<Tensor> {
        let a_t = self.alphas_cumprod[t] as f64;
        let a_prev = t.checked_sub(self.step_stride).map_or(1.0, |p| self.alphas_cumprod[p] as f64);
        let (b_t, b_prev) = (1.0 - a_t, 1.0 - a_prev);
        let cur_alpha = a_t / a_prev;
        let cur_beta = 1.0 - cur_alpha;
        let mut x0 = ((x - (eps * b_t.sqrt())?)? / a_t.sqrt())?;
        if self.cfg.clip_sample {
            let c = self.cfg.clip_sample_range as f64;
            x0 = x0.clamp(-c, c)?;
        }
        let mean =
            ((x0 * (a_prev.sqrt() * cur_beta / b_t))? + (x * (cur_alpha.sqrt() * b_prev / b_t))?)?;
        let mut out = if t > 0 {
            let variance = match self.cfg.variance {
                DdpmVariance::FixedSmall => (b_prev / b_t * cur_beta).max(1e-20),
                DdpmVariance::FixedLarge => cur_beta,
            };
            (mean + (noise * variance.sqrt())?)?
        } else {
            mean
        };
        if let Some(c) = self.cfg.clip_x {
            out = out.clamp(-c as f64, c as f64)?;
        }
        Ok(out)
    }

    pub fn sample<R: Rng + ?Sized, E: From<candle_core::Error>>(
        &self,
        mut x: Tensor,
        rng: &mut R,
        mut eps_fn: impl FnMut(&Tensor, usize) -> std::result::Result<Tensor, E>,
    ) -> std::result::Result<Tensor, E> {
        for &t in &self.timesteps {
            let eps = eps_fn(&x, t)?;
            let noise = crate::rng::randn(rng, x.shape(), x.device())?.to_dtype(x.dtype())?;
            x = self.step(&eps, t, &x, &noise)?;
        }
        Ok(x)
    }
}

/// The per-sample timestep tensor [B] fed to a noise network.
pub fn timestep_tensor(t: usize, batch: usize, dev: &Device) -> Result<Tensor> {
    Tensor::full(t as f32, batch, dev)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    fn ddim(s: usize, spacing: Spacing) -> Ddim {
        let cfg = DdimConfig::diffusers(s, Prediction::Epsilon, spacing);
        Ddim::new(&NoiseSchedule::squaredcos_cap_v2(1000), cfg).unwrap()
    }

    #[test]
    fn cosine_schedule_matches_reference_values() {
        let s = NoiseSchedule::squaredcos_cap_v2(1000);
        let (b, a) = (s.betas(), s.alphas_cumprod());
        for (got, want) in
            [(b[0], 4.128422e-5), (b[999], 0.999), (a[0], 0.99995872), (a[999], 2.428767e-9)]
        {
            assert!(rel(got as f64, want) < 1e-6, "{got} vs {want}");
        }
    }

    #[test]
    fn ddim_leading_timesteps_and_alphas() {
        let d = ddim(7, Spacing::Leading);
        assert_eq!(d.timesteps(), &[852, 710, 568, 426, 284, 142, 0]);
        let want = [
            5.157164e-2,
            1.895044e-1,
            3.872810e-1,
            6.067922e-1,
            8.057408e-1,
            9.457917e-1,
            0.99995872,
        ];
        for (&t, w) in d.timesteps().iter().zip(want) {
            assert!(
                rel(d.alphas_cumprod[t] as f64, w) < 1e-6,
                "abar[{t}] = {} vs {w}",
                d.alphas_cumprod[t]
            );
        }
        // prev = t - N // S: each step lands on the next inference timestep, the last on abar = 1.
        for w in d.timesteps().windows(2) {
            assert_eq!(d.alpha_cumprod_prev(w[0]), d.alphas_cumprod[w[1]]);
        }
        assert_eq!(d.alpha_cumprod_prev(0), 1.0);
    }

    #[test]
    fn other_spacings_and_offsets() {
        assert_eq!(ddim(7, Spacing::Trailing).timesteps(), &[999, 856, 713, 570, 428, 285, 142]);
        // DiT-Policy: 100 train steps, 8 eval steps, leading.
        let cfg = DdimConfig::diffusers(8, Prediction::Epsilon, Spacing::Leading);
        let d = Ddim::new(&NoiseSchedule::squaredcos_cap_v2(100), cfg).unwrap();
        assert_eq!(d.timesteps(), &[84, 72, 60, 48, 36, 24, 12, 0]);
        let d = Ddim::new(
            &NoiseSchedule::squaredcos_cap_v2(100),
            DdimConfig { steps_offset: 1, ..cfg },
        )
        .unwrap();
        assert_eq!(d.timesteps(), &[85, 73, 61, 49, 37, 25, 13, 1]);
        // np.round(np.linspace(0, 999, 7))[::-1]: 0, 166.5 -> 166, 333, 499.5 -> 500, 666, 832.5 -> 832, 999
        assert_eq!(ddim(7, Spacing::Linspace).timesteps(), &[999, 832, 666, 500, 333, 166, 0]);
        let unset = DdimConfig { set_alpha_to_one: false, ..cfg };
        let d = Ddim::new(&NoiseSchedule::squaredcos_cap_v2(100), unset).unwrap();
        assert_eq!(d.alpha_cumprod_prev(0), d.alphas_cumprod[0]);
    }

    #[test]
    fn ddim_step_formula_and_final_clipped_x0() -> Result<()> {
        let dev = Device::Cpu;
        let d = ddim(7, Spacing::Leading);
        let x = Tensor::new(&[0.3f32, -2.0, 1.5], &dev)?;
        let eps = Tensor::new(&[0.5f32, -0.1, -1.0], &dev)?;
        // t = 852 -> prev 710.
        let (a, ap) = (5.157164e-2f64, 1.895044e-1f64);
        let (xs, es) = (x.to_vec1::<f32>()?, eps.to_vec1::<f32>()?);
        let got = d.step(&eps, 852, &x)?.to_vec1::<f32>()?;
        for ((g, xv), ev) in got.iter().zip(&xs).zip(&es) {
            let (xv, ev) = (*xv as f64, *ev as f64);
            let x0 = ((xv - (1.0 - a).sqrt() * ev) / a.sqrt()).clamp(-1.0, 1.0);
            let want = ap.sqrt() * x0 + (1.0 - ap).sqrt() * ev;
            assert!((*g as f64 - want).abs() < 1e-5, "{g} vs {want}");
        }
        // The last step (t = 0, abar_prev = 1) returns the clipped x0.
        let got = d.step(&eps, 0, &x)?.to_vec1::<f32>()?;
        let a0 = d.alphas_cumprod[0] as f64;
        for ((g, xv), ev) in got.iter().zip(&xs).zip(&es) {
            let (xv, ev) = (*xv as f64, *ev as f64);
            let want = ((xv - (1.0 - a0).sqrt() * ev) / a0.sqrt()).clamp(-1.0, 1.0);
            assert!((*g as f64 - want).abs() < 1e-6, "{g} vs {want}");
        }
        Ok(())
    }

    #[test]
    fn ddim_with_sample_prediction_follows_diffusers() -> Result<()> {
        let dev = Device::Cpu;
        let mut d = ddim(7, Spacing::Leading);
        d.cfg.prediction = Prediction::Sample;
        let x = Tensor::new(&[0.3f32, -2.0, 1.5], &dev)?;
        let x0 = Tensor::new(&[0.5f32, -1.4, 0.2], &dev)?;
        // diffusers: pred_epsilon from the unclipped x0, then x0 clipped.
        let (a, ap) = (5.157164e-2f64, 1.895044e-1f64);
        let got = d.step(&x0, 852, &x)?.to_vec1::<f32>()?;
        for ((g, xv), pv) in got.iter().zip(x.to_vec1::<f32>()?).zip(x0.to_vec1::<f32>()?) {
            let (xv, pv) = (xv as f64, pv as f64);
            let eps = (xv - a.sqrt() * pv) / (1.0 - a).sqrt();
            let want = ap.sqrt() * pv.clamp(-1.0, 1.0) + (1.0 - ap).sqrt() * eps;
            assert!((*g as f64 - want).abs() < 1e-5, "{g} vs {want}");
        }
        // A network that always answers the true x0 ends the chain on it, from any noise.
        let target = Tensor::new(&[0.25f32, -0.75, 0.9], &dev)?;
        let noise = Tensor::new(&[1.3f32, 0.4, -2.2], &dev)?;
        let end = d.sample(noise, |_, _| Ok::<_, candle_core::Error>(target.clone()))?;
        let err = (end - &target)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(err < 1e-6, "{err}");
        Ok(())
    }

    #[test]
    fn timestep_draws_favour_the_noisy_end_by_the_power() {
        use rand::SeedableRng;
        let s = NoiseSchedule::squaredcos_cap_v2(1000);
        let rng = &mut rand::rngs::SmallRng::seed_from_u64(0);
        let k = 200_000;
        // P(t >= 900) = 1 - 0.9^power; P(t < 100) = 0.1^power.
        for (power, noisy, clean) in
            [(1.0, 0.1, 0.1), (1.5, 1.0 - 0.9f64.powf(1.5), 0.1f64.powf(1.5)), (2.0, 0.19, 0.01)]
        {
            let ts = s.sample_timesteps(rng, k, power);
            assert!(ts.iter().all(|&t| t < 1000));
            let share =
                |f: &dyn Fn(usize) -> bool| ts.iter().filter(|&&t| f(t)).count() as f64 / k as f64;
            let (got_noisy, got_clean) = (share(&|t| t >= 900), share(&|t| t < 100));
            assert!(
                (got_noisy - noisy).abs() < 0.004,
                "power {power}: {got_noisy} of draws at t >= 900, want {noisy}"
            );
            assert!(
                (got_clean - clean).abs() < 0.004,
                "power {power}: {got_clean} of draws at t < 100, want {clean}"
            );
        }
    }

    #[test]
    fn add_noise_and_loss() -> Result<()> {
        let dev = Device::Cpu;
        let s = NoiseSchedule::squaredcos_cap_v2(1000);
        let x0 = Tensor::ones((2, 3), DType::F32, &dev)?;
        let noise = Tensor::full(2f32, (2, 3), &dev)?;
        let xt = s.add_noise(&x0, &noise, &[0, 999])?.to_vec2::<f32>()?;
        let a = s.alphas_cumprod();
        let want0 = a[0].sqrt() + 2.0 * (1.0 - a[0]).sqrt();
        let want1 = a[999].sqrt() + 2.0 * (1.0 - a[999]).sqrt();
        assert!((xt[0][1] - want0).abs() < 1e-6 && (xt[1][2] - want1).abs() < 1e-6);
        let pred = Tensor::new(&[[1f32, 1.0, 1.0], [3.0, 0.0, 0.0]], &dev)?;
        let target = Tensor::zeros((2, 3), DType::F32, &dev)?;
        assert_eq!(denoising_loss(&pred, &target, None)?.to_scalar::<f32>()?, 12.0 / 6.0);
        let w = Tensor::new(&[[1f32], [0.0]], &dev)?;
        assert_eq!(denoising_loss(&pred, &target, Some(&w))?.to_scalar::<f32>()?, 1.0);
        Ok(())
    }

    #[test]
    fn ddpm_with_perfect_eps_recovers_x0() -> Result<()> {
        // With the exact noise as the model output and clipping, DDPM must land near x0.
        let dev = Device::Cpu;
        let s = NoiseSchedule::squaredcos_cap_v2(100);
        let cfg = DdpmConfig {
            num_inference_steps: 100,
            variance: DdpmVariance::FixedSmall,
            clip_sample: true,
            clip_sample_range: 1.0,
            clip_x: Some(5.0),
        };
        let ddpm = Ddpm::new(&s, cfg)?;
        assert_eq!(ddpm.timesteps().first(), Some(&99));
        assert_eq!(ddpm.timesteps().last(), Some(&0));
        let x0 = Tensor::new(&[0.5f32, -0.25, 0.9], &dev)?;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(3);
        let x_t = crate::rng::randn(&mut rng, 3, &dev)?;
        let abar = s.alphas_cumprod().to_vec();
        let out = ddpm.sample(x_t, &mut rng, |x, t| -> Result<Tensor> {
            // eps implied by x and the true x0.
            (x - (&x0 * (abar[t] as f64).sqrt())?)? / (1.0 - abar[t] as f64).sqrt()
        })?;
        let err = (out - &x0)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(err < 1e-4, "DDPM error {err}");
        Ok(())
    }

    #[test]
    fn ddpm_fixed_large_matches_octo_step() -> Result<()> {
        let dev = Device::Cpu;
        let s = NoiseSchedule::squaredcos_cap_v2(20);
        let cfg = DdpmConfig {
            num_inference_steps: 20,
            variance: DdpmVariance::FixedLarge,
            clip_sample: false,
            clip_sample_range: 1.0,
            clip_x: Some(5.0),
        };
        let ddpm = Ddpm::new(&s, cfg)?;
        let (x, eps, z) = ([0.3f32, -4.0, 2.0], [0.5f32, -0.7, 1.2], [1.0f32, -0.5, 0.25]);
        let t = 10;
        let out = ddpm
            .step(&Tensor::new(&eps, &dev)?, t, &Tensor::new(&x, &dev)?, &Tensor::new(&z, &dev)?)?
            .to_vec1::<f32>()?;
        let beta = s.betas()[t] as f64;
        let abar = s.alphas_cumprod()[t] as f64;
        for i in 0..3 {
            let mean =
                (x[i] as f64 - beta / (1.0 - abar).sqrt() * eps[i] as f64) / (1.0 - beta).sqrt();
            let want = (mean + beta.sqrt() * z[i] as f64).clamp(-5.0, 5.0);
            assert!((out[i] as f64 - want).abs() < 1e-4, "{i}: {} vs {want}", out[i]);
        }
        Ok(())
    }
}
