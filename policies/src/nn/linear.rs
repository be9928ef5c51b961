//! A fully connected layer that flattens its input to one [rows, in] matrix.
//!
//! candle_nn's `Linear` multiplies a [B, N, in] input by a weight broadcast over B; the forward
//! folds into one GEMM, but the backward then computes B separate [in, out] weight gradients with
//! K = N each and sums them: at N = 2 (temporal attention) that is thousands of tiny GEMMs and a
//! [B, in, out] temporary. Flattening first gives one GEMM over all rows in both directions; the
//! bias is added by a fused op whose backward sums the rows in one pass.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// `weight`: [out, in]; `bias`: [out].
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

/// Same variables, names and initialisation as `candle_nn::linear`.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear(in_dim, out_dim, vb)?;
    Ok(Linear::new(l.weight().clone(), l.bias().cloned()))
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let (lead, last) = dims.split_at(dims.len().saturating_sub(1));
        let in_dim = last.first().copied().unwrap_or(1);
        let rows = lead.iter().product::<usize>();
        let y = super::matmul(&x.reshape((rows, in_dim))?, &self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => super::ops::bias_add(&y, b)?,
            None => y,
        };
        let mut out = lead.to_vec();
        out.push(self.weight.dim(0)?);
        y.reshape(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_candle_nn_linear_in_values_and_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(3);
        let w = Var::from_tensor(&crate::rng::randn(&mut rng, (5, 4), &dev)?)?;
        let b = Var::from_tensor(&crate::rng::randn(&mut rng, 5, &dev)?)?;
        let x = Var::from_tensor(&crate::rng::randn(&mut rng, (3, 2, 4), &dev)?)?;
        let probe = crate::rng::randn(&mut rng, (3, 2, 5), &dev)?;
        let ours = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        let reference = candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        let (y1, y2) = (ours.forward(&x)?, reference.forward(&x)?);
        assert_eq!(y1.dims(), &[3, 2, 5]);
        super::super::ops::tests::assert_close(&y1, &y2, 1e-5)?;
        let g1 = (y1 * &probe)?.sum_all()?.backward()?;
        let g2 = (y2 * &probe)?.sum_all()?.backward()?;
        for v in [&w, &b, &x] {
            super::super::ops::tests::assert_close(
                g1.get(v.as_tensor()).unwrap(),
                g2.get(v.as_tensor()).unwrap(),
                1e-5,
            )?;
        }
        Ok(())
    }
}
