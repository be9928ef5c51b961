//! Frozen image-encoder tokens cached on disk: a frozen encoder (DINOv2-S in the paper profile)
//! runs once per recorded frame instead of once per training step, and later runs, resumes and
//! other policies with the same encoder reuse its tokens.
//!
//! The key is (encoder, its code's output revision, weights hash, episode, frame). One
//! safetensors file per episode holds `tokens` [frames, cameras, N, D] in f16 (row = frame), at
//! `<root>/<encoder>-r<revision>-<weights sha256, 16 hex>/<task>_<variant>_<seed>-<images sha256, 16 hex>.safetensors`:
//! changed encoder code, new weights or re-recorded images get new files instead of stale tokens.
//! Augmented copies of the images ([`ImageCopies`]) have one file each beside it, its name
//! followed by the copy's tag (`-<tag>`: a digest of what shapes the copy, and k). Each file is
//! written under a temporary name and renamed, so an interrupted fill resumes at the first
//! missing file.

use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use policies::encoders::dinov2::{self, Dinov2, Dinov2Config};
use policies::encoders::efficientnet::{self, EfficientNetLite0};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tasks::Image;

/// Where the DINOv2-S weights are looked up (else the Hugging Face cache).
pub const DINOV2_ENV: &str = "TENMA_DINOV2";
/// Where the converted EfficientNet-Lite0 weights are looked up (else `just setup`'s copy).
pub const EFFICIENTNET_ENV: &str = "TENMA_EFFICIENTNET";
/// Written next to the weights of every checkpoint trained on cached tokens: which encoder.
pub const FILE: &str = "vision.json";
/// The cache's folder inside a demos folder.
pub const DIR: &str = "features";
/// Images per encoder call while filling the cache.
const CHUNK: usize = 32;

/// A frozen image encoder whose outputs can be cached.
pub trait FrozenImageEncoder: Send + Sync {
    /// What `vision.json` records: the encoder and its weights' digest.
    fn spec(&self) -> &EncoderSpec;
    /// RGB [N, 3, H, W] in [0, 1] -> tokens [N, T, D].
    fn encode(&self, pixels: &Tensor) -> Result<Tensor>;
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EncoderSpec {
    pub name: String,
    /// The encoder code's `OUTPUT_REVISION` (0 in files written before it was recorded).
    #[serde(default)]
    pub revision: u32,
    /// sha256 of the weights file, hex.
    pub weights_sha256: String,
}

impl EncoderSpec {
    /// The cache folder of this encoder under `root`.
    fn dir(&self, root: &Path) -> PathBuf {
        root.join(format!("{}-r{}-{}", self.name, self.revision, &self.weights_sha256[..16]))
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::write(dir.join(FILE), serde_json::to_string_pretty(self)?)
            .with_context(|| format!("writing {}", dir.join(FILE).display()))
    }

    /// The spec a checkpoint was trained with, if it was trained on frozen-encoder tokens.
    pub fn read(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(FILE);
        if !path.is_file() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        Ok(Some(
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?,
        ))
    }
}

/// DINOv2-S (facebook/dinov2-small), frozen, from `$TENMA_DINOV2` or the Hugging Face cache.
pub struct Dinov2Small {
    model: Dinov2,
    spec: EncoderSpec,
}

impl Dinov2Small {
    pub fn load() -> Result<Self> {
        let given = std::env::var_os(DINOV2_ENV).map(PathBuf::from);
        let file = dinov2::resolve_weights(given.as_deref())
            .with_context(|| format!("the frozen image encoder (set {DINOV2_ENV})"))?;
        let model = Dinov2::load(&file, Dinov2Config::small(), &Device::Cpu)
            .with_context(|| format!("loading {}", file.display()))?;
        Ok(Self {
            model,
            spec: EncoderSpec {
                name: "dinov2_small".into(),
                revision: dinov2::OUTPUT_REVISION,
                weights_sha256: sha256_file(&file)?,
            },
        })
    }
}

impl FrozenImageEncoder for Dinov2Small {
    fn spec(&self) -> &EncoderSpec {
        &self.spec
    }
    fn encode(&self, pixels: &Tensor) -> Result<Tensor> {
        Ok(self.model.forward(pixels)?)
    }
}

/// ImageNet EfficientNet-Lite0's stride-16 features, frozen, from `$TENMA_EFFICIENTNET` or where
/// `just setup` converts them (`third_party/efficientnet/efficientnet_lite0.safetensors`).
pub struct EfficientNetLite0Encoder {
    model: EfficientNetLite0,
    spec: EncoderSpec,
}

impl EfficientNetLite0Encoder {
    pub fn load() -> Result<Self> {
        let file = match std::env::var_os(EFFICIENTNET_ENV) {
            Some(file) => PathBuf::from(file),
            None => crate::checkout::root()?
                .join("third_party/efficientnet/efficientnet_lite0.safetensors"),
        };
        if !file.is_file() {
            bail!(
                "the frozen image encoder: no EfficientNet-Lite0 weights at {} (run `just setup`, or set {EFFICIENTNET_ENV})",
                file.display()
            );
        }
        let model = EfficientNetLite0::load(&file, &Device::Cpu)
            .with_context(|| format!("loading {}", file.display()))?;
        Ok(Self {
            model,
            spec: EncoderSpec {
                name: "efficientnet_lite0".into(),
                revision: efficientnet::OUTPUT_REVISION,
                weights_sha256: sha256_file(&file)?,
            },
        })
    }
}

impl FrozenImageEncoder for EfficientNetLite0Encoder {
    fn spec(&self) -> &EncoderSpec {
        &self.spec
    }
    fn encode(&self, pixels: &Tensor) -> Result<Tensor> {
        Ok(self.model.forward(pixels)?)
    }
}

pub fn sha256_file(path: &Path) -> Result<String> {
    let mut file =
        std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let (mut hasher, mut buf) = (Sha256::new(), vec![0u8; 1 << 20]);
    loop {
        let n = file.read(&mut buf).with_context(|| format!("reading {}", path.display()))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hex(&hasher.finalize()))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// sha256 of every image of an episode (sizes included).
fn images_sha256(frames: &[Vec<Image>]) -> String {
    let mut hasher = Sha256::new();
    for img in frames.iter().flatten() {
        hasher.update((img.width as u64).to_le_bytes());
        hasher.update((img.height as u64).to_le_bytes());
        hasher.update(&img.rgb);
    }
    hex(&hasher.finalize())
}

/// `images[frame][camera]` -> tokens [frames, cameras, N, D] (f32), `CHUNK` images per call.
pub fn encode_frames(encoder: &dyn FrozenImageEncoder, images: &[Vec<Image>]) -> Result<Tensor> {
    let flat: Vec<&Image> = images.iter().flatten().collect();
    let (frames, cameras) = (images.len(), images.first().map_or(0, Vec::len));
    let mut out = Vec::new();
    for chunk in flat.chunks(CHUNK) {
        let (w, h) = (chunk[0].width, chunk[0].height);
        let mut px = vec![0f32; chunk.len() * 3 * w * h];
        for (img, dst) in chunk.iter().zip(px.chunks_exact_mut(3 * w * h)) {
            if (img.width, img.height) != (w, h) {
                bail!("images of different sizes in one episode");
            }
            img.write_chw(dst);
        }
        out.push(encoder.encode(&Tensor::from_vec(px, (chunk.len(), 3, h, w), &Device::Cpu)?)?);
    }
    let tokens = Tensor::cat(&out, 0)?;
    let (_, n, d) = tokens.dims3()?;
    Ok(tokens.reshape((frames, cameras, n, d))?)
}

/// Augmented copies 1..=K of every episode's images, whose tokens the cache keeps beside those
/// of the recorded images (copy 0).
pub trait ImageCopies: Sync {
    /// K.
    fn copies(&self) -> usize;
    /// Names copy `k`'s files: it changes with everything that shapes that copy's images.
    fn tag(&self, k: usize) -> String;
    /// Copy `k` (1..=K) of the images `[frame][camera]` of the episode named `episode`.
    fn images(&self, episode: &str, k: usize, images: &[Vec<Image>]) -> Vec<Vec<Image>>;
}

/// Cached tokens of one encoder under a root folder.
pub struct FeatureCache<'a> {
    encoder: &'a dyn FrozenImageEncoder,
    dir: PathBuf,
    copies: Option<&'a dyn ImageCopies>,
}

impl<'a> FeatureCache<'a> {
    pub fn new(root: &Path, encoder: &'a dyn FrozenImageEncoder) -> Self {
        Self { dir: encoder.spec().dir(root), encoder, copies: None }
    }

    /// The same cache, also holding the tokens of `copies`' augmented images.
    pub fn with_copies(self, copies: &'a dyn ImageCopies) -> Self {
        Self { copies: Some(copies), ..self }
    }

    /// K: augmented copies per episode besides its recorded images.
    pub fn copies(&self) -> usize {
        self.copies.map_or(0, |c| c.copies())
    }

    /// The file of copy `k` of an episode (0: its recorded images).
    pub(crate) fn path(&self, episode: &str, images: &[Vec<Image>], k: usize) -> Result<PathBuf> {
        let stem = format!("{episode}-{}", &images_sha256(images)[..16]);
        Ok(self.dir.join(match k {
            0 => format!("{stem}.safetensors"),
            k => format!("{stem}-{}.safetensors", self.copy_source(k)?.tag(k)),
        }))
    }

    fn copy_source(&self, k: usize) -> Result<&'a dyn ImageCopies> {
        match self.copies {
            Some(c) if k <= c.copies() => Ok(c),
            _ => {
                bail!("copy {k} of the images: this cache holds {} augmented copies", self.copies())
            }
        }
    }

    /// Tokens [frames, cameras, N, D] (f16) of copy `k` of the episode named `episode` with
    /// these images (0: the images themselves): read from the cache, or computed and stored.
    pub fn tokens(&self, episode: &str, images: &[Vec<Image>], k: usize) -> Result<Tensor> {
        let path = self.path(episode, images, k)?;
        if path.is_file() {
            let mut t = candle_core::safetensors::load(&path, &Device::Cpu)
                .with_context(|| format!("reading cached tokens {}", path.display()))?;
            let tokens = t
                .remove("tokens")
                .with_context(|| format!("{}: no 'tokens' tensor", path.display()))?;
            match tokens.dims() {
                [f, c, _, _] if *f == images.len() && *c == images.first().map_or(0, Vec::len) => {
                    return Ok(tokens);
                }
                dims => bail!(
                    "{}: tokens {dims:?} do not match the episode's {} frames; delete the file to recompute it",
                    path.display(),
                    images.len()
                ),
            }
        }
        let tokens = match k {
            0 => encode_frames(self.encoder, images)?,
            k => encode_frames(self.encoder, &self.copy_source(k)?.images(episode, k, images))?,
        }
        .to_dtype(DType::F16)?;
        crate::fsutil::save_safetensors_atomic(
            &path,
            &std::collections::HashMap::from([("tokens".to_string(), tokens.clone())]),
        )?;
        Ok(tokens)
    }

    /// Tokens of every episode, `(name, images)`, in order, each as copies 0..=K, with a
    /// progress bar over (episode, copy) pairs. They are encoded in parallel: training sets
    /// candle's element-wise ops to run in the calling thread (`CANDLE_NUM_THREADS=1`,
    /// harness/src/main.rs), so one at a time would leave a core idle.
    pub fn fill<'e>(
        &self,
        episodes: impl ExactSizeIterator<Item = (&'e str, &'e [Vec<Image>])>,
    ) -> Result<Vec<Vec<Tensor>>> {
        let per_episode = self.copies() + 1;
        let jobs: Vec<(&str, &[Vec<Image>], usize)> = episodes
            .flat_map(|(name, images)| (0..per_episode).map(move |k| (name, images, k)))
            .collect();
        let unit = match per_episode {
            1 => "episodes".to_string(),
            n => format!("episode copies ({n} per episode)"),
        };
        let bar = ProgressBar::new(jobs.len() as u64).with_style(
            ProgressStyle::with_template(&format!(
                "features {{prefix}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{elapsed}} eta {{eta}}"
            ))
            .expect("valid template"),
        );
        bar.set_prefix(self.encoder.spec().name.clone());
        let out = jobs
            .par_iter()
            .map(|&(name, images, k)| {
                let t = self.tokens(name, images, k);
                bar.inc(1);
                t
            })
            .collect::<Result<Vec<_>>>();
        bar.finish_and_clear();
        let mut out = out?.into_iter();
        Ok((0..jobs.len() / per_episode)
            .map(|_| out.by_ref().take(per_episode).collect())
            .collect())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A stand-in frozen encoder: 2x2 average-pooled patches of a 4x4 grid, D = 3 channels,
    /// scaled by a "weight" so that other weights give other tokens. Counts its calls.
    pub struct PoolEncoder {
        pub spec: EncoderSpec,
        pub scale: f64,
        pub calls: std::sync::atomic::AtomicUsize,
    }

    impl PoolEncoder {
        pub fn new(scale: f64) -> Self {
            let spec = EncoderSpec {
                name: "pool".into(),
                revision: 1,
                weights_sha256: hex(&Sha256::digest(scale.to_le_bytes())),
            };
            Self { spec, scale, calls: Default::default() }
        }
    }

    impl FrozenImageEncoder for PoolEncoder {
        fn spec(&self) -> &EncoderSpec {
            &self.spec
        }
        fn encode(&self, pixels: &Tensor) -> Result<Tensor> {
            self.calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let (n, c, h, w) = pixels.dims4()?;
            let pooled = pixels.reshape((n, c, 2, h / 2, 2, w / 2))?.mean(5)?.mean(3)?;
            Ok((pooled.reshape((n, c, 4))?.transpose(1, 2)?.contiguous()? * self.scale)?)
        }
    }

    fn frames(len: usize, cams: usize, salt: u8) -> Vec<Vec<Image>> {
        (0..len)
            .map(|f| {
                (0..cams)
                    .map(|c| Image {
                        width: 4,
                        height: 4,
                        rgb: vec![(f * 10 + c) as u8 + salt; 48],
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn tokens_are_computed_once_and_keyed_by_encoder_revision_weights_and_images() -> Result<()> {
        let root = std::env::temp_dir().join(format!("tenma-features-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let enc = PoolEncoder::new(1.0);
        let cache = FeatureCache::new(&root, &enc);
        let ep = frames(40, 2, 0);
        let first = cache.tokens("pick_cup_in_distribution_000001", &ep, 0)?;
        assert_eq!(first.dims(), &[40, 2, 4, 3]);
        // Frame 7, camera 1: every pixel is 71/255, so every token is that value in f16.
        let v = first.get(7)?.get(1)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        assert!(v.iter().all(|x| (x - 71.0 / 255.0).abs() < 1e-3), "{v:?}");
        assert_eq!(
            enc.calls.load(std::sync::atomic::Ordering::SeqCst),
            3,
            "80 images in chunks of 32"
        );

        // The same episode again: read back, the encoder not called.
        let again = cache.tokens("pick_cup_in_distribution_000001", &ep, 0)?;
        assert_eq!(enc.calls.load(std::sync::atomic::Ordering::SeqCst), 3);
        assert_eq!(
            (first.to_dtype(DType::F32)? - again.to_dtype(DType::F32)?)?
                .abs()?
                .max_all()?
                .to_scalar::<f32>()?,
            0.0
        );

        // Re-recorded images or other weights: new entries, never the stale tokens.
        let changed = cache.tokens("pick_cup_in_distribution_000001", &frames(40, 2, 1), 0)?;
        assert_eq!(enc.calls.load(std::sync::atomic::Ordering::SeqCst), 6);
        assert!(
            changed.get(7)?.get(1)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?[0]
                > v[0]
        );
        let other = PoolEncoder::new(2.0);
        let doubled =
            FeatureCache::new(&root, &other).tokens("pick_cup_in_distribution_000001", &ep, 0)?;
        let d = doubled.get(7)?.get(1)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        assert!((d[0] - 2.0 * v[0]).abs() < 1e-3);
        // The same weights through changed encoder code: a new entry too.
        let mut revised = PoolEncoder::new(1.0);
        revised.spec.revision = 2;
        FeatureCache::new(&root, &revised).tokens("pick_cup_in_distribution_000001", &ep, 0)?;
        assert_eq!(
            revised.calls.load(std::sync::atomic::Ordering::SeqCst),
            3,
            "recomputed, not read from revision 1's file"
        );
        let files: Vec<_> = walk(&root);
        assert_eq!(files.len(), 4, "{files:?}");
        assert!(
            files.iter().all(|f| f.extension().is_some_and(|e| e == "safetensors")),
            "no temporary file left: {files:?}"
        );
        std::fs::remove_dir_all(&root)?;
        Ok(())
    }

    pub fn walk(dir: &Path) -> Vec<PathBuf> {
        std::fs::read_dir(dir)
            .unwrap()
            .flat_map(|e| {
                let p = e.unwrap().path();
                if p.is_dir() { walk(&p) } else { vec![p] }
            })
            .collect()
    }
}
