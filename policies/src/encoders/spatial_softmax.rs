//! Spatial softmax (Levine et al. 2016; robomimic's `SpatialSoftmax`, Diffusion Policy's image
//! pooling): a 1x1 conv to K keypoint maps, a softmax over each map's pixels, and the expected
//! (x, y) image coordinate of each, in [-1, 1].

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder, conv2d};

use crate::nn::softmax_last_dim;

#[derive(Debug, Clone)]
pub struct SpatialSoftmax {
    keypoints: Conv2d,
    num_kp: usize,
}

impl SpatialSoftmax {
    pub fn new(in_channels: usize, num_kp: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            keypoints: conv2d(in_channels, num_kp, 1, Conv2dConfig::default(), vb.pp("nets"))?,
            num_kp,
        })
    }

    pub fn out_dim(&self) -> usize {
        2 * self.num_kp
    }
}

/// [H W, 2] grid of (x, y) with x = linspace(-1, 1, W) along a row, y along the columns.
fn grid(h: usize, w: usize, dev: &candle_core::Device) -> Result<Tensor> {
    let lin = |n: usize, i: usize| {
        if n == 1 { 0.0 } else { -1.0 + 2.0 * i as f32 / (n - 1) as f32 }
    };
    let v: Vec<f32> = (0..h * w).flat_map(|k| [lin(w, k % w), lin(h, k / w)]).collect();
    Tensor::from_vec(v, (h * w, 2), dev)
}

/// The expected (x, y) coordinate, in [-1, 1], under a softmax over each of K maps of H x W
/// logits laid out row-major as [N, K, H W]: [N, 2 K] as (x_0, y_0, x_1, y_1, ...).
pub fn expected_coordinates(logits: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (n, k, _) = logits.dims3()?;
    softmax_last_dim(logits)?.broadcast_matmul(&grid(h, w, logits.device())?)?.reshape((n, 2 * k))
}

impl Module for SpatialSoftmax {
    /// [N, C, H, W] -> [N, 2 K] as (x_0, y_0, x_1, y_1, ...).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, _, h, w) = x.dims4()?;
        let logits = self.keypoints.forward(x)?.reshape((n, self.num_kp, h * w))?;
        expected_coordinates(&logits, h, w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn a_peaked_map_gives_its_coordinates() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let ss =
            SpatialSoftmax::new(1, 1, crate::nn::seeded_var_builder(&vm, 0, DType::F32, &dev))?;
        // Unit weight, zero bias: the logits are the input itself.
        for (name, var) in vm.data().lock().unwrap().iter() {
            let v = if name.ends_with("weight") { 1f32 } else { 0f32 };
            var.set(&Tensor::full(v, var.shape(), &dev)?)?;
        }
        let mut img = vec![0f32; 5 * 3];
        img[3 * 3 + 2] = 50.0; // row 3 of 5, column 2 of 3
        let out = ss.forward(&Tensor::from_vec(img, (1, 1, 5, 3), &dev)?)?.to_vec2::<f32>()?;
        assert!((out[0][0] - 1.0).abs() < 1e-5 && (out[0][1] - 0.5).abs() < 1e-5, "{out:?}");
        // A flat map averages to the centre.
        let flat = ss.forward(&Tensor::zeros((2, 1, 4, 6), DType::F32, &dev)?)?;
        assert!(flat.abs()?.max_all()?.to_scalar::<f32>()? < 1e-6);
        Ok(())
    }
}
