//! A last-dimension softmax with a fast CPU forward *and* a backward pass (candle's fused one has
//! no backward, the composite `candle_nn::ops::softmax` is several passes over the scores).

use candle_core::{CpuStorage, CustomOp1, D, DType, Layout, Result, Shape, Tensor};

struct SoftmaxLastDim;

macro_rules! softmax_rows {
    ($src:expr, $dim:expr, $t:ty) => {{
        let mut dst = vec![0 as $t; $src.len()];
        for (s, d) in $src.chunks_exact($dim).zip(dst.chunks_exact_mut($dim)) {
            let max = s.iter().copied().fold(<$t>::NEG_INFINITY, <$t>::max);
            let mut sum = 0 as $t;
            for (x, y) in s.iter().zip(d.iter_mut()) {
                *y = (*x - max).exp();
                sum += *y;
            }
            let inv = 1 as $t / sum;
            d.iter_mut().for_each(|y| *y *= inv);
        }
        dst
    }};
}

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "policies-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("softmax input must be contiguous".into()))?;
        let dim = layout.shape().dims().last().copied().unwrap_or(1).max(1);
        let out = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(softmax_rows!(&v[start..end], dim, f32)),
            CpuStorage::F64(v) => CpuStorage::F64(softmax_rows!(&v[start..end], dim, f64)),
            _ => candle_core::bail!("softmax: only f32 and f64 on the CPU"),
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        // d softmax: y * (g - sum(g * y)).
        let dot = (grad_res * res)?.sum_keepdim(D::Minus1)?;
        Ok(Some(res.mul(&grad_res.broadcast_sub(&dot)?)?))
    }
}

/// Softmax over the last dimension, differentiable on every device.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) {
        x.contiguous()?.apply_op1(SoftmaxLastDim)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_composite_softmax_and_its_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::new(
            &[[1f32, -2.0, 0.5, 3.0], [0.0, 0.1, -0.3, 9.0]],
            &dev,
        )?)?;
        let w = Tensor::new(&[[0.3f32, -1.0, 2.0, 0.7], [1.0, 0.0, -0.5, 0.25]], &dev)?;
        let ours = softmax_last_dim(x.as_tensor())?;
        let reference = candle_nn::ops::softmax(x.as_tensor(), D::Minus1)?;
        let diff = (&ours - &reference)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-6, "forward differs by {diff}");
        let g_ours = (ours * &w)?.sum_all()?.backward()?;
        let g_ref = (reference * &w)?.sum_all()?.backward()?;
        let (a, b) = (g_ours.get(&x).unwrap(), g_ref.get(&x).unwrap());
        let diff = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-6, "gradient differs by {diff}");
        assert!(a.abs()?.sum_all()?.to_scalar::<f32>()? > 1e-3);
        Ok(())
    }
}
