//! Bicubic resampling exactly as PyTorch's `interpolate(mode="bicubic", align_corners=False)`
//! (A = -0.75, border indices clamped, no antialiasing), used to resize position-embedding grids.

use candle_core::{Device, Result, Tensor};

const A: f64 = -0.75;

fn cubic_weights(t: f64) -> [f64; 4] {
    let w0 = ((A * (t + 1.0) - 5.0 * A) * (t + 1.0) + 8.0 * A) * (t + 1.0) - 4.0 * A;
    let w1 = ((A + 2.0) * t - (A + 3.0)) * t * t + 1.0;
    let s = 1.0 - t;
    let w2 = ((A + 2.0) * s - (A + 3.0)) * s * s + 1.0;
    [w0, w1, w2, 1.0 - w0 - w1 - w2]
}

/// The [out, inp] matrix of 1-D bicubic resampling. `scale` is torch's source/destination ratio:
/// inp / out when a size is requested, 1 / scale_factor when a scale factor is.
pub fn bicubic_matrix(inp: usize, out: usize, scale: f64, dev: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; out * inp];
    for o in 0..out {
        let src = scale * (o as f64 + 0.5) - 0.5;
        let base = src.floor();
        for (k, w) in cubic_weights(src - base).into_iter().enumerate() {
            let i = (base as i64 - 1 + k as i64).clamp(0, inp as i64 - 1) as usize;
            m[o * inp + i] += w as f32;
        }
    }
    Tensor::from_vec(m, (out, inp), dev)
}

/// Resizes `grid` [C, H, W] to [C, out_h, out_w] with the given source/destination ratios.
pub fn bicubic_resize(
    grid: &Tensor,
    out_h: usize,
    out_w: usize,
    scale_h: f64,
    scale_w: f64,
) -> Result<Tensor> {
    let (c, h, w) = grid.dims3()?;
    let dev = grid.device();
    let my = bicubic_matrix(h, out_h, scale_h, dev)?
        .unsqueeze(0)?
        .broadcast_as((c, out_h, h))?
        .contiguous()?;
    let mx = bicubic_matrix(w, out_w, scale_w, dev)?
        .t()?
        .unsqueeze(0)?
        .broadcast_as((c, w, out_w))?
        .contiguous()?;
    my.matmul(&grid.contiguous()?)?.matmul(&mx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_and_reference_properties() -> Result<()> {
        let dev = Device::Cpu;
        // t = 0 reproduces the sample; the kernel is a partition of unity.
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
        let w = cubic_weights(0.5);
        assert!((w[0] + 0.09375).abs() < 1e-12 && (w[1] - 0.59375).abs() < 1e-12, "{w:?}");
        // Same size: identity.
        let grid = Tensor::arange(0f32, 2.0 * 5.0 * 5.0, &dev)?.reshape((2, 5, 5))?.sin()?;
        let same = bicubic_resize(&grid, 5, 5, 1.0, 1.0)?;
        assert!((same - &grid)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-6);
        // Upsampling 0..8 by 2: output 4 samples source 1.75, weights at t = 0.75 computed by
        // hand: (-0.03515625, 0.26171875, 0.87890625, -0.10546875) on inputs 0..3. (A = -0.75 does
        // not reproduce linear ramps exactly, so the value is not 1.75.)
        let ramp = Tensor::arange(0f32, 8.0, &dev)?
            .reshape((1, 1, 8))?
            .broadcast_as((1, 3, 8))?
            .contiguous()?;
        let up = bicubic_resize(&ramp, 3, 16, 1.0, 0.5)?.to_vec3::<f32>()?;
        assert!((up[0][1][4] - 1.703125).abs() < 1e-6, "{}", up[0][1][4]);
        // Output 0 (source -0.25) clamps indices -2..1 to 0: weights of t = 0.75 on [0, 0, 0, 1].
        assert!((up[0][1][0] - 0.87890625 * 0.0 - (-0.10546875)).abs() < 1e-6, "{}", up[0][1][0]);
        // Border clamping: downsampling a constant keeps it constant.
        let c = Tensor::full(2.5f32, (1, 37, 37), &dev)?;
        let down = bicubic_resize(&c, 16, 16, 37.0 / 16.0, 37.0 / 16.0)?;
        assert!((down - 2.5)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-5);
        Ok(())
    }
}
