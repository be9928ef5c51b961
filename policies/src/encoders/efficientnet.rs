//! EfficientNet-Lite0 (Tan & Le 2019, the Lite variant: no squeeze-excitation, ReLU6), frozen,
//! returning the feature map of its last stride-16 stage as tokens: one per 16x16 pixels, 112
//! wide. It stands in for the paper's DINOv2-S where no registry carries DINOv2's weights: an
//! ImageNet-pretrained trunk whose features place a small object where a stem trained from
//! scratch on a hundred scenes does not (results/ablations/pick_cup_small/, section 9).
//!
//! Weights: the `efficientnet_pytorch` layout (`_conv_stem`, `_bn0`, `_blocks.<i>._expand_conv`,
//! `_depthwise_conv`, `_project_conv`, `_bn0/1/2`), converted to safetensors by `just setup`.
//! BatchNorm is folded into each convolution at load (inference statistics, eps 1e-3), and every
//! convolution pads as TensorFlow's `SAME` does (more on the bottom/right for stride 2), as the
//! model was trained.

use std::path::Path;

use candle_core::{CpuStorage, CustomOp3, DType, Device, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

/// BatchNorm's epsilon in the reference implementation.
const BN_EPS: f64 = 1e-3;
/// ImageNet channel statistics (RGB in [0, 1]), `efficientnet_pytorch`'s input convention.
/// TensorFlow's Lite checkpoints take (x - 0.5) / 0.5 instead; which one this port was trained
/// with is not documented, and the read-out of results/ablations/pick_cup_small/ used these.
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The stages of MBConv blocks up to the tokens (EfficientNet-B0's table, which Lite0 keeps;
/// its last two stages, 192 and 320 channels at stride 32, are not run): (repeats, kernel,
/// stride of the first block, expansion, output channels).
const STAGES: [(usize, usize, usize, usize, usize); 5] =
    [(1, 3, 1, 1, 16), (2, 3, 2, 6, 24), (2, 5, 2, 6, 40), (3, 3, 2, 6, 80), (3, 5, 1, 6, 112)];
/// Width of the tokens.
pub const TOKEN_DIM: usize = 112;
/// Pixels per token along each side: one token per 16x16 pixels.
pub const STRIDE: usize = 16;
/// Bumped whenever this code gives other tokens for the same weights and images (input
/// normalisation, stages run, padding): caches of tokens and checkpoints trained on them are
/// keyed by it, so stale ones are recomputed or refused instead of silently reused.
pub const OUTPUT_REVISION: u32 = 1;

/// A convolution with BatchNorm folded in and TensorFlow `SAME` padding.
struct SameConv {
    conv: Conv2d,
    kernel: usize,
    stride: usize,
    /// One filter per channel: run as k² shifted multiply-adds, since candle's grouped
    /// convolution runs one convolution per group (hundreds per layer here; a 10-episode
    /// feature fill took 29.1 s this way, 33.6 through the grouped convolution).
    depthwise: bool,
}

impl SameConv {
    /// `conv` (weight [out, in / groups, k, k], no bias) followed by BatchNorm `bn`.
    fn load(
        vb: &VarBuilder,
        conv: &str,
        bn: &str,
        shape: (usize, usize, usize),
        stride: usize,
        groups: usize,
    ) -> Result<Self> {
        let (out, inp, k) = shape;
        let w = vb.get((out, inp / groups, k, k), &format!("{conv}.weight"))?;
        let bn = vb.pp(bn);
        let (gamma, beta) = (bn.get(out, "weight")?, bn.get(out, "bias")?);
        let (mean, var) = (bn.get(out, "running_mean")?, bn.get(out, "running_var")?);
        let scale = (gamma / (var + BN_EPS)?.sqrt()?)?;
        let bias = (beta - (mean * &scale)?)?;
        let w = w.broadcast_mul(&scale.reshape((out, 1, 1, 1))?)?;
        let cfg = Conv2dConfig { stride, groups, ..Default::default() };
        Ok(Self {
            conv: Conv2d::new(w, Some(bias), cfg),
            kernel: k,
            stride,
            depthwise: groups > 1 && groups == out && groups == inp,
        })
    }

    /// The depthwise convolution of the padded `x` [B, C, H + pad, W + pad]: the direct CPU
    /// kernel ([`DepthwiseConv`]) where it applies, else [`Self::depthwise_composite`].
    fn depthwise(&self, x: &Tensor) -> Result<Tensor> {
        let (w, bias) =
            (self.conv.weight(), self.conv.bias().expect("folded BatchNorm gives a bias"));
        if crate::nn::ops::fused_cpu(&[x, w, bias]) {
            x.contiguous()?.apply_op3_no_bwd(
                &w.contiguous()?,
                bias,
                &DepthwiseConv { kernel: self.kernel, stride: self.stride },
            )
        } else {
            self.depthwise_composite(x)
        }
    }

    /// The depthwise convolution as k x k broadcast multiply-adds: the stride-1 result,
    /// subsampled for stride 2 (its odd side padded by one so it splits into pairs).
    fn depthwise_composite(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, hp, wp) = x.dims4()?;
        let k = self.kernel;
        let (h1, w1) = (hp + 1 - k, wp + 1 - k);
        let w = self.conv.weight();
        let mut out = self
            .conv
            .bias()
            .expect("folded BatchNorm gives a bias")
            .reshape((1, c, 1, 1))?
            .broadcast_as((b, c, h1, w1))?
            .contiguous()?;
        for i in 0..k {
            for j in 0..k {
                let tap = w.narrow(2, i, 1)?.narrow(3, j, 1)?.reshape((1, c, 1, 1))?;
                out = (out + x.narrow(2, i, h1)?.narrow(3, j, w1)?.broadcast_mul(&tap)?)?;
            }
        }
        match self.stride {
            1 => Ok(out),
            2 => {
                let out = out.pad_with_zeros(2, 0, h1 % 2)?.pad_with_zeros(3, 0, w1 % 2)?;
                let (ho, wo) = (h1.div_ceil(2), w1.div_ceil(2));
                out.reshape((b, c, ho, 2, wo, 2))?
                    .narrow(3, 0, 1)?
                    .narrow(5, 0, 1)?
                    .reshape((b, c, ho, wo))
            }
            s => candle_core::bail!("depthwise stride {s}: only 1 and 2 occur in EfficientNet"),
        }
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let pad = |size: usize| {
            let out = size.div_ceil(self.stride);
            ((out - 1) * self.stride + self.kernel).saturating_sub(size)
        };
        let (_, _, h, w) = x.dims4()?;
        let (ph, pw) = (pad(h), pad(w));
        let x = x.pad_with_zeros(2, ph / 2, ph - ph / 2)?.pad_with_zeros(3, pw / 2, pw - pw / 2)?;
        if self.depthwise {
            self.depthwise(&x)
        } else if self.kernel == 1 && self.stride == 1 {
            // A pointwise convolution is one matmul over the channels ([O, C] x [B, C, HW]):
            // with it a 10-episode feature fill took 24.1 s instead of 29.1 through candle's
            // CPU convolution.
            let (b, c, h, w) = x.dims4()?;
            let weight = self.conv.weight().reshape((self.conv.weight().dim(0)?, c))?;
            let bias =
                self.conv.bias().expect("folded BatchNorm gives a bias").reshape((1, (), 1))?;
            weight.broadcast_matmul(&x.reshape((b, c, h * w))?)?.broadcast_add(&bias)?.reshape((
                b,
                (),
                h,
                w,
            ))
        } else {
            self.conv.forward(&x)
        }
    }
}

/// Depthwise convolution on the CPU, forward only (the encoder is frozen): `x` [B, C, Hp, Wp]
/// (padded already), weight [C, 1, k, k], bias [C] -> [B, C, (Hp - k) / s + 1, (Wp - k) / s + 1].
/// One pass per tap over each output plane, adding in the composite form's order, so the two
/// agree to the bit; the composite's k x k full-size temporaries (and, at stride 2, the 3 of 4
/// outputs it computes and drops) made it most of the feature cache's fill time.
struct DepthwiseConv {
    kernel: usize,
    stride: usize,
}

impl CustomOp3 for DepthwiseConv {
    fn name(&self) -> &'static str {
        "depthwise-conv"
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
        let op = self.name();
        let (x, w, bias) = (
            crate::nn::ops::f32_data(xs, xl, op)?,
            crate::nn::ops::f32_data(ws, wl, op)?,
            crate::nn::ops::f32_data(bs, bl, op)?,
        );
        let (b, c, hp, wp) = xl.shape().dims4()?;
        let (k, s) = (self.kernel, self.stride);
        if hp < k || wp < k || w.len() != c * k * k || bias.len() != c {
            candle_core::bail!(
                "{op}: input {:?}, weight {:?}, bias {:?} for kernel {k}",
                xl.shape(),
                wl.shape(),
                bl.shape()
            );
        }
        let (ho, wo) = ((hp - k) / s + 1, (wp - k) / s + 1);
        let mut out = vec![0f32; b * c * ho * wo];
        for (plane, dst) in out.chunks_exact_mut(ho * wo).enumerate() {
            let (src, ch) = (&x[plane * hp * wp..(plane + 1) * hp * wp], plane % c);
            dst.fill(bias[ch]);
            for (tap, &t) in w[ch * k * k..(ch + 1) * k * k].iter().enumerate() {
                let (i, j) = (tap / k, tap % k);
                for (oy, row) in dst.chunks_exact_mut(wo).enumerate() {
                    let line = &src[(oy * s + i) * wp + j..];
                    if s == 1 {
                        row.iter_mut().zip(&line[..wo]).for_each(|(o, &v)| *o += v * t);
                    } else {
                        row.iter_mut().zip(line.iter().step_by(s)).for_each(|(o, &v)| *o += v * t);
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, c, ho, wo))))
    }
}

fn relu6(x: &Tensor) -> Result<Tensor> {
    x.clamp(0f32, 6f32)
}

/// Inverted residual: 1x1 expansion (absent at expansion 1), depthwise kxk, 1x1 projection,
/// and the skip when the shape is kept.
struct MbConv {
    expand: Option<SameConv>,
    depthwise: SameConv,
    project: SameConv,
    residual: bool,
}

impl MbConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        if let Some(e) = &self.expand {
            h = relu6(&e.forward(&h)?)?;
        }
        h = relu6(&self.depthwise.forward(&h)?)?;
        h = self.project.forward(&h)?;
        if self.residual { h + x } else { Ok(h) }
    }
}

/// The frozen trunk up to its stride-16 tokens.
pub struct EfficientNetLite0 {
    stem: SameConv,
    blocks: Vec<MbConv>,
    mean: Tensor,
    std: Tensor,
}

impl EfficientNetLite0 {
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let stem = SameConv::load(&vb, "_conv_stem", "_bn0", (32, 3, 3), 2, 1)?;
        let (mut blocks, mut cin) = (Vec::new(), 32);
        for &(repeats, k, stride, expansion, cout) in &STAGES {
            for r in 0..repeats {
                let p = format!("_blocks.{}", blocks.len());
                let hidden = cin * expansion;
                let expand = (expansion != 1)
                    .then(|| {
                        SameConv::load(
                            &vb,
                            &format!("{p}._expand_conv"),
                            &format!("{p}._bn0"),
                            (hidden, cin, 1),
                            1,
                            1,
                        )
                    })
                    .transpose()?;
                let s = if r == 0 { stride } else { 1 };
                let depthwise = SameConv::load(
                    &vb,
                    &format!("{p}._depthwise_conv"),
                    &format!("{p}._bn1"),
                    (hidden, hidden, k),
                    s,
                    hidden,
                )?;
                let project = SameConv::load(
                    &vb,
                    &format!("{p}._project_conv"),
                    &format!("{p}._bn2"),
                    (cout, hidden, 1),
                    1,
                    1,
                )?;
                blocks.push(MbConv { expand, depthwise, project, residual: s == 1 && cin == cout });
                cin = cout;
            }
        }
        let dev = vb.device();
        let stat = |v: [f32; 3]| Tensor::new(&v, dev)?.reshape((1, 3, 1, 1));
        Ok(Self { stem, blocks, mean: stat(MEAN)?, std: stat(STD)? })
    }

    /// Loads the converted safetensors file `just setup` writes.
    pub fn load(path: &Path, dev: &Device) -> Result<Self> {
        // SAFETY: the file is not modified while mapped (it is read once, here).
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[path], DType::F32, dev)? };
        Self::new(vb)
    }

    /// The feature map [B, 112, H/16, W/16] of RGB [B, 3, H, W] in [0, 1].
    pub fn feature_map(&self, pixels: &Tensor) -> Result<Tensor> {
        let x = pixels.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        let mut x = relu6(&self.stem.forward(&x)?)?;
        for b in &self.blocks {
            x = b.forward(&x)?;
        }
        Ok(x)
    }

    /// Tokens [B, (H/16)(W/16), 112], row-major over the map.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        self.feature_map(pixels)?.flatten_from(2)?.transpose(1, 2)?.contiguous()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The direct kernel against the composite form, at both strides and odd and even sizes,
    /// exactly: both add the same products in the same order.
    #[test]
    fn depthwise_kernel_matches_the_composite_form() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(3);
        for (k, stride, (h, w)) in
            [(3, 1, (9, 8)), (3, 2, (9, 9)), (5, 2, (12, 11)), (5, 1, (7, 10))]
        {
            let c = 6;
            let weight = crate::rng::randn(&mut rng, (c, 1, k, k), &dev)?;
            let bias = crate::rng::randn(&mut rng, c, &dev)?;
            let conv = SameConv {
                conv: Conv2d::new(
                    weight,
                    Some(bias),
                    Conv2dConfig { stride, groups: c, ..Default::default() },
                ),
                kernel: k,
                stride,
                depthwise: true,
            };
            let x = crate::rng::randn(&mut rng, (2, c, h, w), &dev)?;
            let (fused, composite) = (conv.depthwise(&x)?, conv.depthwise_composite(&x)?);
            assert_eq!(fused.dims(), composite.dims(), "k {k} stride {stride} {h}x{w}");
            let diff = (fused - composite)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert_eq!(diff, 0.0, "k {k} stride {stride} {h}x{w}");
        }
        Ok(())
    }
}
