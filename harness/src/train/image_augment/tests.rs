use std::path::Path;
use std::sync::atomic::Ordering;

use candle_core::{DType, Device};
use policies::standardizer::StatsScope;
use tasks::task::TaskName;

use super::*;
use crate::features::tests::PoolEncoder;
use crate::features::{FeatureCache, encode_frames};
use crate::train::dataset::Dataset;
use crate::train::dataset::tests::synthetic;
use crate::train::language::PromptEncoder;

fn image(width: usize, height: usize, pixels: &[[u8; 3]]) -> Image {
    assert_eq!(pixels.len(), width * height);
    Image { width, height, rgb: pixels.concat() }
}

/// Leaves an image as it is.
const IDENTITY: Params = Params {
    brightness: 1.0,
    contrast: 1.0,
    saturation: 1.0,
    hue: 0.0,
    shift: [0, 0],
    erase: None,
};

fn only(f: impl FnOnce(&mut Params)) -> Params {
    let mut p = IDENTITY;
    f(&mut p);
    p
}

/// Every range on, as a user would turn them on.
fn ranges(copies: usize) -> ImageAugmentConfig {
    ImageAugmentConfig {
        copies,
        brightness: 0.3,
        contrast: 0.3,
        saturation: 0.3,
        hue: 0.05,
        shift: 2,
        erase_prob: 0.5,
        erase_area: [0.02, 0.2],
    }
}

/// A 8x8 image whose every pixel differs, `salt` telling cameras apart.
fn pattern(salt: u8) -> Image {
    let px: Vec<[u8; 3]> = (0..64u8).map(|i| [i * 3, 200 - i * 2, salt.wrapping_add(i)]).collect();
    image(8, 8, &px)
}

#[test]
fn each_op_matches_its_reference_value() {
    let px = image(1, 1, &[[100, 50, 200]]);
    // 100 * 1.5, 50 * 1.5, and 200 * 1.5 clamped.
    assert_eq!(apply(&px, &only(|p| p.brightness = 1.5)).rgb, [150, 75, 255]);
    assert_eq!(apply(&px, &only(|p| p.brightness = 0.5)).rgb, [50, 25, 100]);

    // Contrast 0: every pixel the image's mean grey, (0.2989 + 0.587) / 2 * 255 = 112.95.
    let two = image(2, 1, &[[255, 0, 0], [0, 255, 0]]);
    assert_eq!(apply(&two, &only(|p| p.contrast = 0.0)).rgb, [113; 6]);
    // Contrast 0.5: halfway to that grey, 127.5 + 56.48 = 183.98 and 56.48.
    assert_eq!(apply(&two, &only(|p| p.contrast = 0.5)).rgb, [184, 56, 56, 56, 184, 56]);

    // Saturation 0: the pixel's luma, 0.2989 * 200 + 0.587 * 100 + 0.114 * 50 = 124.18.
    let warm = image(1, 1, &[[200, 100, 50]]);
    assert_eq!(apply(&warm, &only(|p| p.saturation = 0.0)).rgb, [124; 3]);
    // Saturation 2: twice as far from it, 275.8 (clamped), 75.8, -24.2 (clamped).
    assert_eq!(apply(&warm, &only(|p| p.saturation = 2.0)).rgb, [255, 76, 0]);

    // A third of the hue circle: red -> green -> blue -> red; half of it: red -> cyan.
    let primaries = image(4, 1, &[[255, 0, 0], [0, 255, 0], [0, 0, 255], [90, 90, 90]]);
    let third = apply(&primaries, &only(|p| p.hue = 1.0 / 3.0));
    assert_eq!(third.rgb, [0, 255, 0, 0, 0, 255, 255, 0, 0, 90, 90, 90], "grey has no hue");
    assert_eq!(apply(&primaries, &only(|p| p.hue = -1.0 / 3.0)).pixel(0, 0), [0, 0, 255]);
    assert_eq!(apply(&primaries, &only(|p| p.hue = 0.5)).pixel(0, 0), [0, 255, 255]);
    // Orange (hue 30/360 + ...) turned by a third: green with the same share of blue.
    assert_eq!(
        apply(&image(1, 1, &[[255, 128, 0]]), &only(|p| p.hue = 1.0 / 3.0)).rgb,
        [0, 255, 128]
    );

    // Columns a, b, c over rows 0, 1.
    let (a0, b0, c0, a1, b1, c1) = ([1; 3], [2; 3], [3; 3], [4; 3], [5; 3], [6; 3]);
    let grid = image(3, 2, &[a0, b0, c0, a1, b1, c1]);
    // Shift by (1, 0): pixel x shows x + 1, the right edge column repeats.
    assert_eq!(apply(&grid, &only(|p| p.shift = [1, 0])), image(3, 2, &[b0, c0, c0, b1, c1, c1]));
    assert_eq!(apply(&grid, &only(|p| p.shift = [-1, 0])), image(3, 2, &[a0, a0, b0, a1, a1, b1]));
    // Shift by (0, -1): the top row repeats.
    assert_eq!(apply(&grid, &only(|p| p.shift = [0, -1])), image(3, 2, &[a0, b0, c0, a0, b0, c0]));

    // Erasing paints exactly its rectangle.
    let base = image(4, 3, &[[7, 7, 7]; 12]);
    let rect = Erase { x: 1, y: 1, width: 2, height: 1, rgb: [9, 8, 250] };
    let erased = apply(&base, &only(|p| p.erase = Some(rect)));
    for y in 0..3 {
        for x in 0..4 {
            let want = if y == 1 && (1..3).contains(&x) { [9, 8, 250] } else { [7, 7, 7] };
            assert_eq!(erased.pixel(x, y), want, "pixel ({x}, {y})");
        }
    }
    // After the shift, the rectangle stays where it was drawn.
    let rect = Erase { x: 0, y: 0, width: 1, height: 2, rgb: [0, 0, 0] };
    let both = apply(&grid, &only(|p| (p.shift, p.erase) = ([1, 0], Some(rect))));
    assert_eq!(both, image(3, 2, &[[0; 3], c0, c0, [0; 3], c1, c1]));

    let any = pattern(5);
    assert_eq!(apply(&any, &IDENTITY), any);
}

#[test]
fn draws_stay_in_their_ranges() {
    let cfg = ImageAugmentConfig { erase_area: [0.05, 0.25], ..ranges(1) };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let draws: Vec<Params> = (0..4000).map(|_| Params::draw(&cfg, 32, 24, &mut rng)).collect();
    let span = |f: fn(&Params) -> f32| {
        draws.iter().map(f).fold((f32::MAX, f32::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)))
    };
    for (what, (lo, hi), x) in [
        ("brightness", span(|p| p.brightness), 0.3),
        ("contrast", span(|p| p.contrast), 0.3),
        ("saturation", span(|p| p.saturation), 0.3),
        ("hue", span(|p| p.hue + 1.0), 0.05),
    ] {
        assert!(lo >= 1.0 - x && hi <= 1.0 + x, "{what} in [{lo}, {hi}]");
        assert!(lo < 1.0 - 0.95 * x && hi > 1.0 + 0.95 * x, "{what} spans only [{lo}, {hi}]");
    }
    let shifts: std::collections::BTreeSet<[i32; 2]> = draws.iter().map(|p| p.shift).collect();
    assert_eq!(shifts.len(), 25, "every shift in [-2, 2]^2: {shifts:?}");
    let erased: Vec<Erase> = draws.iter().filter_map(|p| p.erase).collect();
    assert!((1850..2150).contains(&erased.len()), "{} of 4000 erased at 0.5", erased.len());
    for e in &erased {
        assert!(e.x + e.width <= 32 && e.y + e.height <= 24, "{e:?} outside 32x24");
        // Rounding each side to whole pixels moves the area by up to about a side's length.
        let area = (e.width * e.height) as f64 / (32.0 * 24.0);
        let slack = (e.width + e.height) as f64 / (32.0 * 24.0);
        assert!(area >= 0.05 - slack && area <= 0.25 + slack, "{e:?}: {area} of the image");
    }
    let colours: std::collections::BTreeSet<[u8; 3]> = erased.iter().map(|e| e.rgb).collect();
    assert!(colours.len() > erased.len() / 2, "the fill colour is drawn");
    // Every range off: the draw leaves images alone.
    let off = ImageAugmentConfig::default();
    assert!((0..100).all(|_| Params::draw(&off, 32, 24, &mut rng) == IDENTITY));
}

#[test]
fn a_copy_is_the_same_at_every_frame_and_on_every_call() {
    let aug = ImageAugment::new(&ranges(3));
    let episode = "pick_cup_in_distribution_000004";
    // Every frame the same two cameras: whatever a copy does, it must do at every frame.
    let frames: Vec<Vec<Image>> = (0..5).map(|_| vec![pattern(0), pattern(0)]).collect();
    let one = aug.images(episode, 1, &frames);
    assert_eq!(one, ImageAugment::new(&ranges(3)).images(episode, 1, &frames), "another call");
    assert!(one.iter().all(|f| f == &one[0]), "a copy's frames differ");
    assert_ne!(one[0][0], frames[0][0], "copy 1 changed nothing");
    assert_ne!(one[0][0], one[0][1], "both cameras drew the same");
    assert_ne!(aug.images(episode, 2, &frames)[0], one[0], "copies 1 and 2 agree");
    assert_ne!(aug.images("pour_in_distribution_000004", 1, &frames)[0], one[0]);
    assert_eq!(aug.params(episode, 1, 0, 8, 8), aug.params(episode, 1, 0, 8, 8));
    // More copies keep the first ones: the draw does not depend on K.
    assert_eq!(ImageAugment::new(&ranges(5)).images(episode, 1, &frames), one);
    // Another range, another copy.
    let brighter = ImageAugment::new(&ImageAugmentConfig { brightness: 0.4, ..ranges(3) });
    assert_ne!(brighter.params(episode, 1, 0, 8, 8), aug.params(episode, 1, 0, 8, 8));
    // The draw is pinned: changing it (or its seed) must bump REVISION, which the cached copies'
    // names carry.
    assert_eq!(
        aug.params(episode, 1, 0, 32, 32),
        Params {
            brightness: 0.7567497,
            contrast: 0.7634081,
            saturation: 1.0685091,
            hue: 0.03685997,
            shift: [1, 0],
            erase: Some(Erase { x: 4, y: 16, width: 21, height: 8, rgb: [207, 145, 113] })
        }
    );
}

#[test]
fn cache_keys_follow_every_range_and_the_copy() -> Result<()> {
    let base = ImageAugment::new(&ranges(2));
    let mut tags = std::collections::BTreeSet::from([base.tag(1), base.tag(2)]);
    let changed: [fn(&mut ImageAugmentConfig); 8] = [
        |c| c.brightness = 0.2,
        |c| c.contrast = 0.2,
        |c| c.saturation = 0.2,
        |c| c.hue = 0.1,
        |c| c.shift = 3,
        |c| c.erase_prob = 0.4,
        |c| c.erase_area[0] = 0.03,
        |c| c.erase_area[1] = 0.3,
    ];
    for change in changed {
        let mut cfg = ranges(2);
        change(&mut cfg);
        assert!(tags.insert(ImageAugment::new(&cfg).tag(1)), "{cfg:?} kept the tag");
    }
    assert_eq!(tags.len(), 10);
    assert_eq!(ImageAugment::new(&ranges(7)).tag(1), base.tag(1), "K is not part of a copy");

    let root = Path::new("/nonexistent/features");
    let enc = PoolEncoder::new(1.0);
    let frames = vec![vec![pattern(1)], vec![pattern(2)]];
    let episode = "pour_in_distribution_000002";
    let plain = FeatureCache::new(root, &enc);
    let augmented = FeatureCache::new(root, &enc).with_copies(&base);
    // Copy 0 is the file a cache without copies has always read: `<episode>-<images sha>`.
    let mut sha = Sha256::new();
    for img in frames.iter().flatten() {
        sha.update((img.width as u64).to_le_bytes());
        sha.update((img.height as u64).to_le_bytes());
        sha.update(&img.rgb);
    }
    let sha: String = sha.finalize().iter().take(8).map(|b| format!("{b:02x}")).collect();
    let recorded = plain.path(episode, &frames, 0)?;
    assert_eq!(
        recorded.file_name().unwrap().to_str(),
        Some(&*format!("{episode}-{sha}.safetensors"))
    );
    assert_eq!(augmented.path(episode, &frames, 0)?, recorded);
    let copy = augmented.path(episode, &frames, 2)?;
    assert_eq!(copy.parent(), recorded.parent());
    assert_eq!(
        copy.file_name().unwrap().to_str(),
        Some(&*format!("{episode}-{sha}-{}.safetensors", base.tag(2)))
    );
    assert!(base.tag(2).ends_with("-2") && base.tag(2) != base.tag(1));
    for (cache, k) in [(&augmented, 3), (&plain, 1)] {
        let err = cache.path(episode, &frames, k).unwrap_err();
        assert!(err.to_string().contains(&format!("copy {k}")), "{err}");
    }
    Ok(())
}

/// The episodes' tokens as f32 values, copy by copy.
fn values(tokens: &[Vec<Tensor>]) -> Result<Vec<Vec<Vec<f32>>>> {
    tokens
        .iter()
        .map(|copies| {
            copies
                .iter()
                .map(|t| Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?))
                .collect()
        })
        .collect()
}

#[test]
fn copies_are_encoded_once_and_a_changed_range_recomputes_only_them() -> Result<()> {
    let root = std::env::temp_dir().join(format!("tenma-augment-cache-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let enc = PoolEncoder::new(1.0);
    let calls = || enc.calls.load(Ordering::SeqCst);
    // Two episodes of 6 frames of two cameras: 12 images, one encoder call per (episode, copy).
    let episode = |salt: u8| -> Vec<Vec<Image>> {
        (0..6).map(|f| vec![pattern(salt + f), pattern(salt + 100 + f)]).collect()
    };
    let (a, b) = (episode(0), episode(7));
    let names = ["pick_cup_in_distribution_000000", "pick_cup_in_distribution_000001"];
    let list = || names.iter().copied().zip([a.as_slice(), b.as_slice()]);

    let one = ImageAugment::new(&ranges(1));
    let first = FeatureCache::new(&root, &enc).with_copies(&one).fill(list())?;
    assert_eq!((first.len(), first[0].len(), calls()), (2, 2, 4));
    let v = values(&first)?;
    assert_ne!(v[0][0], v[0][1], "copy 1's tokens are those of the recorded images");
    // Copy k's tokens are the encoder's of copy k's images.
    let want = encode_frames(&enc, &one.images(names[1], 1, &b))?.to_dtype(DType::F16)?;
    assert_eq!(values(&[vec![want]])?[0][0], v[1][1]);
    let encoded = calls();

    // Read back: no encoder call, the same tokens.
    let again = FeatureCache::new(&root, &enc).with_copies(&one).fill(list())?;
    assert_eq!((calls(), values(&again)?), (encoded, v.clone()));
    // Without augmentation, copy 0 is the same file.
    let plain = FeatureCache::new(&root, &enc).fill(list())?;
    assert_eq!((calls(), values(&plain)?[1][0].clone()), (encoded, v[1][0].clone()));
    // A second copy: only it is encoded, copy 1 stays.
    let two = ImageAugment::new(&ranges(2));
    let more = values(&FeatureCache::new(&root, &enc).with_copies(&two).fill(list())?)?;
    assert_eq!((calls(), &more[0][..2]), (encoded + 2, &v[0][..]));
    // Another brightness range: copy 1 recomputed, differently; copy 0 read.
    let brighter = ImageAugment::new(&ImageAugmentConfig { brightness: 0.5, ..ranges(1) });
    let changed = values(&FeatureCache::new(&root, &enc).with_copies(&brighter).fill(list())?)?;
    assert_eq!(calls(), encoded + 4);
    assert_eq!(changed[0][0], v[0][0]);
    assert_ne!(changed[0][1], v[0][1]);

    let files = crate::features::tests::walk(&root);
    assert_eq!(files.len(), 2 * 4, "per episode: recorded, copies 1 and 2, brighter copy 1");
    assert!(files.iter().all(|f| f.extension().is_some_and(|e| e == "safetensors")), "{files:?}");
    std::fs::remove_dir_all(&root)?;
    Ok(())
}

#[test]
fn a_window_of_copy_k_carries_copy_ks_tokens() -> Result<()> {
    let root = std::env::temp_dir().join(format!("tenma-augment-tokens-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let records = vec![synthetic(TaskName::PickCup, 0, 6, 8)];
    let images: Vec<Vec<Image>> = records[0].frames.iter().map(|f| f.images.clone()).collect();
    let mut ds = Dataset::from_records(records, StatsScope::Embodiment)?;
    let (enc, aug) = (PoolEncoder::new(1.0), ImageAugment::new(&ranges(2)));
    let cache = FeatureCache::new(&root, &enc).with_copies(&aug);
    ds.attach_tokens(&cache)?;
    let samples: Vec<Sample> = (0..3).map(|copy| Sample { window: 4, prompt: 0, copy }).collect();
    let batch = ds.batch(&samples, 2, 3, &PromptEncoder::words_of_tasks(), &Device::Cpu)?;
    for (c, cam) in batch.obs.cameras.iter().enumerate() {
        let Camera::Tokens(t) = cam else { panic!("tokens once attached") };
        for (i, s) in samples.iter().enumerate() {
            // Window 4 with h = 2: frames 3 and 4 of copy s.copy, camera c.
            let want = cache.tokens("pick_cup_in_distribution_000000", &images, s.copy)?;
            let want = want.narrow(0, 3, 2)?.narrow(1, c, 1)?.squeeze(1)?;
            let got = t.get(i)?;
            let diff = (got - want.to_dtype(DType::F32)?)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert_eq!(diff, 0.0, "camera {c}, copy {}", s.copy);
        }
    }
    let err = ds
        .batch(
            &[Sample { window: 4, prompt: 0, copy: 3 }],
            2,
            3,
            &PromptEncoder::words_of_tasks(),
            &Device::Cpu,
        )
        .unwrap_err();
    assert!(err.to_string().contains("copy 3"), "{err}");
    std::fs::remove_dir_all(&root)?;
    Ok(())
}

#[test]
fn pixel_windows_of_a_copy_change_alike_at_every_frame() -> Result<()> {
    let (t, h, w) = (3, 8, 8);
    let copies = [0, 1, 2, 0, 1, 3];
    let b = copies.len();
    // Every frame of window i is pattern(i), so a window's frames must stay equal.
    let mut chw = vec![0f32; b * t * 3 * h * w];
    for (i, window) in chw.chunks_exact_mut(t * 3 * h * w).enumerate() {
        for frame in window.chunks_exact_mut(3 * h * w) {
            pattern(i as u8 * 20).write_chw(frame);
        }
    }
    let pixels = Tensor::from_vec(chw.clone(), (b, t, 3, h, w), &Device::Cpu)?;
    let tokens = Tensor::ones((b, t, 4, 3), DType::F32, &Device::Cpu)?;
    let ds =
        Dataset::from_records(vec![synthetic(TaskName::PickCup, 0, 6, 8)], StatsScope::Embodiment)?;
    let samples: Vec<Sample> =
        copies.iter().map(|&copy| Sample { window: 0, prompt: 0, copy }).collect();
    let mut batch = ds.batch(&samples, t, 2, &PromptEncoder::words_of_tasks(), &Device::Cpu)?;
    batch.obs.cameras = vec![Camera::Pixels(pixels), Camera::Tokens(tokens.clone())];
    let aug = ImageAugment::new(&ranges(3));
    let mut rng = rand::rngs::SmallRng::seed_from_u64(11);
    let mut replay = rng.clone();
    augment_pixel_windows(&mut batch, &samples, &aug, &mut rng)?;

    let Camera::Pixels(out) = &batch.obs.cameras[0] else { unreachable!() };
    let out = out.flatten_all()?.to_vec1::<f32>()?;
    let plane = 3 * h * w;
    for (i, (got, was)) in out.chunks_exact(t * plane).zip(chw.chunks_exact(t * plane)).enumerate()
    {
        let want = match copies[i] {
            0 => pattern(i as u8 * 20),
            // One draw per augmented window and camera, in window order.
            _ => apply(&pattern(i as u8 * 20), &Params::draw(&ranges(3), w, h, &mut replay)),
        };
        let mut frame = vec![0f32; plane];
        want.write_chw(&mut frame);
        for (k, got) in got.chunks_exact(plane).enumerate() {
            assert_eq!(got, &frame[..], "window {i} (copy {}), frame {k}", copies[i]);
        }
        assert_eq!(got == was, copies[i] == 0, "window {i}, copy {}", copies[i]);
    }
    let Camera::Tokens(kept) = &batch.obs.cameras[1] else { unreachable!() };
    assert_eq!(
        (kept - &tokens)?.abs()?.max_all()?.to_scalar::<f32>()?,
        0.0,
        "token cameras are left alone"
    );
    Ok(())
}
