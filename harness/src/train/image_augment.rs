//! Image augmentation (`[train.image_augment]`): colour jitter, translation and random erasing of
//! the camera images, for models on frozen-encoder tokens as well as on pixels. Policies trained
//! on cached tokens never see an image, so the augmentation happens before the encoder: each
//! recorded frame gets K augmented copies, encoded once into the feature cache
//! ([`ImageCopies`]), and each training window shows one of the K + 1 ([`draw_copies`]).
//!
//! Copy k of camera c of an episode takes one draw of the ranges, the same at every frame, as a
//! changed scene or a moved camera would be, so a window's h frames agree. The draw is seeded from
//! (the ranges' digest, episode, k, camera) through sha256 and ChaCha8, so a copy's images are the
//! same on every machine and in every run, and the cache can hold them.
//!
//! Per image, in this fixed order (torchvision's `ColorJitter` shuffles the colour ops; one order
//! keeps a draw's image a function of the draw alone): brightness, contrast, saturation, hue on
//! [0, 1] floats, each clamped to [0, 1] as torchvision does, rounded to 8 bits once at the end;
//! then the translation; last the erased rectangle, so that it lands where it was drawn.

use anyhow::{Result, bail};
use candle_core::Tensor;
use policies::policy::{Batch, Camera};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use tasks::Image;

use super::dataset::Sample;
use crate::experiment::config::ImageAugmentConfig;
use crate::features::ImageCopies;

/// The version of the ops and draws below, part of every copy's digest: changed code gets new
/// cache files instead of tokens of images it no longer makes.
const REVISION: u32 = 1;

/// ITU-R 601-2 luma, the grey level of torchvision's `rgb_to_grayscale`.
const LUMA: [f32; 3] = [0.2989, 0.587, 0.114];

/// The erased rectangle's aspect ratio (height / width) range, drawn log-uniformly: about
/// torchvision `RandomErasing`'s default (0.3, 3.3), symmetric.
const ERASE_RATIO: [f64; 2] = [1.0 / 3.0, 3.0];

/// One draw of the augmentation: what it does to each frame of one camera of one copy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// Multiplies every channel.
    pub brightness: f32,
    /// Blends the image with its mean grey level: 1 keeps it, 0 makes it that grey.
    pub contrast: f32,
    /// Blends each pixel with its own grey level: 1 keeps it, 0 makes it grey.
    pub saturation: f32,
    /// Added to the hue, as a fraction of the hue circle.
    pub hue: f32,
    /// [dx, dy]: output pixel (x, y) shows input pixel (x + dx, y + dy), clamped to the image,
    /// so the edge pixels repeat into the gap.
    pub shift: [i32; 2],
    pub erase: Option<Erase>,
}

/// A rectangle of one colour painted over the image, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Erase {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
    pub rgb: [u8; 3],
}

impl Params {
    /// A draw of `cfg`'s ranges for `width` x `height` images: each factor uniformly from
    /// [1 - x, 1 + x], the hue shift from [-hue, hue], each shift from [-shift, shift], and with
    /// probability `erase_prob` a rectangle of `erase_area` of the image inside it.
    pub fn draw(cfg: &ImageAugmentConfig, width: usize, height: usize, rng: &mut impl Rng) -> Self {
        let mut symmetric = |x: f64| (x * (2.0 * rng.random::<f64>() - 1.0)) as f32;
        let (brightness, contrast, saturation) = (
            1.0 + symmetric(cfg.brightness),
            1.0 + symmetric(cfg.contrast),
            1.0 + symmetric(cfg.saturation),
        );
        let hue = symmetric(cfg.hue);
        let m = cfg.shift as i32;
        let shift = [rng.random_range(-m..=m), rng.random_range(-m..=m)];
        let erase = (rng.random::<f64>() < cfg.erase_prob).then(|| {
            let [lo, hi] = cfg.erase_area;
            let area = (lo + (hi - lo) * rng.random::<f64>()) * (width * height) as f64;
            let [r0, r1] = ERASE_RATIO.map(f64::ln);
            let ratio = (r0 + (r1 - r0) * rng.random::<f64>()).exp();
            let h = ((area * ratio).sqrt().round() as usize).clamp(1, height);
            let w = ((area / ratio).sqrt().round() as usize).clamp(1, width);
            Erase {
                x: rng.random_range(0..=width - w),
                y: rng.random_range(0..=height - h),
                width: w,
                height: h,
                rgb: rng.random(),
            }
        });
        Params { brightness, contrast, saturation, hue, shift, erase }
    }
}

/// `img` augmented by `p` (the module's doc gives the order of the ops).
pub fn apply(img: &Image, p: &Params) -> Image {
    let colour = apply_colour(img, p);
    let mut out = translate(&colour, p.shift);
    if let Some(e) = &p.erase {
        for y in e.y..(e.y + e.height).min(out.height) {
            for x in e.x..(e.x + e.width).min(out.width) {
                let i = 3 * (y * out.width + x);
                out.rgb[i..i + 3].copy_from_slice(&e.rgb);
            }
        }
    }
    out
}

fn grey(px: [f32; 3]) -> f32 {
    LUMA[0] * px[0] + LUMA[1] * px[1] + LUMA[2] * px[2]
}

/// Brightness, contrast, saturation and hue, as torchvision's `adjust_*` on float images.
fn apply_colour(img: &Image, p: &Params) -> Image {
    if (p.brightness, p.contrast, p.saturation, p.hue) == (1.0, 1.0, 1.0, 0.0) {
        return img.clone();
    }
    let bright = |px: &[u8]| -> [f32; 3] {
        std::array::from_fn(|c| (px[c] as f32 / 255.0 * p.brightness).clamp(0.0, 1.0))
    };
    // Contrast blends with the mean grey of the image as brightness left it.
    let n = (img.width * img.height).max(1) as f32;
    let mean = img.rgb.chunks_exact(3).map(|px| grey(bright(px))).sum::<f32>() / n;
    let mut out = img.clone();
    for (px, o) in img.rgb.chunks_exact(3).zip(out.rgb.chunks_exact_mut(3)) {
        let mut v = bright(px);
        v = v.map(|x| (p.contrast * x + (1.0 - p.contrast) * mean).clamp(0.0, 1.0));
        let g = grey(v);
        v = v.map(|x| (p.saturation * x + (1.0 - p.saturation) * g).clamp(0.0, 1.0));
        if p.hue != 0.0 {
            v = rotate_hue(v, p.hue);
        }
        for (o, x) in o.iter_mut().zip(v) {
            *o = (x * 255.0).round() as u8;
        }
    }
    out
}

/// Through HSV, as torchvision's `adjust_hue`: the hue moves by `shift` of the circle.
fn rotate_hue([r, g, b]: [f32; 3], shift: f32) -> [f32; 3] {
    let (max, min) = (r.max(g).max(b), r.min(g).min(b));
    let chroma = max - min;
    if chroma == 0.0 {
        return [r, g, b];
    }
    let sector = if max == r {
        ((g - b) / chroma).rem_euclid(6.0)
    } else if max == g {
        (b - r) / chroma + 2.0
    } else {
        (r - g) / chroma + 4.0
    };
    let h = (sector / 6.0 + shift).rem_euclid(1.0) * 6.0;
    let (v, s) = (max, chroma / max);
    let i = h.floor();
    let f = h - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as u32 % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

/// Output pixel (x, y) takes input pixel (x + dx, y + dy), clamped to the image.
fn translate(img: &Image, [dx, dy]: [i32; 2]) -> Image {
    if (dx, dy) == (0, 0) {
        return img.clone();
    }
    let (w, h) = (img.width, img.height);
    let from = |i: usize, n: usize, by: i32| (i as i64 + by as i64).clamp(0, n as i64 - 1) as usize;
    let mut out = Image::new(w, h);
    for y in 0..h {
        let row = &img.rgb[3 * from(y, h, dy) * w..][..3 * w];
        for (x, o) in out.rgb[3 * y * w..][..3 * w].chunks_exact_mut(3).enumerate() {
            o.copy_from_slice(&row[3 * from(x, w, dx)..][..3]);
        }
    }
    out
}

/// The augmentation of an experiment: its ranges and their digest.
pub struct ImageAugment {
    config: ImageAugmentConfig,
    /// sha256 (hex) of `REVISION` and every range but `copies`: copy k's images follow from it,
    /// (episode, k, camera) alone, so more copies leave the cached ones valid.
    digest: String,
}

impl ImageAugment {
    pub fn new(config: &ImageAugmentConfig) -> Self {
        let mut ranges = serde_json::to_value(config).expect("the config serializes");
        let ranges = ranges.as_object_mut().expect("a table");
        ranges.remove("copies");
        ranges.insert("revision".into(), REVISION.into());
        let text = serde_json::Value::Object(ranges.clone()).to_string();
        let digest = Sha256::digest(text.as_bytes()).iter().map(|b| format!("{b:02x}")).collect();
        Self { config: config.clone(), digest }
    }

    /// The draw of copy `k` of camera `camera` of the episode named `episode`, whose images are
    /// `width` x `height`.
    pub fn params(
        &self,
        episode: &str,
        k: usize,
        camera: usize,
        width: usize,
        height: usize,
    ) -> Params {
        let mut seed = Sha256::new();
        for part in [self.digest.as_bytes(), episode.as_bytes()] {
            seed.update((part.len() as u64).to_le_bytes());
            seed.update(part);
        }
        seed.update((k as u64).to_le_bytes());
        seed.update((camera as u64).to_le_bytes());
        let mut rng = ChaCha8Rng::from_seed(seed.finalize().into());
        Params::draw(&self.config, width, height, &mut rng)
    }
}

impl ImageCopies for ImageAugment {
    fn copies(&self) -> usize {
        self.config.copies
    }

    fn tag(&self, k: usize) -> String {
        format!("aug{}-{k}", &self.digest[..16])
    }

    fn images(&self, episode: &str, k: usize, images: &[Vec<Image>]) -> Vec<Vec<Image>> {
        let Some(first) = images.first() else { return Vec::new() };
        let params: Vec<Params> = first
            .iter()
            .enumerate()
            .map(|(c, img)| self.params(episode, k, c, img.width, img.height))
            .collect();
        images
            .iter()
            .map(|frame| frame.iter().zip(&params).map(|(img, p)| apply(img, p)).collect())
            .collect()
    }
}

/// Each window's copy, uniformly one of 0..=`copies` (0: the recorded images), from the step's
/// stream; the window's h frames all show it.
pub fn draw_copies(samples: &mut [Sample], copies: usize, rng: &mut impl Rng) {
    for s in samples {
        s.copy = rng.random_range(0..=copies);
    }
}

/// Pixel cameras [B, h, 3, H, W] of the windows drawn as an augmented copy (`Sample::copy` > 0):
/// each camera of such a window gets a fresh draw from `rng`, the same for its h frames. A
/// model on pixels has no cache to hold copies, so the ranges apply at batch time; windows of
/// copy 0 stay as recorded, as with tokens, and token cameras are left alone (their copies'
/// tokens come augmented from the cache).
pub fn augment_pixel_windows(
    batch: &mut Batch,
    samples: &[Sample],
    aug: &ImageAugment,
    rng: &mut impl Rng,
) -> Result<()> {
    let mut pixels = Vec::new();
    for cam in &batch.obs.cameras {
        if let Camera::Pixels(px) = cam {
            let dims = px.dims5()?;
            if dims.0 != samples.len() {
                bail!(
                    "image augmentation: {} windows in the batch, {} samples",
                    dims.0,
                    samples.len()
                );
            }
            pixels.push((dims, px.flatten_all()?.to_vec1::<f32>()?));
        }
    }
    for (i, s) in samples.iter().enumerate() {
        if s.copy == 0 {
            continue;
        }
        for ((_, t, _, h, w), values) in pixels.iter_mut() {
            let p = Params::draw(&aug.config, *w, *h, rng);
            let plane = 3 * *h * *w;
            for frame in values[i * *t * plane..][..*t * plane].chunks_exact_mut(plane) {
                let img = Image { width: *w, height: *h, rgb: hwc_bytes(frame, *w * *h) };
                apply(&img, &p).write_chw(frame);
            }
        }
    }
    let mut augmented = pixels.into_iter();
    for cam in &mut batch.obs.cameras {
        if let Camera::Pixels(px) = cam {
            let (dims, values) = augmented.next().expect("one per pixel camera");
            *px = Tensor::from_vec(values, dims, px.device())?;
        }
    }
    Ok(())
}

/// A CHW frame in [0, 1] as the RGB8 bytes it was made from (`Image::write_chw`).
fn hwc_bytes(chw: &[f32], plane: usize) -> Vec<u8> {
    (0..plane)
        .flat_map(|p| (0..3).map(move |c| (chw[c * plane + p] * 255.0).round().clamp(0.0, 255.0)))
        .map(|v| v as u8)
        .collect()
}

#[cfg(test)]
mod tests;
