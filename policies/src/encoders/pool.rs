//! 2-D max pooling with implicit -inf padding and a backward pass. candle 0.11's `max_pool2d` has
//! no padding and no backward when the kernel differs from the stride, which ResNet's 3x3
//! stride-2 stem pool needs in training.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

#[derive(Debug, Clone, Copy)]
struct Pool {
    kernel: usize,
    stride: usize,
    padding: usize,
}

impl Pool {
    fn out_dims(&self, dims: &[usize]) -> Result<(usize, usize, usize, usize)> {
        let &[n, c, h, w] = dims else {
            candle_core::bail!("max_pool2d: expected [N, C, H, W], got {dims:?}");
        };
        let (k, p) = (self.kernel, self.padding);
        if h + 2 * p < k || w + 2 * p < k || p > k / 2 {
            candle_core::bail!("max_pool2d: kernel {k}, padding {p} do not fit [{h}, {w}]");
        }
        Ok((n * c, (h + 2 * p - k) / self.stride + 1, (w + 2 * p - k) / self.stride + 1, h * w))
    }

    /// Calls `visit(plane, out_index, argmax_index)` for every output of every plane; the argmax
    /// is the first maximum in row-major window order (PyTorch's choice on ties).
    fn scan<T: Copy + PartialOrd>(
        &self,
        x: &[T],
        dims: &[usize],
        mut visit: impl FnMut(usize, usize, usize),
    ) -> Result<()> {
        let (planes, oh, ow, hw) = self.out_dims(dims)?;
        let (h, w) = (dims[2] as isize, dims[3] as isize);
        let (k, s, p) = (self.kernel as isize, self.stride as isize, self.padding as isize);
        for plane in 0..planes {
            let src = &x[plane * hw..(plane + 1) * hw];
            for oy in 0..oh as isize {
                for ox in 0..ow as isize {
                    let mut best: Option<(T, usize)> = None;
                    for y in (oy * s - p).max(0)..(oy * s - p + k).min(h) {
                        for xx in (ox * s - p).max(0)..(ox * s - p + k).min(w) {
                            let i = (y * w + xx) as usize;
                            if best.is_none_or(|(b, _)| src[i] > b) {
                                best = Some((src[i], i));
                            }
                        }
                    }
                    let (_, arg) = best.expect("padding <= kernel / 2 leaves a real pixel");
                    visit(plane, (oy * ow as isize + ox) as usize, arg);
                }
            }
        }
        Ok(())
    }
}

fn contiguous<'a, T>(v: &'a [T], l: &Layout) -> Result<&'a [T]> {
    let (start, end) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("max_pool2d: input must be contiguous".into()))?;
    Ok(&v[start..end])
}

impl CustomOp1 for Pool {
    fn name(&self) -> &'static str {
        "policies-max-pool2d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = layout.dims();
        let (planes, oh, ow, _) = self.out_dims(dims)?;
        let shape = Shape::from((dims[0], dims[1], oh, ow));
        macro_rules! fwd {
            ($v:expr, $variant:ident) => {{
                let x = contiguous($v, layout)?;
                let mut out = vec![Default::default(); planes * oh * ow];
                self.scan(x, dims, |plane, o, arg| {
                    out[plane * oh * ow + o] = x[plane * dims[2] * dims[3] + arg]
                })?;
                CpuStorage::$variant(out)
            }};
        }
        let out = match storage {
            CpuStorage::F32(v) => fwd!(v, F32),
            CpuStorage::F64(v) => fwd!(v, F64),
            _ => candle_core::bail!("max_pool2d: only f32 and f64 on the CPU"),
        };
        Ok((out, shape))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(&grad_res.contiguous()?, &PoolGrad(*self))?))
    }
}

/// (input, output gradient) -> input gradient: each output's gradient goes to its argmax.
struct PoolGrad(Pool);

impl CustomOp2 for PoolGrad {
    fn name(&self) -> &'static str {
        "policies-max-pool2d-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = l1.dims();
        let (planes, oh, ow, hw) = self.0.out_dims(dims)?;
        if l2.dims() != [dims[0], dims[1], oh, ow] {
            candle_core::bail!("max_pool2d grad: gradient shape {:?}", l2.dims());
        }
        macro_rules! bwd {
            ($x:expr, $g:expr, $variant:ident) => {{
                let (x, g) = (contiguous($x, l1)?, contiguous($g, l2)?);
                let mut out = vec![Default::default(); planes * hw];
                self.0.scan(x, dims, |plane, o, arg| {
                    out[plane * hw + arg] += g[plane * oh * ow + o]
                })?;
                CpuStorage::$variant(out)
            }};
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(g)) => bwd!(x, g, F32),
            (CpuStorage::F64(x), CpuStorage::F64(g)) => bwd!(x, g, F64),
            _ => candle_core::bail!("max_pool2d grad: only f32 and f64 on the CPU"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// Max pooling of [N, C, H, W] with a square `kernel`, `stride` and -inf `padding` (as
/// `torch.nn.MaxPool2d(kernel, stride, padding)`), differentiable. CPU only.
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Pool { kernel, stride, padding })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    #[test]
    fn forward_matches_candle_and_padding_is_minus_infinity() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(3);
        let x = crate::rng::randn(&mut rng, (2, 3, 7, 6), &dev)?;
        // Without padding and with kernel = stride candle's own pool is a reference.
        let ours = max_pool2d(&x, 2, 2, 0)?;
        let theirs = x.max_pool2d(2)?;
        assert_eq!(ours.dims(), theirs.dims());
        assert_eq!((ours - theirs)?.abs()?.max_all()?.to_scalar::<f32>()?, 0.0);
        // 3x3 / 2 / 1 on 7x6 -> 4x3 (torch's size rule); an all-negative input shows the padding
        // never wins, and the corner output is the max of the top-left 2x2.
        let neg = (x.abs()? * -1.0)?.affine(1.0, -1.0)?;
        let y = max_pool2d(&neg, 3, 2, 1)?;
        assert_eq!(y.dims(), &[2, 3, 4, 3]);
        let corner = neg.narrow(2, 0, 2)?.narrow(3, 0, 2)?.flatten_from(2)?.max(2)?;
        let got = y.narrow(2, 0, 1)?.narrow(3, 0, 1)?.flatten_from(2)?.squeeze(2)?;
        assert_eq!((corner - got)?.abs()?.max_all()?.to_scalar::<f32>()?, 0.0);
        assert!(y.max_all()?.to_scalar::<f32>()? < -1.0);
        Ok(())
    }

    #[test]
    fn backward_matches_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(4);
        // f64 and distinct values, so that no window has a tie within the step h.
        let x0 = crate::rng::randn(&mut rng, (1, 2, 7, 8), &dev)?.to_dtype(DType::F64)?;
        let w = crate::rng::randn(&mut rng, (1, 2, 4, 4), &dev)?.to_dtype(DType::F64)?;
        let x = Var::from_tensor(&x0)?;
        let f = |t: &Tensor| -> Result<Tensor> { (max_pool2d(t, 3, 2, 1)? * &w)?.sum_all() };
        let grad = f(x.as_tensor())?.backward()?;
        let g = grad.get(&x).unwrap().flatten_all()?.to_vec1::<f64>()?;
        let base = x0.flatten_all()?.to_vec1::<f64>()?;
        let h = 1e-6;
        let at = |i: usize, d: f64| -> Result<f64> {
            let mut v = base.clone();
            v[i] += d;
            f(&Tensor::from_vec(v, x0.shape(), &dev)?)?.to_scalar::<f64>()
        };
        let mut nonzero = 0;
        for (i, &gi) in g.iter().enumerate() {
            let fd = (at(i, h)? - at(i, -h)?) / (2.0 * h);
            assert!((fd - gi).abs() < 1e-6, "x[{i}]: backward {gi}, finite difference {fd}");
            nonzero += (gi != 0.0) as usize;
        }
        // Overlapping windows: some inputs win several windows, most win none.
        assert!(nonzero > 5 && nonzero < g.len() / 2, "{nonzero} of {} inputs", g.len());
        Ok(())
    }
}
