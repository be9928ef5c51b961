//! Training utilities: AdamW with linear warmup, optional global-norm clipping, gradient-norm
//! reporting, and an exponential moving average of the weights.

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, Device, InplaceOp2, Layout, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use serde::{Deserialize, Serialize};

use crate::error::{Result, invalid};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OptimConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// The learning rate rises linearly over this many steps.
    pub warmup_steps: usize,
    /// After warmup: constant (the paper) or cosine decay to zero (the baselines).
    pub decay: LrDecay,
    /// Clip the global gradient norm to this value (the paper: none).
    pub grad_clip: Option<f64>,
    /// EMA decay (the paper: 0.9999); `None` keeps no EMA.
    pub ema_decay: Option<f64>,
    /// The EMA's warmup: `None` is diffusers' default, decay_t = min(decay, (1 + t) / (10 + t));
    /// `Some(p)` its power schedule (`EMAModel(power = p)`, Diffusion Policy's 0.75),
    /// decay_t = min(decay, 1 - (1 + t)^-p).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ema_power: Option<f64>,
}

impl OptimConfig {
    /// The paper's Table "Training hyperparameters".
    pub fn paper() -> Self {
        Self {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
            warmup_steps: 500,
            decay: LrDecay::Constant,
            grad_clip: None,
            ema_decay: Some(0.9999),
            ema_power: None,
        }
    }

    /// Learning rate at (0-based) `step`.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        match self.decay {
            LrDecay::Constant => self.lr,
            LrDecay::Cosine { total_steps } => {
                let span = total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
                let progress = ((step - self.warmup_steps) as f64 / span).min(1.0);
                self.lr * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LrDecay {
    Constant,
    /// diffusers' `get_cosine_schedule_with_warmup`, reaching zero at `total_steps`.
    Cosine {
        total_steps: usize,
    },
}

/// What one optimisation step saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    pub loss: f32,
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f32,
    pub lr: f64,
}

/// AdamW as one in-place pass per variable on the CPU in f32 (candle_nn's AdamW is about 14
/// tensor ops with temporaries per variable), candle_nn's elsewhere.
enum Adam {
    Fused {
        params: ParamsAdamW,
        /// First and second moments, one pair per variable of `Trainer::vars`.
        moments: Vec<(Vec<f32>, Vec<f32>)>,
        steps: i32,
    },
    Candle(AdamW),
}

impl Adam {
    fn new(vars: &[Var], params: ParamsAdamW) -> Result<Self> {
        if vars.iter().all(|v| v.device().is_cpu() && v.dtype() == DType::F32) {
            let moments = vars
                .iter()
                .map(|v| (vec![0f32; v.elem_count()], vec![0f32; v.elem_count()]))
                .collect();
            Ok(Self::Fused { params, moments, steps: 0 })
        } else {
            Ok(Self::Candle(AdamW::new(vars.to_vec(), params)?))
        }
    }

    fn step(&mut self, vars: &[Var], grads: &GradStore, lr: f64) -> Result<()> {
        match self {
            Self::Candle(opt) => {
                opt.set_learning_rate(lr);
                opt.step(grads)?;
            }
            Self::Fused { params, moments, steps } => {
                *steps += 1;
                let p = &*params;
                for (var, (m, v)) in vars.iter().zip(moments.iter_mut()) {
                    let Some(g) = grads.get(var.as_tensor()) else {
                        continue;
                    };
                    let update = AdamWUpdate {
                        m: RefCell::new(m),
                        v: RefCell::new(v),
                        lr: lr as f32,
                        beta1: p.beta1 as f32,
                        beta2: p.beta2 as f32,
                        eps: p.eps as f32,
                        decay: (1.0 - lr * p.weight_decay) as f32,
                        scale_m: (1.0 / (1.0 - p.beta1.powi(*steps))) as f32,
                        scale_v: (1.0 / (1.0 - p.beta2.powi(*steps))) as f32,
                    };
                    var.as_tensor().inplace_op2(&g.contiguous()?, &update)?;
                }
            }
        }
        Ok(())
    }
}

/// candle_nn's AdamW formulas (decoupled weight decay, bias-corrected moments), fused.
struct AdamWUpdate<'a> {
    m: RefCell<&'a mut Vec<f32>>,
    v: RefCell<&'a mut Vec<f32>>,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    decay: f32,
    scale_m: f32,
    scale_v: f32,
}

impl InplaceOp2 for AdamWUpdate<'_> {
    fn name(&self) -> &'static str {
        "policies-adamw"
    }

    fn cpu_fwd(
        &self,
        theta: &mut CpuStorage,
        tl: &Layout,
        grad: &CpuStorage,
        gl: &Layout,
    ) -> candle_core::Result<()> {
        let g = crate::nn::ops::f32_data(grad, gl, self.name())?;
        let (start, end) = tl.contiguous_offsets().ok_or_else(|| {
            candle_core::Error::Msg(format!("{}: variable must be contiguous", self.name()))
        })?;
        let CpuStorage::F32(theta) = theta else {
            candle_core::bail!("{}: only f32 variables", self.name())
        };
        let (mut m, mut v) = (self.m.borrow_mut(), self.v.borrow_mut());
        let theta = &mut theta[start..end];
        if g.len() != theta.len() || m.len() != theta.len() {
            candle_core::bail!("{}: gradient, moments and variable differ in size", self.name());
        }
        for (((t, g), m), v) in theta.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = self.beta1 * *m + (1.0 - self.beta1) * g;
            *v = self.beta2 * *v + (1.0 - self.beta2) * g * g;
            let step = (*m * self.scale_m) / ((*v * self.scale_v).sqrt() + self.eps);
            *t = *t * self.decay - self.lr * step;
        }
        Ok(())
    }
}

pub struct Trainer {
    cfg: OptimConfig,
    opt: Adam,
    /// `names[i]` is the varmap name of `vars[i]`.
    names: Vec<String>,
    vars: Vec<Var>,
    varmap: VarMap,
    ema: Option<Ema>,
    step: usize,
}

impl Trainer {
    pub fn new(varmap: &VarMap, cfg: OptimConfig) -> Result<Self> {
        // By name, so that the optimizer state can be saved and restored variable by variable.
        let (names, vars): (Vec<String>, Vec<Var>) = {
            let data = varmap.data().lock().expect("varmap poisoned");
            let mut named: Vec<(String, Var)> =
                data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
            named.sort_by(|a, b| a.0.cmp(&b.0));
            named.into_iter().unzip()
        };
        let params = ParamsAdamW {
            lr: cfg.lr_at(0),
            beta1: cfg.beta1,
            beta2: cfg.beta2,
            eps: cfg.eps,
            weight_decay: cfg.weight_decay,
        };
        let opt = Adam::new(&vars, params)?;
        let ema = cfg.ema_decay.map(|d| Ema::new(varmap, d, cfg.ema_power)).transpose()?;
        Ok(Self { cfg, opt, names, vars, varmap: varmap.clone(), ema, step: 0 })
    }

    /// Backpropagates `loss`, updates the weights and the EMA.
    pub fn step(&mut self, loss: &Tensor) -> Result<StepStats> {
        let grads = loss.backward()?;
        self.apply(grads, scalar(loss)?)
    }

    /// Data parallelism for a batch split into `shards` equal parts: `shard_loss(i)` builds
    /// part i's loss, and the parts' forward and backward passes run on rayon's threads, one
    /// part per thread. Returns the mean loss and the mean gradient, which is the gradient of
    /// the mean loss: what one batch of all the parts would give, up to how each part weighs
    /// its padded steps. On a small CPU one single-threaded pass per core uses the cores far
    /// better than one pass whose matmuls are split across them (`tenma bench policy`).
    pub fn sharded_gradients<F>(&self, shards: usize, shard_loss: F) -> Result<(f32, GradStore)>
    where
        F: Fn(usize) -> Result<Tensor> + Sync,
    {
        use rayon::prelude::*;
        if shards == 0 {
            return Err(invalid("shards", "a step needs at least one shard"));
        }
        let mut parts = (0..shards)
            .into_par_iter()
            .map(|i| {
                let loss = shard_loss(i)?;
                Ok((scalar(&loss)?, loss.backward()?))
            })
            .collect::<Result<Vec<(f32, GradStore)>>>()?;
        let loss = parts.iter().map(|(l, _)| l).sum::<f32>() / shards as f32;
        let (_, mut grads) = parts.remove(0);
        for var in &self.vars {
            let mut sum = grads.remove(var.as_tensor());
            for (_, other) in &mut parts {
                if let Some(g) = other.remove(var.as_tensor()) {
                    sum = Some(match sum {
                        Some(s) => (s + g)?,
                        None => g,
                    });
                }
            }
            if let Some(sum) = sum {
                let mean = if shards == 1 { sum } else { (sum / shards as f64)? };
                grads.insert(var.as_tensor(), mean);
            }
        }
        Ok((loss, grads))
    }

    /// Updates the weights and the EMA from the gradients of a step whose loss was `loss`.
    pub fn apply(&mut self, mut grads: GradStore, loss: f32) -> Result<StepStats> {
        let grad_norm = grad_norm(&grads, &self.vars)?;
        if let Some(max) = self.cfg.grad_clip
            && grad_norm as f64 > max
        {
            let scale = max / (grad_norm as f64 + 1e-6);
            for v in &self.vars {
                if let Some(g) = grads.remove(v.as_tensor()) {
                    grads.insert(v.as_tensor(), (g * scale)?);
                }
            }
        }
        let lr = self.cfg.lr_at(self.step);
        self.opt.step(&self.vars, &grads, lr)?;
        self.step += 1;
        if let Some(ema) = &mut self.ema {
            ema.update(&self.varmap)?;
        }
        Ok(StepStats { loss, grad_norm, lr })
    }

    pub fn steps_done(&self) -> usize {
        self.step
    }

    pub fn ema(&self) -> Option<&Ema> {
        self.ema.as_ref()
    }

    /// AdamW's moments by variable name (`m.<name>`, `v.<name>`), with the steps done: what an
    /// exact resumption needs besides the weights and the EMA.
    pub fn optimizer_state(&self) -> Result<(usize, HashMap<String, Tensor>)> {
        let Adam::Fused { moments, .. } = &self.opt else {
            return Err(invalid("optimizer state", "only the CPU f32 AdamW can be saved"));
        };
        let mut out = HashMap::new();
        for ((name, var), (m, v)) in self.names.iter().zip(&self.vars).zip(moments) {
            out.insert(format!("m.{name}"), Tensor::from_slice(m, var.shape(), &Device::Cpu)?);
            out.insert(format!("v.{name}"), Tensor::from_slice(v, var.shape(), &Device::Cpu)?);
        }
        Ok((self.step, out))
    }

    /// Continues from a state [`Self::optimizer_state`] returned: every variable's moments must
    /// be there with its shape, and the schedule resumes at `step`.
    pub fn restore_optimizer(
        &mut self,
        step: usize,
        state: &HashMap<String, Tensor>,
    ) -> Result<()> {
        let Adam::Fused { moments, steps, .. } = &mut self.opt else {
            return Err(invalid("optimizer state", "only the CPU f32 AdamW can be restored"));
        };
        if state.len() != 2 * self.vars.len() {
            return Err(invalid(
                "optimizer state",
                format!("{} tensors for {} variables", state.len(), self.vars.len()),
            ));
        }
        for ((name, var), (m, v)) in self.names.iter().zip(&self.vars).zip(moments.iter_mut()) {
            for (key, dst) in [(format!("m.{name}"), m), (format!("v.{name}"), v)] {
                let t = state
                    .get(&key)
                    .ok_or_else(|| invalid("optimizer state", format!("no {key}")))?;
                if t.shape() != var.shape() {
                    return Err(invalid(
                        "optimizer state",
                        format!("{key} is {:?}, the variable {:?}", t.shape(), var.shape()),
                    ));
                }
                *dst = t.flatten_all()?.to_vec1::<f32>()?;
            }
        }
        *steps = i32::try_from(step)
            .map_err(|_| invalid("optimizer state", format!("step {step} out of range")))?;
        self.step = step;
        Ok(())
    }
}

fn scalar(loss: &Tensor) -> Result<f32> {
    Ok(loss.to_dtype(DType::F32)?.to_scalar::<f32>()?)
}

/// Global L2 norm of the gradients of `vars` (variables without a gradient count as zero).
pub fn grad_norm(grads: &GradStore, vars: &[Var]) -> Result<f32> {
    let mut sum = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sum += g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
        }
    }
    Ok(sum.sqrt() as f32)
}

/// A detached copy of every variable of a `VarMap`, by name.
#[derive(Debug, Clone)]
pub struct Weights(BTreeMap<String, Tensor>);

impl Weights {
    pub fn capture(varmap: &VarMap) -> Result<Self> {
        let vars = varmap.data().lock().expect("varmap poisoned");
        let copy = vars
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.as_tensor().detach().copy()?)))
            .collect::<Result<_>>()?;
        Ok(Self(copy))
    }

    /// Writes these values into the variables of `varmap` (e.g. EMA weights before evaluation).
    pub fn apply(&self, varmap: &VarMap) -> Result<()> {
        let vars = varmap.data().lock().expect("varmap poisoned");
        for (k, t) in &self.0 {
            if let Some(v) = vars.get(k) {
                v.set(t)?;
            }
        }
        Ok(())
    }

    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.0.get(name)
    }
}

/// Exponential moving average of the weights, with a warmup of the decay so short runs are not
/// dominated by the init: diffusers' default decay_t = min(decay, (1 + t) / (10 + t)), or with a
/// `power`, min(decay, 1 - (1 + t)^-power).
#[derive(Debug, Clone)]
pub struct Ema {
    decay: f64,
    power: Option<f64>,
    updates: usize,
    weights: Weights,
}

impl Ema {
    pub fn new(varmap: &VarMap, decay: f64, power: Option<f64>) -> Result<Self> {
        Ok(Self { decay, power, updates: 0, weights: Weights::capture(varmap)? })
    }

    pub fn current_decay(&self) -> f64 {
        let t = self.updates as f64;
        let warm = match self.power {
            None => (1.0 + t) / (10.0 + t),
            Some(p) => 1.0 - (1.0 + t).powf(-p),
        };
        self.decay.min(warm)
    }

    pub fn update(&mut self, varmap: &VarMap) -> Result<()> {
        let d = self.current_decay();
        let vars = varmap.data().lock().expect("varmap poisoned");
        for (k, shadow) in self.weights.0.iter_mut() {
            if let Some(v) = vars.get(k) {
                *shadow = ((&*shadow * d)? + (v.as_tensor().detach() * (1.0 - d))?)?;
            }
        }
        self.updates += 1;
        Ok(())
    }

    pub fn weights(&self) -> &Weights {
        &self.weights
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn sharded_gradients_are_the_mean_over_shards() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let w = vm.get((2,), "w", candle_nn::init::ONE, DType::F32, &dev)?;
        let unused = vm.get((1,), "unused", candle_nn::init::ONE, DType::F32, &dev)?;
        let tr = Trainer::new(&vm, OptimConfig::paper())?;
        // Shard i's loss: sum((w * x_i - t_i)^2) with x_i = [i + 1, 2], t_i = [i, -1]; at w = 1
        // its gradient is 2 (x_i - t_i) x_i, i.e. [2, 12] for shard 0 and [4, 12] for shard 1.
        let shard = |i: usize| -> Result<Tensor> {
            let x = Tensor::new(&[i as f32 + 1.0, 2.0], &dev)?;
            let t = Tensor::new(&[i as f32, -1.0], &dev)?;
            Ok(((&w * &x)? - t)?.sqr()?.sum_all()?)
        };
        let (loss, grads) = tr.sharded_gradients(2, shard)?;
        // Losses 1 + 9 and 1 + 9: mean 10.
        assert_eq!(loss, 10.0);
        assert_eq!(grads.get(&w).unwrap().to_vec1::<f32>()?, vec![3.0, 12.0]);
        assert!(grads.get(&unused).is_none());
        let (one, g1) = tr.sharded_gradients(1, shard)?;
        assert_eq!((one, g1.get(&w).unwrap().to_vec1::<f32>()?), (10.0, vec![2.0, 12.0]));
        assert!(tr.sharded_gradients(0, shard).is_err());
        Ok(())
    }

    #[test]
    fn warmup_adamw_ema_and_grad_norm() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let w = vm.get((2,), "w", candle_nn::init::ONE, DType::F32, &dev)?;
        let cfg = OptimConfig {
            lr: 0.1,
            warmup_steps: 4,
            grad_clip: None,
            ema_decay: Some(0.5),
            ..OptimConfig::paper()
        };
        assert_eq!(cfg.lr_at(0), 0.025);
        assert_eq!(cfg.lr_at(10), 0.1);
        let cosine = OptimConfig { decay: LrDecay::Cosine { total_steps: 14 }, ..cfg };
        assert_eq!(cosine.lr_at(4), 0.1);
        assert!((cosine.lr_at(9) - 0.05).abs() < 1e-12);
        assert!(cosine.lr_at(14).abs() < 1e-12 && cosine.lr_at(20).abs() < 1e-12);
        let mut tr = Trainer::new(&vm, cfg)?;
        // loss = sum(3 w): gradient 3 per entry, norm 3 sqrt(2).
        let s = tr.step(&(&w * 3.0)?.sum_all()?)?;
        assert!((s.grad_norm - 3.0 * 2f32.sqrt()).abs() < 1e-5);
        assert_eq!(s.lr, 0.025);
        // First Adam step moves each weight by lr.
        let now = w.to_vec1::<f32>()?;
        assert!((now[0] - 0.975).abs() < 1e-5, "{now:?}");
        // EMA after one update with decay min(0.5, 1/10) = 0.1: 0.1 * 1 + 0.9 * 0.975.
        let e = tr.ema().unwrap().weights().get("w").unwrap().to_vec1::<f32>()?;
        assert!((e[0] - (0.1 + 0.9 * 0.975)).abs() < 1e-5, "{e:?}");
        // Clipping bounds the step's gradient.
        let mut clipped = Trainer::new(&vm, OptimConfig { grad_clip: Some(1.0), ..cfg })?;
        let s = clipped.step(&(&w * 3.0)?.sum_all()?)?;
        assert!(s.grad_norm > 4.0, "reported norm is before clipping");
        Ok(())
    }

    #[test]
    fn a_restored_optimizer_continues_exactly() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(7);
        let targets: Vec<Tensor> = (0..5)
            .map(|_| crate::rng::randn(&mut rng, (2, 3), &dev))
            .collect::<candle_core::Result<_>>()?;
        let cfg = OptimConfig { lr: 0.05, warmup_steps: 3, ..OptimConfig::paper() };
        let model = |init: &Tensor| -> Result<(VarMap, Tensor)> {
            let vm = VarMap::new();
            vm.get((2, 3), "w", candle_nn::init::ZERO, DType::F32, &dev)?;
            let b = vm.get((3,), "b", candle_nn::init::ZERO, DType::F32, &dev)?;
            vm.data().lock().unwrap()["w"].set(init)?;
            Ok((vm, b))
        };
        let run = |tr: &mut Trainer,
                   vm: &VarMap,
                   b: &Tensor,
                   steps: std::ops::Range<usize>|
         -> Result<()> {
            let w = vm.data().lock().unwrap()["w"].as_tensor().clone();
            for k in steps {
                tr.step(&(w.broadcast_add(b)? - &targets[k])?.sqr()?.sum_all()?)?;
            }
            Ok(())
        };
        let init = crate::rng::randn(&mut rng, (2, 3), &dev)?;
        // Five steps straight through.
        let (vm, b) = model(&init)?;
        let mut straight = Trainer::new(&vm, cfg)?;
        run(&mut straight, &vm, &b, 0..5)?;
        // Three steps, the state saved; a new trainer on the same weights restores it and goes on.
        let (vm2, b2) = model(&init)?;
        let mut first = Trainer::new(&vm2, cfg)?;
        run(&mut first, &vm2, &b2, 0..3)?;
        let (step, state) = first.optimizer_state()?;
        let mut resumed = Trainer::new(&vm2, cfg)?;
        resumed.restore_optimizer(step, &state)?;
        run(&mut resumed, &vm2, &b2, 3..5)?;
        for name in ["w", "b"] {
            let (x, y) = (
                vm.data().lock().unwrap()[name].as_tensor().clone(),
                vm2.data().lock().unwrap()[name].as_tensor().clone(),
            );
            assert_eq!(
                x.flatten_all()?.to_vec1::<f32>()?,
                y.flatten_all()?.to_vec1::<f32>()?,
                "{name}"
            );
        }
        assert_eq!(resumed.steps_done(), 5);
        // A state missing a variable is refused.
        let mut partial = state.clone();
        partial.remove("m.b");
        assert!(Trainer::new(&vm2, cfg)?.restore_optimizer(3, &partial).is_err());
        Ok(())
    }

    #[test]
    fn fused_adamw_matches_candle_nn() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(4);
        let init = crate::rng::randn(&mut rng, (3, 5), &dev)?;
        let (a, b) = (Var::from_tensor(&init)?, Var::from_tensor(&init.copy()?)?);
        let params = ParamsAdamW { lr: 0.05, weight_decay: 0.1, ..ParamsAdamW::default() };
        let mut fused = Adam::new(std::slice::from_ref(&a), params.clone())?;
        assert!(matches!(fused, Adam::Fused { .. }));
        let mut reference = AdamW::new(vec![b.clone()], params)?;
        for step in 0..4 {
            let target = crate::rng::randn(&mut rng, (3, 5), &dev)?;
            let loss = |w: &Var| (w.as_tensor() - &target)?.sqr()?.sum_all();
            // A different learning rate each step, as under warmup.
            let lr = 0.05 / (step + 1) as f64;
            fused.step(std::slice::from_ref(&a), &loss(&a)?.backward()?, lr)?;
            reference.set_learning_rate(lr);
            reference.step(&loss(&b)?.backward()?)?;
        }
        let diff = (a.as_tensor() - b.as_tensor())?.abs()?.max_all()?.to_scalar::<f32>()?;
        let moved = (a.as_tensor() - &init)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-6 && moved > 0.01, "differs by {diff}, moved {moved}");
        Ok(())
    }

    /// The power warmup as diffusers' EMAModel computes it (inv_gamma 1): at step t the decay is
    /// 1 - (1 + t)^-power, capped at the configured decay; the default warmup otherwise.
    #[test]
    fn ema_warmups() -> Result<()> {
        let vm = VarMap::new();
        let mut power = Ema::new(&vm, 0.9999, Some(0.75))?;
        let mut plain = Ema::new(&vm, 0.9999, None)?;
        for _ in 0..9 {
            power.update(&vm)?;
            plain.update(&vm)?;
        }
        // 1 - 10^-0.75 = 0.822172; (1 + 9) / (10 + 9) = 0.526316.
        assert!((power.current_decay() - 0.822_172).abs() < 1e-6, "{}", power.current_decay());
        assert!((plain.current_decay() - 10.0 / 19.0).abs() < 1e-12);
        assert_eq!(
            Ema::new(&vm, 0.5, Some(0.75))?.current_decay(),
            0.0,
            "1 - 1^-p at the first update"
        );
        Ok(())
    }
}
