//! Seeded Gaussian noise (candle's CPU RNG cannot be seeded).

use candle_core::{Device, Result, Shape, Tensor};
use rand::Rng;

/// One standard normal sample (Box-Muller).
pub fn normal_f32<R: Rng + ?Sized>(rng: &mut R) -> f32 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // in (0, 1], so ln is finite
    let u2: f64 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

/// A tensor of i.i.d. standard normal f32 values.
pub fn randn<R: Rng + ?Sized, S: Into<Shape>>(
    rng: &mut R,
    shape: S,
    dev: &Device,
) -> Result<Tensor> {
    let shape = shape.into();
    let values: Vec<f32> = (0..shape.elem_count()).map(|_| normal_f32(rng)).collect();
    Tensor::from_vec(values, shape, dev)
}
