//! ResNet-18 and ResNet-50 (He et al. 2016) with GroupNorm in place of BatchNorm, as DiT-Policy
//! and Diffusion Policy train them. Variable names follow torchvision's layout (`conv1`, `bn1`, `layer1.0.conv1`,
//! `layer2.0.downsample.0`, ...), so an ImageNet checkpoint converted to safetensors loads by name
//! (its BatchNorm running statistics and `fc` are not part of this model).

use std::path::Path;

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, GroupNorm, VarBuilder, VarMap, conv2d_no_bias, group_norm};
use serde::{Deserialize, Serialize};

use super::pool::max_pool2d;
use crate::error::Error;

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

/// Which ResNet: its block type and blocks per stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResNetDepth {
    /// Basic blocks (two 3x3 convolutions), [2, 2, 2, 2].
    #[default]
    R18,
    /// Bottleneck blocks (1x1, 3x3, 1x1 with 4x expansion; stride on the 3x3 as torchvision),
    /// [3, 4, 6, 3].
    R50,
}

impl ResNetDepth {
    fn blocks(self) -> [usize; 4] {
        match self {
            ResNetDepth::R18 => [2, 2, 2, 2],
            ResNetDepth::R50 => [3, 4, 6, 3],
        }
    }
    fn expansion(self) -> usize {
        match self {
            ResNetDepth::R18 => 1,
            ResNetDepth::R50 => 4,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResNetConfig {
    /// Absent in older configs: ResNet-18.
    #[serde(default)]
    pub depth: ResNetDepth,
    /// Width of the stem and of layer1; layers 2-4 double it each (64 in both ResNets).
    pub base_width: usize,
    pub norm: GroupNormSpec,
}

impl ResNetConfig {
    pub fn resnet18(norm: GroupNormSpec) -> Self {
        Self { depth: ResNetDepth::R18, base_width: 64, norm }
    }

    pub fn resnet50(norm: GroupNormSpec) -> Self {
        Self { depth: ResNetDepth::R50, base_width: 64, norm }
    }

    /// Channels of the final feature map (512 for ResNet-18, 2048 for ResNet-50).
    pub fn out_channels(&self) -> usize {
        8 * self.base_width * self.depth.expansion()
    }
}

fn norm(spec: GroupNormSpec, c: usize, vb: VarBuilder) -> Result<GroupNorm> {
    group_norm(spec.groups(c)?, c, 1e-5, vb)
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Conv2d> {
    let cfg = Conv2dConfig { padding: k / 2, stride, ..Default::default() };
    conv2d_no_bias(cin, cout, k, cfg, vb)
}

/// A residual block's skip path: the identity, or torchvision's `downsample` (1x1 convolution
/// and norm) where the stride or the width changes.
#[derive(Debug, Clone)]
struct Shortcut(Option<(Conv2d, GroupNorm)>);

impl Shortcut {
    fn new(
        cin: usize,
        cout: usize,
        stride: usize,
        spec: GroupNormSpec,
        vb: &VarBuilder,
    ) -> Result<Self> {
        if stride == 1 && cin == cout {
            return Ok(Self(None));
        }
        Ok(Self(Some((
            conv(cin, cout, 1, stride, vb.pp("downsample.0"))?,
            norm(spec, cout, vb.pp("downsample.1"))?,
        ))))
    }
}

impl Module for Shortcut {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.0 {
            Some((c, n)) => n.forward(&c.forward(x)?),
            None => Ok(x.clone()),
        }
    }
}

#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: GroupNorm,
    conv2: Conv2d,
    bn2: GroupNorm,
    shortcut: Shortcut,
}

impl BasicBlock {
    fn new(
        cin: usize,
        cout: usize,
        stride: usize,
        spec: GroupNormSpec,
        vb: VarBuilder,
    ) -> Result<Self> {
        let shortcut = Shortcut::new(cin, cout, stride, spec, &vb)?;
        Ok(Self {
            conv1: conv(cin, cout, 3, stride, vb.pp("conv1"))?,
            bn1: norm(spec, cout, vb.pp("bn1"))?,
            conv2: conv(cout, cout, 3, 1, vb.pp("conv2"))?,
            bn2: norm(spec, cout, vb.pp("bn2"))?,
            shortcut,
        })
    }
}

impl Module for BasicBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.bn1.forward(&self.conv1.forward(x)?)?.relu()?;
        let y = self.bn2.forward(&self.conv2.forward(&y)?)?;
        (y + self.shortcut.forward(x)?)?.relu()
    }
}

#[derive(Debug, Clone)]
struct Bottleneck {
    convs: [(Conv2d, GroupNorm); 3],
    shortcut: Shortcut,
}

impl Bottleneck {
    /// `width` is the 3x3 convolution's; the block outputs 4 `width` channels.
    fn new(
        cin: usize,
        width: usize,
        stride: usize,
        spec: GroupNormSpec,
        vb: VarBuilder,
    ) -> Result<Self> {
        let cout = 4 * width;
        let shortcut = Shortcut::new(cin, cout, stride, spec, &vb)?;
        let layer = |i: usize, cin: usize, cout: usize, k: usize, stride: usize| -> Result<_> {
            Ok((
                conv(cin, cout, k, stride, vb.pp(format!("conv{i}")))?,
                norm(spec, cout, vb.pp(format!("bn{i}")))?,
            ))
        };
        Ok(Self {
            convs: [
                layer(1, cin, width, 1, 1)?,
                layer(2, width, width, 3, stride)?,
                layer(3, width, cout, 1, 1)?,
            ],
            shortcut,
        })
    }
}

impl Module for Bottleneck {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        for (i, (c, n)) in self.convs.iter().enumerate() {
            y = n.forward(&c.forward(&y)?)?;
            if i < 2 {
                y = y.relu()?;
            }
        }
        (y + self.shortcut.forward(x)?)?.relu()
    }
}

#[derive(Debug, Clone)]
enum Block {
    Basic(BasicBlock),
    Bottleneck(Bottleneck),
}

impl Module for Block {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Block::Basic(b) => b.forward(x),
            Block::Bottleneck(b) => b.forward(x),
        }
    }
}

/// The ResNet trunk up to layer4 (no average pool, no `fc`): [N, 3, H, W] ->
/// [N, out_channels, H/32, W/32] (ceil per stride-2 stage).
#[derive(Debug, Clone)]
pub struct ResNet {
    conv1: Conv2d,
    bn1: GroupNorm,
    layers: Vec<Block>,
}

impl ResNet {
    pub fn new(cfg: &ResNetConfig, vb: VarBuilder) -> Result<Self> {
        let (w, depth) = (cfg.base_width, cfg.depth);
        let mut layers = Vec::new();
        let mut cin = w;
        for (i, (width, blocks)) in
            [w, 2 * w, 4 * w, 8 * w].into_iter().zip(depth.blocks()).enumerate()
        {
            for j in 0..blocks {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                let vb = vb.pp(format!("layer{}.{j}", i + 1));
                layers.push(match depth {
                    ResNetDepth::R18 => {
                        Block::Basic(BasicBlock::new(cin, width, stride, cfg.norm, vb)?)
                    }
                    ResNetDepth::R50 => {
                        Block::Bottleneck(Bottleneck::new(cin, width, stride, cfg.norm, vb)?)
                    }
                });
                cin = width * depth.expansion();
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

/// Whether a torchvision ResNet tensor has no counterpart here: the classifier and BatchNorm's
/// running statistics (GroupNorm keeps none).
fn torchvision_only(name: &str) -> bool {
    name.starts_with("fc.")
        || name.ends_with(".running_mean")
        || name.ends_with(".running_var")
        || name.ends_with(".num_batches_tracked")
}

/// Loads a torchvision ResNet checkpoint converted to safetensors (e.g. ImageNet weights) into
/// the trunk whose variables are `<prefix>.<torchvision name>` in `varmap`: convolutions as they
/// are, BatchNorm's affine weight and bias into the GroupNorm in its place (as the baselines'
/// authors initialise theirs). Returns how many tensors were set; a missing, mis-shaped or
/// unknown tensor is an error naming the file and tensor.
pub fn load_torchvision(file: &Path, varmap: &VarMap, prefix: &str) -> crate::error::Result<usize> {
    let err = |message: String| Error::Checkpoint { file: file.to_path_buf(), message };
    let tensors = candle_core::safetensors::load(file, &candle_core::Device::Cpu)
        .map_err(|e| err(format!("not a readable safetensors file: {e}")))?;
    let vars = varmap.data().lock().expect("varmap poisoned");
    let wanted: Vec<(&String, &candle_core::Var)> =
        vars.iter().filter(|(k, _)| k.starts_with(&format!("{prefix}."))).collect();
    if wanted.is_empty() {
        return Err(err(format!("the model has no variables under '{prefix}.'")));
    }
    for (name, var) in &wanted {
        let short = &name[prefix.len() + 1..];
        let t = tensors.get(short).ok_or_else(|| err(format!("tensor {short:?} is missing")))?;
        if t.dims() != var.dims() {
            return Err(err(format!(
                "tensor {short:?} has shape {:?}, the model expects {:?}",
                t.dims(),
                var.dims()
            )));
        }
        var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
    }
    let known = |k: &String| torchvision_only(k) || vars.contains_key(&format!("{prefix}.{k}"));
    if let Some(extra) = tensors.keys().filter(|k| !known(k)).min() {
        return Err(err(format!("tensor {extra:?} is not part of a {}-layer trunk", wanted.len())));
    }
    Ok(wanted.len())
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

    /// Builds `cfg`'s trunk and checks it against torchvision's: parameter count (without `fc`),
    /// some tensors' names and shapes, names that must not exist, and a 64x64 input's output.
    fn matches_torchvision(
        cfg: ResNetConfig,
        params: usize,
        shapes: &[(&str, &[usize])],
        absent: &[&str],
    ) -> Result<()> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let net = ResNet::new(&cfg, crate::nn::seeded_var_builder(&vm, 0, DType::F32, &dev))?;
        let vars = vm.data().lock().unwrap();
        assert_eq!(vars.values().map(|v| v.elem_count()).sum::<usize>(), params);
        for (name, shape) in shapes {
            assert_eq!(vars[*name].dims(), *shape, "{name}");
        }
        for name in absent {
            assert!(!vars.contains_key(*name), "{name}");
        }
        drop(vars);
        // 64x64 -> 2x2 (stride 32; ResNet-50 strides on the 3x3 convolution, as torchvision).
        let y = net.forward(&Tensor::zeros((1, 3, 64, 64), DType::F32, &dev)?)?;
        assert_eq!(y.dims(), &[1, cfg.out_channels(), 2, 2]);
        Ok(())
    }

    #[test]
    fn resnet18_has_torchvision_names_and_sizes() -> Result<()> {
        let cfg = ResNetConfig::resnet18(GroupNormSpec::Groups { groups: 16 });
        assert_eq!(cfg.out_channels(), 512);
        // torchvision resnet18: 11,689,512 parameters, minus fc (512 * 1000 + 1000).
        matches_torchvision(
            cfg,
            11_689_512 - 513_000,
            &[
                ("conv1.weight", &[64, 3, 7, 7]),
                ("bn1.weight", &[64]),
                ("layer1.1.conv2.weight", &[64, 64, 3, 3]),
                ("layer2.0.downsample.0.weight", &[128, 64, 1, 1]),
                ("layer2.0.downsample.1.bias", &[128]),
                ("layer4.1.bn2.weight", &[512]),
            ],
            &["layer1.0.downsample.0.weight"],
        )
    }

    #[test]
    fn resnet50_has_torchvision_names_and_sizes() -> Result<()> {
        let cfg = ResNetConfig::resnet50(GroupNormSpec::Groups { groups: 16 });
        assert_eq!(cfg.out_channels(), 2048);
        // torchvision resnet50: 25,557,032 parameters, minus fc (2048 * 1000 + 1000).
        matches_torchvision(
            cfg,
            25_557_032 - 2_049_000,
            &[
                ("layer1.0.conv1.weight", &[64, 64, 1, 1]),
                ("layer1.0.conv3.weight", &[256, 64, 1, 1]),
                ("layer1.0.downsample.0.weight", &[256, 64, 1, 1]),
                ("layer2.0.conv2.weight", &[128, 128, 3, 3]),
                ("layer3.5.bn3.bias", &[1024]),
                ("layer4.2.conv3.weight", &[2048, 512, 1, 1]),
            ],
            &["layer1.1.downsample.0.weight", "layer3.6.conv1.weight"],
        )
    }

    #[test]
    fn loads_a_torchvision_checkpoint_under_a_prefix()
    -> std::result::Result<(), Box<dyn std::error::Error>> {
        let dev = Device::Cpu;
        let cfg = ResNetConfig {
            base_width: 8,
            ..ResNetConfig::resnet18(GroupNormSpec::Groups { groups: 4 })
        };
        // A "torchvision" file: a trunk's weights under their bare names, plus fc and BN statistics.
        let src = VarMap::new();
        let net = ResNet::new(&cfg, crate::nn::seeded_var_builder(&src, 1, DType::F32, &dev))?;
        let mut file: std::collections::HashMap<String, Tensor> = src
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        file.insert("fc.weight".into(), Tensor::zeros((10, 64), DType::F32, &dev)?);
        file.insert("bn1.running_mean".into(), Tensor::zeros(8, DType::F32, &dev)?);
        file.insert("layer1.0.bn1.num_batches_tracked".into(), Tensor::zeros(1, DType::F32, &dev)?);
        let dir = std::env::temp_dir().join(format!("tenma-resnet-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let path = dir.join("resnet.safetensors");
        candle_core::safetensors::save(&file, &path)?;

        let dst = VarMap::new();
        let loaded = ResNet::new(
            &cfg,
            crate::nn::seeded_var_builder(&dst, 2, DType::F32, &dev).pp("cameras.0.trunk"),
        )?;
        let x = Tensor::ones((1, 3, 32, 32), DType::F32, &dev)?;
        let before =
            (loaded.forward(&x)? - net.forward(&x)?)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(before > 1e-3, "different seeds differ before loading");
        let n = load_torchvision(&path, &dst, "cameras.0.trunk")?;
        assert_eq!(n, src.data().lock().unwrap().len());
        let after =
            (loaded.forward(&x)? - net.forward(&x)?)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert_eq!(after, 0.0);

        // A file of another architecture is refused, naming the tensor.
        file.insert("layer5.0.conv1.weight".into(), Tensor::zeros(1, DType::F32, &dev)?);
        candle_core::safetensors::save(&file, &path)?;
        let msg = load_torchvision(&path, &dst, "cameras.0.trunk").unwrap_err().to_string();
        assert!(
            msg.contains("layer5.0.conv1.weight") && msg.contains("resnet.safetensors"),
            "{msg}"
        );
        file.remove("layer5.0.conv1.weight");
        file.remove("layer2.0.conv1.weight");
        candle_core::safetensors::save(&file, &path)?;
        let msg = load_torchvision(&path, &dst, "cameras.0.trunk").unwrap_err().to_string();
        assert!(msg.contains("layer2.0.conv1.weight") && msg.contains("missing"), "{msg}");
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }

    #[test]
    fn group_counts() -> Result<()> {
        assert_eq!(GroupNormSpec::Groups { groups: 16 }.groups(64)?, 16);
        assert_eq!(GroupNormSpec::Groups { groups: 16 }.groups(8)?, 8);
        assert_eq!(GroupNormSpec::ChannelsPerGroup { channels: 16 }.groups(512)?, 32);
        assert_eq!(GroupNormSpec::ChannelsPerGroup { channels: 16 }.groups(8)?, 1);
        assert!(GroupNormSpec::Groups { groups: 3 }.groups(8).is_err());
        Ok(())
    }
}
