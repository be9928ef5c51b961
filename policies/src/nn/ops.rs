//! Fused CPU kernels with hand-written backward passes: last-dimension softmax, erf-GELU and
//! the bias add of a linear layer. candle's fused softmax has no backward, and the composite
//! forms cost several full passes (and temporaries) over the activations in the backward. Other
//! devices and dtypes fall back to the composite forms.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, D, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::fastmath::{self, vectorized};

/// The contiguous f32 data of a CPU tensor argument.
pub(crate) fn f32_data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let (start, end) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: input must be contiguous")))?;
    match s {
        CpuStorage::F32(v) => Ok(&v[start..end]),
        _ => candle_core::bail!("{op}: only f32 on the CPU"),
    }
}

/// Whether the fused CPU kernels apply to all of `ts`.
pub(crate) fn fused_cpu(ts: &[&Tensor]) -> bool {
    ts.iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

fn last_dim(l: &Layout) -> usize {
    l.shape().dims().last().copied().unwrap_or(1).max(1)
}

/// Below this many elements a kernel runs on the calling thread: splitting costs more.
const PAR_MIN_LEN: usize = 1 << 15;

/// Runs `f(start, part)` over `dst` in parts of whole rows of `row` elements, `start` being the
/// part's offset in `dst`; on rayon's threads when `dst` is large. candle's element-wise thread
/// pool is off in training and eval (harness/src/main.rs), so without this one core would idle
/// through them in `act`. Each output element depends only on its own row, so the result does
/// not depend on the split.
fn for_row_parts(dst: &mut [f32], row: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let threads = rayon::current_num_threads();
    if dst.len() < PAR_MIN_LEN || threads == 1 {
        return f(0, dst);
    }
    // A few parts per thread, so a thread slowed by other work does not hold up the rest.
    let part = (dst.len() / row).div_ceil(4 * threads).max(1) * row;
    dst.par_chunks_mut(part).enumerate().for_each(|(i, p)| f(i * part, p));
}

/// Turns a row of logits with maximum `max` into probabilities: e^(y - max) / sum.
#[inline(always)]
fn normalize_exp(row: &mut [f32], max: f32) {
    vectorized(|| {
        for y in row.iter_mut() {
            *y = fastmath::exp(*y - max);
        }
        let inv = 1.0 / row.iter().sum::<f32>();
        for y in row.iter_mut() {
            *y *= inv;
        }
    })
}

/// softmax(scale x) over the last dimension.
struct SoftmaxLastDim {
    scale: f32,
}

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "policies-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = f32_data(storage, layout, self.name())?;
        let dim = last_dim(layout);
        let mut dst = vec![0f32; src.len()];
        for_row_parts(&mut dst, dim, |start, part| {
            for (s, d) in src[start..].chunks_exact(dim).zip(part.chunks_exact_mut(dim)) {
                let mut max = f32::NEG_INFINITY;
                for (x, y) in s.iter().zip(d.iter_mut()) {
                    *y = self.scale * x;
                    max = max.max(*y);
                }
                normalize_exp(d, max);
            }
        });
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad_res.contiguous()?, &SoftmaxBwd { scale: self.scale })?))
    }
}

/// d softmax(scale x): scale y (g - sum(g y)), one pass per row.
struct SoftmaxBwd {
    scale: f32,
}

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "policies-softmax-last-dim-bwd"
    }

    fn cpu_fwd(
        &self,
        ys: &CpuStorage,
        yl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (y, g) = (f32_data(ys, yl, self.name())?, f32_data(gs, gl, self.name())?);
        let dim = last_dim(yl);
        let mut dx = vec![0f32; y.len()];
        for_row_parts(&mut dx, dim, |start, part| {
            for ((y, g), dx) in y[start..]
                .chunks_exact(dim)
                .zip(g[start..].chunks_exact(dim))
                .zip(part.chunks_exact_mut(dim))
            {
                let dot: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
                for ((dx, y), g) in dx.iter_mut().zip(y).zip(g) {
                    *dx = self.scale * y * (g - dot);
                }
            }
        });
        Ok((CpuStorage::F32(dx), yl.shape().clone()))
    }
}

/// Softmax over the last dimension, differentiable on every device.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if fused_cpu(&[x]) {
        x.contiguous()?.apply_op1(SoftmaxLastDim { scale: 1.0 })
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

/// softmax(scale s + mask) over the last dimension in one pass, reading the additive mask
/// through its broadcast strides, so neither the scaled scores nor a [B, heads, Nq, Nk] mask is
/// materialised. The mask is a constant: it gets no gradient.
struct ScaledMaskedSoftmax {
    scale: f32,
}

/// Offsets of every index of a strided layout's dimensions but its `inner` last ones, in
/// row-major order: the rows (`inner` = 1) or the matrices (`inner` = 2) of a tensor.
pub(crate) fn leading_offsets(l: &Layout, inner: usize) -> Vec<usize> {
    let dims = l.shape().dims();
    let lead = dims.len().saturating_sub(inner);
    let mut offsets = vec![l.start_offset()];
    // Outermost dimension first: every offset so far fans out over the next dimension's indices.
    for (&n, &stride) in dims[..lead].iter().zip(&l.stride()[..lead]) {
        offsets = offsets.iter().flat_map(|&o| (0..n).map(move |i| o + i * stride)).collect();
    }
    offsets
}

impl CustomOp2 for ScaledMaskedSoftmax {
    fn name(&self) -> &'static str {
        "policies-scaled-masked-softmax"
    }

    fn cpu_fwd(
        &self,
        ss: &CpuStorage,
        sl: &Layout,
        ms: &CpuStorage,
        ml: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let src = f32_data(ss, sl, self.name())?;
        let CpuStorage::F32(mask) = ms else {
            candle_core::bail!("{}: only f32 masks", self.name())
        };
        if ml.shape() != sl.shape() {
            candle_core::bail!(
                "{}: mask {:?} for scores {:?}",
                self.name(),
                ml.shape(),
                sl.shape()
            );
        }
        let dim = last_dim(sl);
        let mstride = ml.stride().last().copied().unwrap_or(1);
        let mask_rows = leading_offsets(ml, 1);
        let mut dst = vec![0f32; src.len()];
        for_row_parts(&mut dst, dim, |start, part| {
            for ((s, d), mo) in src[start..]
                .chunks_exact(dim)
                .zip(part.chunks_exact_mut(dim))
                .zip(&mask_rows[start / dim..])
            {
                let mut max = f32::NEG_INFINITY;
                for (j, (x, y)) in s.iter().zip(d.iter_mut()).enumerate() {
                    *y = self.scale * x + mask[mo + j * mstride];
                    max = max.max(*y);
                }
                normalize_exp(d, max);
            }
        });
        Ok((CpuStorage::F32(dst), sl.shape().clone()))
    }

    fn bwd(
        &self,
        _s: &Tensor,
        _mask: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = res.apply_op2_no_bwd(&grad_res.contiguous()?, &SoftmaxBwd { scale: self.scale })?;
        Ok((Some(g), None))
    }
}

/// softmax(scale * scores + mask) over the last dimension; `mask` is additive and broadcasts to
/// the scores (see [`super::additive_mask`]). Differentiable in the scores on every device.
pub fn scaled_masked_softmax(scores: &Tensor, scale: f64, mask: Option<&Tensor>) -> Result<Tensor> {
    match mask {
        Some(m) if fused_cpu(&[scores, m]) => scores.contiguous()?.apply_op2(
            &m.broadcast_as(scores.shape())?,
            ScaledMaskedSoftmax { scale: scale as f32 },
        ),
        Some(m) => softmax_last_dim(&(scores * scale)?.broadcast_add(m)?),
        None if fused_cpu(&[scores]) => {
            scores.contiguous()?.apply_op1(SoftmaxLastDim { scale: scale as f32 })
        }
        None => softmax_last_dim(&(scores * scale)?),
    }
}

/// erf-GELU, x Phi(x).
#[derive(Clone, Copy)]
struct GeluErf;

/// Phi(x), the standard normal CDF.
#[inline(always)]
fn normal_cdf(x: f32) -> f32 {
    0.5 * (1.0 + fastmath::erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// 1 / sqrt(2 pi): the standard normal density's scale.
const INV_SQRT_2PI: f32 = 0.5 * std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::FRAC_1_SQRT_2;

impl Pointwise for GeluErf {
    const NAME: &'static str = "policies-gelu-erf";
    const BWD_NAME: &'static str = "policies-gelu-erf-bwd";
    #[inline(always)]
    fn value(x: f32) -> f32 {
        x * normal_cdf(x)
    }
    /// Phi(x) + x phi(x).
    #[inline(always)]
    fn derivative(x: f32) -> f32 {
        normal_cdf(x) + x * INV_SQRT_2PI * fastmath::exp(-0.5 * x * x)
    }
}

/// erf-GELU (PyTorch's default), differentiable on every device.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if fused_cpu(&[x]) { x.contiguous()?.apply_op1(Fwd(GeluErf)) } else { x.gelu_erf() }
}

/// An element-wise function with its derivative, run as one fused kernel each way: candle's
/// `gelu_erf`, `gelu` (tanh form) and `silu` call libm's erf, tanh, pow and exp per element,
/// which keep the loop scalar (~20% of the baselines' training step in `perf`).
trait Pointwise: Send + Sync + Copy + 'static {
    const NAME: &'static str;
    const BWD_NAME: &'static str;
    fn value(x: f32) -> f32;
    fn derivative(x: f32) -> f32;
}

/// tanh u = 1 - 2 / (e^{2u} + 1), through the vectorising exp; exact at the saturated ends.
#[inline(always)]
fn tanh(u: f32) -> f32 {
    1.0 - 2.0 / (fastmath::exp(2.0 * u) + 1.0)
}

/// The sigmoid 1 / (1 + e^-x).
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fastmath::exp(-x))
}

/// sqrt(2 / pi), GELU's tanh-form constant.
const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const GELU_CUBIC: f32 = 0.044_715;

/// GELU's tanh form, PyTorch's `approximate="tanh"`: x (1 + tanh(k (x + 0.044715 x^3))) / 2.
#[derive(Clone, Copy)]
struct GeluTanh;

impl Pointwise for GeluTanh {
    const NAME: &'static str = "policies-gelu-tanh";
    const BWD_NAME: &'static str = "policies-gelu-tanh-bwd";
    #[inline(always)]
    fn value(x: f32) -> f32 {
        0.5 * x * (1.0 + tanh(SQRT_2_OVER_PI * (x + GELU_CUBIC * x * x * x)))
    }
    #[inline(always)]
    fn derivative(x: f32) -> f32 {
        let t = tanh(SQRT_2_OVER_PI * (x + GELU_CUBIC * x * x * x));
        0.5 * (1.0 + t)
            + 0.5 * x * (1.0 - t * t) * SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_CUBIC * x * x)
    }
}

/// SiLU, x sigmoid(x).
#[derive(Clone, Copy)]
struct Silu;

impl Pointwise for Silu {
    const NAME: &'static str = "policies-silu";
    const BWD_NAME: &'static str = "policies-silu-bwd";
    #[inline(always)]
    fn value(x: f32) -> f32 {
        x * sigmoid(x)
    }
    #[inline(always)]
    fn derivative(x: f32) -> f32 {
        let s = sigmoid(x);
        s * (1.0 + x * (1.0 - s))
    }
}

/// The forward kernel of a [`Pointwise`] function.
struct Fwd<F>(F);
/// Its backward: upstream gradient times the derivative at the input.
struct Bwd<F>(F);

impl<F: Pointwise> CustomOp1 for Fwd<F> {
    fn name(&self) -> &'static str {
        F::NAME
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(storage, layout, self.name())?;
        let mut y = vec![0f32; x.len()];
        for_row_parts(&mut y, 1, |start, part| {
            vectorized(|| {
                for (y, &x) in part.iter_mut().zip(&x[start..]) {
                    *y = F::value(x);
                }
            })
        });
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(&grad_res.contiguous()?, &Bwd(self.0))?))
    }
}

impl<F: Pointwise> CustomOp2 for Bwd<F> {
    fn name(&self) -> &'static str {
        F::BWD_NAME
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, g) = (f32_data(xs, xl, self.name())?, f32_data(gs, gl, self.name())?);
        let mut dx = vec![0f32; x.len()];
        for_row_parts(&mut dx, 1, |start, part| {
            vectorized(|| {
                for ((dx, &x), &g) in part.iter_mut().zip(&x[start..]).zip(&g[start..]) {
                    *dx = g * F::derivative(x);
                }
            })
        });
        Ok((CpuStorage::F32(dx), xl.shape().clone()))
    }
}

/// tanh-GELU (PyTorch's `approximate="tanh"`, candle's `gelu`), differentiable on every device.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if fused_cpu(&[x]) { x.contiguous()?.apply_op1(Fwd(GeluTanh)) } else { x.gelu() }
}

/// SiLU, differentiable on every device.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    if fused_cpu(&[x]) { x.contiguous()?.apply_op1(Fwd(Silu)) } else { x.silu() }
}

/// y + b over the last dimension of y, for a bias b of that width. candle's broadcast_add
/// backward reduces the gradient over the broadcast rows with an index division per element
/// (~13% of a training step); here the bias gradient is a column sum accumulated row by row.
struct BiasAdd;

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "policies-bias-add"
    }

    fn cpu_fwd(
        &self,
        ys: &CpuStorage,
        yl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (y, b) = (f32_data(ys, yl, self.name())?, f32_data(bs, bl, self.name())?);
        if b.len() != last_dim(yl) {
            candle_core::bail!("{}: bias {:?} for input {:?}", self.name(), bl.shape(), yl.shape());
        }
        let mut out = vec![0f32; y.len()];
        vectorized(|| {
            for (out, y) in out.chunks_exact_mut(b.len()).zip(y.chunks_exact(b.len())) {
                for ((o, y), b) in out.iter_mut().zip(y).zip(b) {
                    *o = y + b;
                }
            }
        });
        Ok((CpuStorage::F32(out), yl.shape().clone()))
    }

    fn bwd(
        &self,
        _y: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = grad_res.contiguous()?;
        let db = g.apply_op1_no_bwd(&ColumnSum)?.reshape(b.shape())?;
        Ok((Some(g), Some(db)))
    }
}

/// Sum over every dimension but the last: [..., n] -> [n].
struct ColumnSum;

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "policies-column-sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_data(storage, layout, self.name())?;
        let n = last_dim(layout);
        let mut sum = vec![0f32; n];
        vectorized(|| {
            for row in g.chunks_exact(n) {
                for (s, g) in sum.iter_mut().zip(row) {
                    *s += g;
                }
            }
        });
        Ok((CpuStorage::F32(sum), Shape::from(n)))
    }
}

/// `y + bias`, the bias [n] broadcast over every row of y [..., n]; differentiable in both on
/// every device.
pub fn bias_add(y: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if fused_cpu(&[y, bias]) {
        y.contiguous()?.apply_op2(&bias.contiguous()?, BiasAdd)
    } else {
        y.broadcast_add(bias)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// max |a - b| <= tol * max |b|: relative to the reference's scale, so entries near zero do
    /// not need an absolute floor of their own.
    pub(crate) fn assert_close(a: &Tensor, b: &Tensor, tol: f64) -> Result<()> {
        assert_eq!(a.dims(), b.dims());
        let diff = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()? as f64;
        let scale = b.abs()?.max_all()?.to_scalar::<f32>()? as f64;
        assert!(scale > 0.0, "reference is all zeros");
        assert!(diff <= tol * scale, "differs by {diff} at scale {scale}");
        Ok(())
    }

    /// Values and input gradients of `fused` and `composite` on the same input, through a
    /// random linear read-out so every output entry gets a different upstream gradient.
    pub(crate) fn check_unary(
        shape: &[usize],
        fused: impl Fn(&Tensor) -> Result<Tensor>,
        composite: impl Fn(&Tensor) -> Result<Tensor>,
    ) -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(11);
        let x = Var::from_tensor(&(crate::rng::randn(&mut rng, shape, &dev)? * 2.0)?)?;
        let probe = crate::rng::randn(&mut rng, shape, &dev)?;
        let (a, b) = (fused(&x)?, composite(&x)?);
        assert_close(&a, &b, 1e-5)?;
        let ga = (a * &probe)?.sum_all()?.backward()?;
        let gb = (b * &probe)?.sum_all()?.backward()?;
        assert_close(ga.get(x.as_tensor()).unwrap(), gb.get(x.as_tensor()).unwrap(), 1e-4)
    }

    #[test]
    fn softmax_matches_composite_in_values_and_gradients() -> Result<()> {
        check_unary(&[3, 5, 7], softmax_last_dim, |x| candle_nn::ops::softmax(x, D::Minus1))
    }

    #[test]
    fn scaled_masked_softmax_matches_composite_in_values_and_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(2);
        // Masks of every broadcast form the models use: per key, per (query, key), full.
        let masks = [
            crate::rng::randn(&mut rng, (2, 1, 1, 7), &dev)?,
            crate::rng::randn(&mut rng, (5, 7), &dev)?,
            crate::rng::randn(&mut rng, (2, 3, 5, 7), &dev)?,
        ];
        for m in &masks {
            let m = &((m.ge(0.0)?.to_dtype(DType::F32)? - 1.0)? * 1e9)?;
            check_unary(
                &[2, 3, 5, 7],
                |x| scaled_masked_softmax(x, 0.35, Some(m)),
                |x| candle_nn::ops::softmax(&(x * 0.35)?.broadcast_add(m)?, D::Minus1),
            )?;
        }
        check_unary(
            &[2, 3, 5, 7],
            |x| scaled_masked_softmax(x, 0.35, None),
            |x| candle_nn::ops::softmax(&(x * 0.35)?, D::Minus1),
        )
    }

    #[test]
    fn gelu_matches_composite_in_values_and_gradients() -> Result<()> {
        check_unary(&[4, 33], gelu_erf, |x| x.gelu_erf())
    }

    #[test]
    fn gelu_tanh_and_silu_match_composite_in_values_and_gradients() -> Result<()> {
        for shape in [&[4, 33][..], &[64, 40, 16]] {
            check_unary(shape, gelu_tanh, |x| x.gelu())?;
            check_unary(shape, silu, |x| x.silu())?;
        }
        // Saturated inputs: tanh and the sigmoid reach their limits without NaN.
        let x = Tensor::new(&[-100f32, -20.0, 0.0, 20.0, 100.0], &Device::Cpu)?;
        assert_close(&gelu_tanh(&x)?, &x.gelu()?, 1e-6)?;
        assert_close(&silu(&x)?, &x.silu()?, 1e-6)
    }

    #[test]
    fn bias_add_matches_broadcast_add_in_values_and_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(5);
        let y = Var::from_tensor(&crate::rng::randn(&mut rng, (3, 4, 6), &dev)?)?;
        let b = Var::from_tensor(&crate::rng::randn(&mut rng, 6, &dev)?)?;
        let probe = crate::rng::randn(&mut rng, (3, 4, 6), &dev)?;
        let (fused, composite) = (bias_add(&y, &b)?, y.broadcast_add(&b)?);
        assert_close(&fused, &composite, 1e-6)?;
        let gf = (fused * &probe)?.sum_all()?.backward()?;
        let gc = (composite * &probe)?.sum_all()?.backward()?;
        for v in [&y, &b] {
            let (a, c) = (gf.get(v.as_tensor()).unwrap(), gc.get(v.as_tensor()).unwrap());
            assert_eq!(a.dims(), v.dims());
            assert_close(a, c, 1e-5)?;
        }
        assert!(bias_add(&y, &b.narrow(0, 0, 5)?).is_err());
        Ok(())
    }

    #[test]
    fn inputs_split_across_threads_match_composite_in_values_and_gradients() -> Result<()> {
        // 40960 elements: above PAR_MIN_LEN, so the kernels run in parts on rayon's threads.
        let shape = [64, 40, 16];
        assert!(shape.iter().product::<usize>() >= PAR_MIN_LEN);
        check_unary(&shape, gelu_erf, |x| x.gelu_erf())?;
        check_unary(&shape, softmax_last_dim, |x| candle_nn::ops::softmax(x, D::Minus1))?;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(4);
        let mask = crate::rng::randn(&mut rng, (64, 1, 16), &Device::Cpu)?;
        check_unary(
            &shape,
            |x| scaled_masked_softmax(x, 0.5, Some(&mask)),
            |x| candle_nn::ops::softmax(&(x * 0.5)?.broadcast_add(&mask)?, D::Minus1),
        )
    }

    #[test]
    fn fused_ops_accept_strided_inputs() -> Result<()> {
        let x = Tensor::arange(0f32, 12.0, &Device::Cpu)?.reshape((3, 4))?.affine(0.3, -1.5)?;
        assert_close(&gelu_erf(&x.t()?)?, &x.t()?.gelu_erf()?, 1e-6)?;
        assert_close(
            &softmax_last_dim(&x.t()?)?,
            &candle_nn::ops::softmax(&x.t()?, D::Minus1)?,
            1e-6,
        )
    }
}
