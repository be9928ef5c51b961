//! RMSNorm (Zhang & Sennrich 2019) and LayerNorm with affine parameters, as fused CPU kernels
//! with hand-written backward passes (candle_nn's fused norms have none; the composite forms,
//! kept as the fallback for other devices and dtypes, are several passes with temporaries).

use candle_core::{CpuStorage, CustomOp2, CustomOp3, D, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;

use super::ops::{f32_data, fused_cpu};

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
        rms_norm(x, &self.weight, self.eps)
    }
}

/// x / sqrt(mean(x^2) + eps) * w over the last dimension.
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    if fused_cpu(&[x, w]) {
        x.contiguous()?.apply_op2(&w.contiguous()?, RmsNormOp { eps: eps as f32 })
    } else {
        rms_norm_composite(x, w, eps)
    }
}

fn rms_norm_composite(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    let mean_sq = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(mean_sq + eps)?.sqrt()?)?.broadcast_mul(w)
}

/// LayerNorm with affine weight and bias.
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
        layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

/// (x - mean) / sqrt(var + eps) * w + b over the last dimension.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    if fused_cpu(&[x, w, b]) {
        x.contiguous()?.apply_op3(
            &w.contiguous()?,
            &b.contiguous()?,
            LayerNormOp { eps: eps as f32 },
        )
    } else {
        layer_norm_composite(x, w, b, eps)
    }
}

fn layer_norm_composite(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_div(&(var + eps)?.sqrt()?)?.broadcast_mul(w)?.broadcast_add(b)
}

/// The rows of `x` as [rows, d] with d the length of the (1-D) parameter.
fn rows<'a>(
    x: &'a [f32],
    xl: &Layout,
    d: usize,
    op: &str,
) -> Result<std::slice::ChunksExact<'a, f32>> {
    if xl.shape().dims().last() != Some(&d) {
        candle_core::bail!("{op}: input {:?} does not end in the parameter width {d}", xl.shape());
    }
    Ok(x.chunks_exact(d))
}

fn inv_rms(x: &[f32], eps: f32) -> f32 {
    let ms = x.iter().map(|v| v * v).sum::<f32>() / x.len() as f32;
    1.0 / (ms + eps).sqrt()
}

/// Mean and 1 / standard deviation of a row.
fn moments(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// The backward kernels return the input gradient and the parameter gradients in one buffer,
/// [rows * d | d | d]: the parameter gradients are sums over rows computed in the same pass.
fn split_packed(packed: &Tensor, x: &Tensor, d: usize, params: usize) -> Result<Vec<Tensor>> {
    let n = x.elem_count();
    let mut out = vec![packed.narrow(0, 0, n)?.reshape(x.shape())?];
    for p in 0..params {
        out.push(packed.narrow(0, n + p * d, d)?);
    }
    Ok(out)
}

struct RmsNormOp {
    eps: f32,
}

impl CustomOp2 for RmsNormOp {
    fn name(&self) -> &'static str {
        "policies-rms-norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w) = (f32_data(xs, xl, self.name())?, f32_data(ws, wl, self.name())?);
        let mut y = vec![0f32; x.len()];
        for (x, y) in rows(x, xl, w.len(), self.name())?.zip(y.chunks_exact_mut(w.len())) {
            let r = inv_rms(x, self.eps);
            for ((y, x), w) in y.iter_mut().zip(x).zip(w) {
                *y = x * r * w;
            }
        }
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &RmsNormBwd { eps: self.eps })?;
        let mut g = split_packed(&packed, x, w.elem_count(), 1)?.into_iter();
        Ok((g.next(), g.next()))
    }
}

/// With r = 1 / rms(x) and h = g w: dx = r h - x r^3 mean(h x), dw = sum_rows g x r.
struct RmsNormBwd {
    eps: f32,
}

impl CustomOp3 for RmsNormBwd {
    fn name(&self) -> &'static str {
        "policies-rms-norm-bwd"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(xs, xl, self.name())?;
        let w = f32_data(ws, wl, self.name())?;
        let g = f32_data(gs, gl, self.name())?;
        let d = w.len();
        let n = x.len();
        let mut out = vec![0f32; n + d];
        let (dx, dw) = out.split_at_mut(n);
        for ((x, g), dx) in
            rows(x, xl, d, self.name())?.zip(g.chunks_exact(d)).zip(dx.chunks_exact_mut(d))
        {
            let r = inv_rms(x, self.eps);
            let dot = x.iter().zip(g).zip(w).map(|((x, g), w)| x * g * w).sum::<f32>();
            let c = r * r * r * dot / d as f32;
            for i in 0..d {
                dx[i] = r * g[i] * w[i] - c * x[i];
                dw[i] += g[i] * x[i] * r;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(n + d)))
    }
}

struct LayerNormOp {
    eps: f32,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "policies-layer-norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(xs, xl, self.name())?;
        let w = f32_data(ws, wl, self.name())?;
        let b = f32_data(bs, bl, self.name())?;
        let mut y = vec![0f32; x.len()];
        for (x, y) in rows(x, xl, w.len(), self.name())?.zip(y.chunks_exact_mut(w.len())) {
            let (mean, r) = moments(x, self.eps);
            for (((y, x), w), b) in y.iter_mut().zip(x).zip(w).zip(b) {
                *y = (x - mean) * r * w + b;
            }
        }
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &LayerNormBwd { eps: self.eps })?;
        let mut g = split_packed(&packed, x, w.elem_count(), 2)?.into_iter();
        Ok((g.next(), g.next(), g.next()))
    }
}

/// With xh = (x - mean) r and h = g w: dx = r (h - mean(h) - xh mean(h xh)),
/// dw = sum_rows g xh, db = sum_rows g.
struct LayerNormBwd {
    eps: f32,
}

impl CustomOp3 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "policies-layer-norm-bwd"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(xs, xl, self.name())?;
        let w = f32_data(ws, wl, self.name())?;
        let g = f32_data(gs, gl, self.name())?;
        let d = w.len();
        let n = x.len();
        let mut out = vec![0f32; n + 2 * d];
        let (dx, dwb) = out.split_at_mut(n);
        let (dw, db) = dwb.split_at_mut(d);
        for ((x, g), dx) in
            rows(x, xl, d, self.name())?.zip(g.chunks_exact(d)).zip(dx.chunks_exact_mut(d))
        {
            let (mean, r) = moments(x, self.eps);
            let (mut mh, mut mhx) = (0f32, 0f32);
            for i in 0..d {
                let h = g[i] * w[i];
                mh += h;
                mhx += h * (x[i] - mean) * r;
            }
            let (mh, mhx) = (mh / d as f32, mhx / d as f32);
            for i in 0..d {
                let xh = (x[i] - mean) * r;
                dx[i] = r * (g[i] * w[i] - mh - xh * mhx);
                dw[i] += g[i] * xh;
                db[i] += g[i];
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(n + 2 * d)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::ops::tests::assert_close;
    use candle_core::{DType, Device, Var};

    #[test]
    fn norms_match_their_definitions() -> Result<()> {
        let dev = Device::Cpu;
        let vb = VarBuilder::zeros(DType::F32, &dev);
        let x = Tensor::new(&[[1f32, 2.0, 3.0, 6.0]], &dev)?;
        // Zero-initialised weights give zeros; check the normalisation with unit weights instead.
        let ones = Tensor::ones(4, DType::F32, &dev)?;
        let rms = RmsNorm { weight: ones.clone(), eps: 0.0 }.forward(&x)?.to_vec2::<f32>()?;
        let r = (50f32 / 4.0).sqrt();
        assert!(rms[0].iter().zip([1.0, 2.0, 3.0, 6.0]).all(|(a, b)| (a - b / r).abs() < 1e-6));
        let ln = LayerNorm { weight: ones, bias: Tensor::full(0.5f32, 4, &dev)?, eps: 0.0 }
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

    /// Fused against composite: values, and the gradients of the input and every parameter.
    fn check(
        fused: impl Fn(&Tensor, &[Tensor]) -> Result<Tensor>,
        composite: impl Fn(&Tensor, &[Tensor]) -> Result<Tensor>,
        params: usize,
    ) -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(5);
        let (shape, d) = ((3, 4, 24), 24);
        // An offset mean and a non-unit scale, so centring and scaling both matter.
        let x = Var::from_tensor(&crate::rng::randn(&mut rng, shape, &dev)?.affine(1.5, 0.7)?)?;
        let ps: Vec<Var> = (0..params)
            .map(|_| Var::from_tensor(&crate::rng::randn(&mut rng, d, &dev)?))
            .collect::<Result<_>>()?;
        let pt: Vec<Tensor> = ps.iter().map(|p| p.as_tensor().clone()).collect();
        let probe = crate::rng::randn(&mut rng, shape, &dev)?;
        let (a, b) = (fused(&x, &pt)?, composite(&x, &pt)?);
        assert_close(&a, &b, 1e-5)?;
        let ga = (a * &probe)?.sum_all()?.backward()?;
        let gb = (b * &probe)?.sum_all()?.backward()?;
        for v in std::iter::once(&x).chain(&ps) {
            assert_close(ga.get(v.as_tensor()).unwrap(), gb.get(v.as_tensor()).unwrap(), 1e-4)?;
        }
        Ok(())
    }

    #[test]
    fn fused_rms_norm_matches_composite_in_values_and_gradients() -> Result<()> {
        check(|x, p| rms_norm(x, &p[0], 1e-6), |x, p| rms_norm_composite(x, &p[0], 1e-6), 1)
    }

    #[test]
    fn fused_layer_norm_matches_composite_in_values_and_gradients() -> Result<()> {
        check(
            |x, p| layer_norm(x, &p[0], &p[1], 1e-5),
            |x, p| layer_norm_composite(x, &p[0], &p[1], 1e-5),
            2,
        )
    }

    #[test]
    fn fused_norms_refuse_a_mismatched_width() {
        let dev = Device::Cpu;
        let x = Tensor::ones((2, 5), DType::F32, &dev).unwrap();
        let w = Tensor::ones(4, DType::F32, &dev).unwrap();
        assert!(rms_norm(&x, &w, 1e-6).is_err());
        assert!(layer_norm(&x, &w, &w, 1e-6).is_err());
    }
}
