//! Seeded parameter initialisation. candle's CPU RNG cannot be seeded, so a `VarMap` filled
//! through `VarBuilder::from_varmap` differs on every run; this backend draws the same
//! initialisers (candle's `Init` hints) from a seeded generator instead.

use std::sync::Mutex;

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{Init, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

use crate::rng::normal_f32;

struct SeededVarMap {
    varmap: VarMap,
    rng: Mutex<SmallRng>,
}

impl SeededVarMap {
    fn sample(&self, init: Init, shape: &Shape) -> Vec<f32> {
        let n = shape.elem_count();
        let mut rng = self.rng.lock().expect("init rng poisoned");
        let uniform = |rng: &mut SmallRng, lo: f64, up: f64| -> Vec<f32> {
            (0..n).map(|_| rng.random_range(lo..up) as f32).collect()
        };
        let normal = |rng: &mut SmallRng, mean: f64, std: f64| -> Vec<f32> {
            (0..n).map(|_| (mean + std * normal_f32(rng) as f64) as f32).collect()
        };
        match init {
            Init::Const(c) => vec![c as f32; n],
            Init::Uniform { lo, up } => uniform(&mut rng, lo, up),
            Init::Randn { mean, stdev } => normal(&mut rng, mean, stdev),
            Init::Kaiming { dist, fan, non_linearity } => {
                let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
                match dist {
                    NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        uniform(&mut rng, -bound, bound)
                    }
                    NormalOrUniform::Normal => normal(&mut rng, 0.0, std),
                }
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        if let Some(var) = self.varmap.data().lock().expect("varmap poisoned").get(name) {
            if var.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let values = Tensor::from_vec(self.sample(h, &s), s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&values)?;
        let tensor = var.as_tensor().clone();
        self.varmap.data().lock().expect("varmap poisoned").insert(name.to_string(), var);
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("{name}: a seeded VarMap creates variables, it needs a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.data().lock().expect("varmap poisoned").contains_key(name)
    }
}

/// A `VarBuilder` that creates the variables of `varmap` deterministically from `seed`.
pub fn seeded_var_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    dev: &Device,
) -> VarBuilder<'static> {
    let backend =
        SeededVarMap { varmap: varmap.clone(), rng: Mutex::new(SmallRng::seed_from_u64(seed)) };
    VarBuilder::from_backend(Box::new(backend), dtype, dev.clone())
}
