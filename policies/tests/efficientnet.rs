//! The frozen EfficientNet-Lite0 on its real ImageNet weights (`just setup` converts them)
//! against an independent NumPy implementation of the same architecture
//! (scripts/analysis/efficientnet_reference.py: BatchNorm unfolded, padding by explicit im2col).

use std::path::PathBuf;
use std::process::Command;

use candle_core::{Device, Tensor};
use policies::encoders::efficientnet::{EfficientNetLite0, TOKEN_DIM};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn tokens_match_the_numpy_reference_on_the_real_weights() -> Result<(), Box<dyn std::error::Error>>
{
    let weights = root().join("third_party/efficientnet/efficientnet_lite0.safetensors");
    assert!(weights.is_file(), "{} is missing: run `just setup`", weights.display());
    let model = EfficientNetLite0::load(&weights, &Device::Cpu)?;
    // Two images of 64x48 (odd token grid sides: the SAME padding of every stride-2 layer is
    // asymmetric), smooth patterns in [0, 1] so the features are not all saturated.
    let (b, h, w) = (2, 64, 48);
    let px: Vec<f32> = (0..b * 3 * h * w)
        .map(|i| {
            let (n, c, y, x) = (i / (3 * h * w), (i / (h * w)) % 3, (i / w) % h, i % w);
            0.5 + 0.45 * ((x as f32 * 0.37 + y as f32 * 0.21 * (c + 1) as f32 + n as f32).sin())
        })
        .collect();
    let pixels = Tensor::from_vec(px, (b, 3, h, w), &Device::Cpu)?;
    let tokens = model.forward(&pixels)?;
    assert_eq!(tokens.dims(), &[b, (h / 16) * (w / 16), TOKEN_DIM]);

    let dir = std::env::temp_dir().join(format!("tenma-efficientnet-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let (input, output) = (dir.join("in.npy"), dir.join("out.npy"));
    pixels.write_npy(&input)?;
    let status = Command::new("python3")
        .arg(root().join("scripts/analysis/efficientnet_reference.py"))
        .args(["tokens".as_ref(), weights.as_os_str(), input.as_os_str(), output.as_os_str()])
        .status()?;
    assert!(status.success(), "the NumPy reference failed");
    let reference = Tensor::read_npy(&output)?;
    std::fs::remove_dir_all(&dir)?;
    assert_eq!(reference.dims(), tokens.dims());
    let scale = reference.abs()?.max_all()?.to_scalar::<f32>()?;
    let worst = (tokens - &reference)?.abs()?.max_all()?.to_scalar::<f32>()?;
    assert!(scale > 1.0, "features of magnitude {scale}: the weights did not load");
    // f32 against f64 through 12 blocks: agreement to 1e-4 of the features' range.
    assert!(worst <= 1e-4 * scale, "max |candle - numpy| = {worst} (max |numpy| = {scale})");
    Ok(())
}
