//! ResNet-18 (He et al. 2016) with GroupNorm in place of BatchNorm, as DiT-Policy and Diffusion
//! Policy train it. Variable names follow torchvision's layout (`conv1`, `bn1`, `layer1.0.conv1`,
//! `layer2.0.downsample.0`, ...), so an ImageNet checkpoint converted to safetensors loads by name
//! (its BatchNorm running statistics and `fc` are not part of this model).

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, GroupNorm, VarBuilder, conv2d_no_bias, group_norm};
use serde::{Deserialize, Serialize};

use super::pool::max_pool2d;

/// How many GroupNorm groups a layer of C channels gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum GroupNormSpec {
    /// A fixed number of groups, capped at C (DiT-Policy: 16).
    Groups { groups: usize },
    /// C / channels groups (Diffusion Policy: 16 channels per group).
    ChannelsPerGroup { channels: usize },
}

impl GroupNormSpec {
    fn groups(&self, c: usize) -> Result<usize> {
        let g = match *self {
            GroupNormSpec::Groups { groups } => groups.min(c),
            GroupNormSpec::ChannelsPerGroup { channels } => (c / channels.max(1)).max(1),
        };
        if g == 0 || !c.is_multiple_of(g) {
            candle_core::bail!("GroupNorm: {g} groups do not divide {c} channels");
        }
        Ok(g)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResNetConfig {
    /// Width of the stem and of layer1; layers 2-4 double it each (64: ResNet-18).
    pub base_width: usize,
    pub norm: GroupNormSpec,
}

impl ResNetConfig {
    pub fn resnet18(norm: GroupNormSpec) -> Self {
        Self {
            base_width: 64,
            norm,
        }
    }

    /// Channels of the final feature map (512 for ResNet-18).
    pub fn out_channels(&self) -> usize {
        8 * self.base_width
    }
}

fn norm(spec: GroupNormSpec, c: usize, vb: VarBuilder) -> Result<GroupNorm> {
    group_norm(spec.groups(c)?, c, 1e-5, vb)
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Conv2d> {
    let cfg = Conv2dConfig {
        padding: k / 2,
        stride,
        ..Default::default()
    };
    conv2d_no_bias(cin, cout, k, cfg, vb)
}

#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: GroupNorm,
    conv2: Conv2d,
    bn2: GroupNorm,
    downsample: Option<(Conv2d, GroupNorm)>,
}

impl BasicBlock {
    fn new(
        cin: usize,
        cout: usize,
        stride: usize,
        spec: GroupNormSpec,
        vb: VarBuilder,
    ) -> Result<Self> {
        let downsample = if stride != 1 || cin != cout {
            Some((
                conv(cin, cout, 1, stride, vb.pp("downsample.0"))?,
                norm(spec, cout, vb.pp("downsample.1"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: conv(cin, cout, 3, stride, vb.pp("conv1"))?,
            bn1: norm(spec, cout, vb.pp("bn1"))?,
            conv2: conv(cout, cout, 3, 1, vb.pp("conv2"))?,
            bn2: norm(spec, cout, vb.pp("bn2"))?,
            downsample,
        })
    }
}

impl Module for BasicBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.bn1.forward(&self.conv1.forward(x)?)?.relu()?;
        let y = self.bn2.forward(&self.conv2.forward(&y)?)?;
        let skip = match &self.downsample {
            Some((c, n)) => n.forward(&c.forward(x)?)?,
            None => x.clone(),
        };
        (y + skip)?.relu()
    }
}

/// The ResNet-18 trunk up to layer4 (no average pool, no `fc`): [N, 3, H, W] ->
/// [N, 8 w, H/32, W/32] (ceil per stride-2 stage).
#[derive(Debug, Clone)]
pub struct ResNet {
    conv1: Conv2d,
    bn1: GroupNorm,
    layers: Vec<BasicBlock>,
}

impl ResNet {
    pub fn new(cfg: &ResNetConfig, vb: VarBuilder) -> Result<Self> {
        let w = cfg.base_width;
        let mut layers = Vec::with_capacity(8);
        let mut cin = w;
        for (i, cout) in [w, 2 * w, 4 * w, 8 * w].into_iter().enumerate() {
            for j in 0..2 {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                let vb = vb.pp(format!("layer{}.{j}", i + 1));
                layers.push(BasicBlock::new(cin, cout, stride, cfg.norm, vb)?);
                cin = cout;
            }
        }
        Ok(Self {
            conv1: conv(3, w, 7, 2, vb.pp("conv1"))?,
            bn1: norm(cfg.norm, w, vb.pp("bn1"))?,
            layers,
        })
    }
}

impl Module for ResNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = self.bn1.forward(&self.conv1.forward(x)?)?.relu()?;
        x = max_pool2d(&x, 3, 2, 1)?;
        for l in &self.layers {
            x = l.forward(&x)?;
        }
        Ok(x)
    }
}

/// ImageNet mean/std normalisation of [N, 3, H, W] pixels in [0, 1] (torchvision's transform).
pub fn imagenet_normalize(x: &Tensor) -> Result<Tensor> {
    let dev = x.device();
    let mean = Tensor::new(&[0.485f32, 0.456, 0.406], dev)?.reshape((1, 3, 1, 1))?;
    let std = Tensor::new(&[0.229f32, 0.224, 0.225], dev)?.reshape((1, 3, 1, 1))?;
    x.broadcast_sub(&mean)?.broadcast_div(&std)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn resnet18_has_torchvision_names_and_sizes() -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = crate::nn::seeded_var_builder(&vm, 0, DType::F32, &dev);
        let cfg = ResNetConfig::resnet18(GroupNormSpec::Groups { groups: 16 });
        let net = ResNet::new(&cfg, vb)?;
        let vars = vm.data().lock().unwrap();
        let n: usize = vars.values().map(|v| v.elem_count()).sum();
        // torchvision resnet18: 11,689,512 parameters, minus fc (512 * 1000 + 1000).
        assert_eq!(n, 11_689_512 - 513_000);
        for (name, shape) in [
            ("conv1.weight", vec![64, 3, 7, 7]),
            ("bn1.weight", vec![64]),
            ("layer1.1.conv2.weight", vec![64, 64, 3, 3]),
            ("layer2.0.downsample.0.weight", vec![128, 64, 1, 1]),
            ("layer2.0.downsample.1.bias", vec![128]),
            ("layer4.1.bn2.weight", vec![512]),
        ] {
            assert_eq!(vars[name].dims(), shape.as_slice(), "{name}");
        }
        assert!(!vars.contains_key("layer1.0.downsample.0.weight"));
        drop(vars);
        // 64x64 -> 2x2 (stride 32).
        let y = net.forward(&Tensor::zeros((1, 3, 64, 64), DType::F32, &dev)?)?;
        assert_eq!(y.dims(), &[1, 512, 2, 2]);
        Ok(())
    }

    #[test]
    fn group_counts() -> Result<()> {
        assert_eq!(GroupNormSpec::Groups { groups: 16 }.groups(64)?, 16);
        assert_eq!(GroupNormSpec::Groups { groups: 16 }.groups(8)?, 8);
        assert_eq!(
            GroupNormSpec::ChannelsPerGroup { channels: 16 }.groups(512)?,
            32
        );
        assert_eq!(
            GroupNormSpec::ChannelsPerGroup { channels: 16 }.groups(8)?,
            1
        );
        assert!(GroupNormSpec::Groups { groups: 3 }.groups(8).is_err());
        Ok(())
    }
}
