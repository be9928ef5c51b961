//! A trainable hierarchical patch stem: one token per p x p pixels built in log2(p) steps, each
//! merging 2 x 2 neighbours (space-to-depth) and mixing them with a Linear, RMSNorm and ReLU.
//! Every step is a 2 x 2 stride-2 convolution written as a reshape and a matmul.
//!
//! Why, next to linear patches: a linear map of raw 16-pixel patches has to learn where in the
//! patch an object sits separately for each pixel offset; the stem's first steps share their
//! weights across every 2-pixel position, which is what a policy trained from scratch on a few
//! thousand windows needs to localize an object. Why not 3 x 3 convolutions (Octo's SmallStem):
//! candle's CPU backward of a strided convolution is a direct loop, and such a stem made a quick
//! training step at least 40% slower (measured in results/quick/third-run/README.md); this one is matmuls.
//!
//! Optional keypoints (spatial softmax, as robomimic's and Diffusion Policy's image encoders): K
//! maps of logits over the 4-pixel cells, each read out as its expected (x, y). A p-pixel token
//! says which patch an object is in; the expected coordinate over a finer map says where, to a
//! fraction of a cell, and as numbers a linear layer can turn into a reach target. Why 4-pixel
//! cells: at 64 px that is a 16 x 16 map whose features have seen a 4 x 4 neighbourhood, enough
//! to tell an object's colour from the table's.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::spatial_softmax::expected_coordinates;
use crate::nn::{Linear, RmsNorm, linear};

/// The cell size, in pixels, of the feature map the keypoints read.
const KEYPOINT_CELL: usize = 4;

#[derive(Debug, Clone)]
pub struct PatchStem {
    steps: Vec<(Linear, RmsNorm)>,
    keypoints: Option<Keypoints>,
    out_channels: usize,
}

/// `count` maps of logits from the features after merge step `step`.
#[derive(Debug, Clone)]
struct Keypoints {
    logits: Linear,
    count: usize,
    step: usize,
}

/// What the stem makes of a batch of images.
#[derive(Debug, Clone)]
pub struct StemOutput {
    /// [N, (H / p) (W / p), C], patches in row-major order.
    pub tokens: Tensor,
    /// [N, 2 K]: (x, y) in [-1, 1] of each keypoint, when the stem has keypoints.
    pub keypoints: Option<Tensor>,
}

impl PatchStem {
    /// log2(`patch_size`) merge steps to `width`, 2 `width`, 4 `width`, ... channels, and
    /// `keypoints` spatial-softmax keypoints (none when 0).
    pub fn new(
        patch_size: usize,
        width: usize,
        keypoints: usize,
        eps: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        if patch_size < 2 || !patch_size.is_power_of_two() || width == 0 {
            candle_core::bail!(
                "patch stem: patch_size must be a power of two >= 2 and width >= 1, got {patch_size} and {width}"
            );
        }
        let (mut cin, mut steps) = (3, Vec::new());
        let num_steps = patch_size.trailing_zeros() as usize;
        for i in 0..num_steps {
            let cout = width << i;
            let vb = vb.pp(format!("merge.{i}"));
            steps.push((
                linear(4 * cin, cout, vb.pp("linear"))?,
                RmsNorm::new(cout, eps, vb.pp("norm"))?,
            ));
            cin = cout;
        }
        let keypoints = match keypoints {
            0 => None,
            count => {
                // The 4-pixel map, or the last one when the patches are smaller.
                let step = (KEYPOINT_CELL.trailing_zeros() as usize).min(num_steps) - 1;
                Some(Keypoints {
                    logits: linear(width << step, count, vb.pp("keypoints"))?,
                    count,
                    step,
                })
            }
        };
        Ok(Self { steps, keypoints, out_channels: cin })
    }

    /// Channels of each output token.
    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// Width of [`StemOutput::keypoints`]: 2 K.
    pub fn keypoint_features(&self) -> usize {
        self.keypoints.as_ref().map_or(0, |kp| 2 * kp.count)
    }

    /// [N, 3, H, W] -> tokens [N, (H / p) (W / p), C] and keypoints [N, 2 K].
    pub fn forward(&self, x: &Tensor) -> Result<StemOutput> {
        let mut x = x.permute((0, 2, 3, 1))?;
        let mut keypoints = None;
        for (i, (lin, norm)) in self.steps.iter().enumerate() {
            let (n, h, w, c) = x.dims4()?;
            if h % 2 != 0 || w % 2 != 0 {
                candle_core::bail!("patch stem: a {h}x{w} feature map does not halve");
            }
            let merged = x
                .reshape((n, h / 2, 2, w / 2, 2, c))?
                .permute((0, 1, 3, 2, 4, 5))?
                .reshape((n, h / 2, w / 2, 4 * c))?;
            x = norm.forward(&lin.forward(&merged)?)?.relu()?;
            if let Some(kp) = self.keypoints.as_ref().filter(|kp| kp.step == i) {
                let (h, w) = (h / 2, w / 2);
                let logits =
                    kp.logits.forward(&x)?.reshape((n, h * w, kp.count))?.transpose(1, 2)?;
                keypoints = Some(expected_coordinates(&logits, h, w)?);
            }
        }
        let (n, h, w, c) = x.dims4()?;
        Ok(StemOutput { tokens: x.reshape((n, h * w, c))?, keypoints })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn stem(patch_size: usize, width: usize, vm: &VarMap) -> Result<PatchStem> {
        stem_with_keypoints(patch_size, width, 0, vm)
    }

    fn stem_with_keypoints(
        patch_size: usize,
        width: usize,
        keypoints: usize,
        vm: &VarMap,
    ) -> Result<PatchStem> {
        PatchStem::new(
            patch_size,
            width,
            keypoints,
            1e-6,
            VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu),
        )
    }

    /// Parameters of merge steps (in, out) over 2x2 neighbourhoods: weights, biases, norm weights.
    fn merge_params(widths: &[(usize, usize)]) -> usize {
        widths.iter().map(|(i, o)| 4 * i * o + 2 * o).sum()
    }

    /// 16-pixel patches from width 8: 4 steps 3 -> 8 -> 16 -> 32 -> 64.
    const STEPS_16_FROM_8: [(usize, usize); 4] = [(3, 8), (8, 16), (16, 32), (32, 64)];

    #[test]
    fn one_token_per_patch_with_the_last_steps_channels() -> Result<()> {
        let vm = VarMap::new();
        let s = stem(16, 8, &vm)?;
        assert_eq!(s.out_channels(), 64);
        let y = s.forward(&Tensor::rand(0f32, 1.0, (2, 3, 64, 32), &Device::Cpu)?)?.tokens;
        assert_eq!(y.dims(), &[2, 8, 64]);
        let params: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
        assert_eq!(params, merge_params(&STEPS_16_FROM_8));
        Ok(())
    }

    #[test]
    fn each_token_sees_only_its_own_patch() -> Result<()> {
        // Changing one pixel changes exactly the token of the 4x4 patch that holds it.
        let vm = VarMap::new();
        let s = stem(4, 4, &vm)?;
        let dev = Device::Cpu;
        let x = Tensor::rand(0f32, 1.0, (1, 3, 8, 12), &dev)?;
        let mut bumped = x.flatten_all()?.to_vec1::<f32>()?;
        // Channel 1, row 5, column 6: patch row 1, column 1 of 2 x 3, token 4.
        bumped[96 + 5 * 12 + 6] += 1.0;
        let bumped = Tensor::from_vec(bumped, x.shape(), &dev)?;
        let diff = (s.forward(&x)?.tokens - s.forward(&bumped)?.tokens)?
            .abs()?
            .sum(2)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        for (k, d) in diff.iter().enumerate() {
            assert_eq!(*d > 0.0, k == 4, "token {k} changed by {d}");
        }
        Ok(())
    }

    #[test]
    fn keypoints_are_coordinates_read_from_the_4_pixel_map() -> Result<()> {
        let vm = VarMap::new();
        let s = stem_with_keypoints(16, 8, 5, &vm)?;
        assert_eq!(s.keypoint_features(), 10);
        let out = s.forward(&Tensor::rand(0f32, 1.0, (2, 3, 64, 32), &Device::Cpu)?)?;
        assert_eq!(out.tokens.dims(), &[2, 8, 64]);
        let kp = out.keypoints.expect("keypoints");
        assert_eq!(kp.dims(), &[2, 10]);
        assert!(kp.abs()?.max_all()?.to_scalar::<f32>()? <= 1.0);
        // The keypoint logits read the second step's 16 channels (8 -> 16 over 4-pixel cells).
        let kp_params = vm.all_vars().iter().map(|v| v.elem_count()).sum::<usize>()
            - merge_params(&STEPS_16_FROM_8);
        assert_eq!(kp_params, 16 * 5 + 5);
        // Without keypoints the stem has none to give.
        assert!(
            stem(16, 8, &VarMap::new())?
                .forward(&Tensor::zeros((1, 3, 16, 16), DType::F32, &Device::Cpu)?)?
                .keypoints
                .is_none()
        );
        Ok(())
    }

    #[test]
    fn refuses_a_patch_size_that_is_not_a_power_of_two() {
        let err = stem(12, 8, &VarMap::new()).unwrap_err();
        assert!(err.to_string().contains("power of two"), "{err}");
    }
}
