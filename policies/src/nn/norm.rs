//! RMSNorm (Zhang & Sennrich 2019), composed from differentiable ops.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::init::ONE)?;
        Ok(Self { weight, eps })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean_sq = x.sqr()?.mean_keepdim(D::Minus1)?;
        x.broadcast_div(&(mean_sq + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)
    }
}

/// LayerNorm with affine weight and bias, composed from differentiable ops.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::init::ONE)?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::init::ZERO)?;
        Ok(Self { weight, bias, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        centred
            .broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn norms_match_their_definitions() -> Result<()> {
        let dev = Device::Cpu;
        let vb = VarBuilder::zeros(DType::F32, &dev);
        let x = Tensor::new(&[[1f32, 2.0, 3.0, 6.0]], &dev)?;
        // Zero-initialised weights give zeros; check the normalisation with unit weights instead.
        let ones = Tensor::ones(4, DType::F32, &dev)?;
        let rms = RmsNorm {
            weight: ones.clone(),
            eps: 0.0,
        }
        .forward(&x)?
        .to_vec2::<f32>()?;
        let r = (50f32 / 4.0).sqrt();
        assert!(
            rms[0]
                .iter()
                .zip([1.0, 2.0, 3.0, 6.0])
                .all(|(a, b)| (a - b / r).abs() < 1e-6)
        );
        let ln = LayerNorm {
            weight: ones,
            bias: Tensor::full(0.5f32, 4, &dev)?,
            eps: 0.0,
        }
        .forward(&x)?
        .to_vec2::<f32>()?;
        let sd = (((1f32 - 3.0).powi(2) + 1.0 + 0.0 + 9.0) / 4.0).sqrt();
        assert!(
            ln[0]
                .iter()
                .zip([-2.0, -1.0, 0.0, 3.0])
                .all(|(a, b)| (a - (b / sd + 0.5)).abs() < 1e-6)
        );
        assert_eq!(RmsNorm::new(4, 1e-6, vb)?.forward(&x)?.dims(), &[1, 4]);
        Ok(())
    }
}
