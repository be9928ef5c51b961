//! Sinusoidal embeddings (Vaswani et al. 2017) for positions and diffusion timesteps, and the
//! DiT timestep embedder.

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::{Linear, linear};

const MAX_PERIOD: f64 = 10_000.0;

/// `positions`: [N] (any float or integer dtype) -> [N, dim] = [cos(p f_i) | sin(p f_i)] with
/// f_i = MAX_PERIOD^(-i / (dim/2)); an odd `dim` gets a zero last column.
pub fn sinusoidal(positions: &Tensor, dim: usize) -> Result<Tensor> {
    let dev = positions.device();
    let half = dim / 2;
    let freqs: Vec<f32> =
        (0..half).map(|i| (-(MAX_PERIOD.ln()) * i as f64 / half as f64).exp() as f32).collect();
    let freqs = Tensor::from_vec(freqs, (1, half), dev)?;
    let args = positions.to_dtype(DType::F32)?.unsqueeze(1)?.broadcast_mul(&freqs)?;
    let mut parts = vec![args.cos()?, args.sin()?];
    if dim % 2 == 1 {
        parts.push(Tensor::zeros((positions.dim(0)?, 1), DType::F32, dev)?);
    }
    Tensor::cat(&parts, D::Minus1)
}

/// Sinusoidal embeddings of 0..n as [n, dim].
pub fn sinusoidal_range(n: usize, dim: usize, dev: &Device) -> Result<Tensor> {
    sinusoidal(&Tensor::arange(0u32, n as u32, dev)?, dim)
}

/// 2-D sinusoidal embeddings of the cells of a `rows` x `cols` grid in row-major order, as
/// [rows * cols, dim]: the first half of the channels embed the row, the rest the column (MAE's
/// 2-D sin-cos position embedding), so a cell's column is a linear read-out of its embedding.
pub fn sinusoidal_grid(rows: usize, cols: usize, dim: usize, dev: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let r = sinusoidal_range(rows, half, dev)?.unsqueeze(1)?.broadcast_as((rows, cols, half))?;
    let c = sinusoidal_range(cols, dim - half, dev)?.unsqueeze(0)?.broadcast_as((
        rows,
        cols,
        dim - half,
    ))?;
    Tensor::cat(&[r, c], D::Minus1)?.reshape((rows * cols, dim))
}

/// Diffusion timestep -> sinusoidal features -> Linear -> SiLU -> Linear.
#[derive(Debug, Clone)]
pub struct TimestepEmbedder {
    fc1: Linear,
    fc2: Linear,
    freq_dim: usize,
}

impl TimestepEmbedder {
    pub fn new(freq_dim: usize, dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: linear(freq_dim, dim, vb.pp("fc1"))?,
            fc2: linear(dim, dim, vb.pp("fc2"))?,
            freq_dim,
        })
    }
}

impl Module for TimestepEmbedder {
    /// `t`: [B] timesteps -> [B, dim].
    fn forward(&self, t: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(&sinusoidal(t, self.freq_dim)?)?.silu()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_cells_embed_their_row_then_their_column() -> Result<()> {
        let dev = Device::Cpu;
        let grid = sinusoidal_grid(2, 3, 8, &dev)?.to_vec2::<f32>()?;
        let (rows, cols) = (
            sinusoidal_range(2, 4, &dev)?.to_vec2::<f32>()?,
            sinusoidal_range(3, 4, &dev)?.to_vec2::<f32>()?,
        );
        for (cell, e) in grid.iter().enumerate() {
            let (r, c) = (cell / 3, cell % 3);
            assert_eq!(e[..4], rows[r][..], "cell {cell}: row part");
            assert_eq!(e[4..], cols[c][..], "cell {cell}: column part");
        }
        Ok(())
    }

    #[test]
    fn sinusoidal_values() -> Result<()> {
        let e = sinusoidal(&Tensor::new(&[0f32, 2.0], &Device::Cpu)?, 5)?.to_vec2::<f32>()?;
        // Position 0: cos = 1, sin = 0; frequencies 1 and 10000^(-1/2).
        assert_eq!(e[0], vec![1.0, 1.0, 0.0, 0.0, 0.0]);
        let want = [2f32.cos(), 0.02f32.cos(), 2f32.sin(), 0.02f32.sin(), 0.0];
        for (a, b) in e[1].iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        Ok(())
    }
}
