//! `meta/stats.json`: per-feature min, max, mean, std and count, as LeRobot 0.4.4 computes them
//! (`lerobot/datasets/compute_stats.py`), so that its normalizers read the same numbers.
//!
//! LeRobot computes each episode's statistics and pools them, count-weighted: the pooled mean
//! and (population) variance are exactly those of all the values together, so we accumulate
//! sums over the whole dataset instead. Images: per channel, scaled to [0, 1], over the frames
//! LeRobot samples from each episode (`sample_indices`), its count the number of sampled frames.
//! Its histogram quantiles (q01..q99) are not written.

use serde_json::{Value, json};
use tasks::Image;

/// Running sums of one vector feature.
pub struct Moments {
    count: u64,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
}

impl Moments {
    pub fn new(width: usize) -> Self {
        Moments {
            count: 0,
            sum: vec![0.0; width],
            sum_sq: vec![0.0; width],
            min: vec![f64::INFINITY; width],
            max: vec![f64::NEG_INFINITY; width],
        }
    }

    /// Adds one frame's value (`width` numbers).
    pub fn add(&mut self, values: impl IntoIterator<Item = f64>) {
        self.count += 1;
        for (i, v) in values.into_iter().enumerate() {
            self.sum[i] += v;
            self.sum_sq[i] += v * v;
            self.min[i] = self.min[i].min(v);
            self.max[i] = self.max[i].max(v);
        }
    }

    /// `{min, max, mean, std, count}` with each statistic a list of `width` numbers.
    pub fn to_json(&self) -> Value {
        let n = self.count as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        // Population deviation, clamped at 0 against rounding, as LeRobot's running stats do.
        let std: Vec<f64> =
            self.sum_sq.iter().zip(&mean).map(|(q, m)| (q / n - m * m).max(0.0).sqrt()).collect();
        json!({"min": self.min, "max": self.max, "mean": mean, "std": std, "count": [self.count]})
    }
}

/// Exact per-channel sums of the sampled frames of one camera (pixels are whole numbers).
pub struct ImageMoments {
    images: u64,
    pixels: u64,
    sum: [u64; 3],
    sum_sq: [u64; 3],
    min: [u8; 3],
    max: [u8; 3],
}

impl ImageMoments {
    pub fn new() -> Self {
        ImageMoments {
            images: 0,
            pixels: 0,
            sum: [0; 3],
            sum_sq: [0; 3],
            min: [u8::MAX; 3],
            max: [0; 3],
        }
    }

    pub fn add(&mut self, image: &Image) {
        self.images += 1;
        for px in image.rgb.chunks_exact(3) {
            self.pixels += 1;
            for (c, &v) in px.iter().enumerate() {
                self.sum[c] += u64::from(v);
                self.sum_sq[c] += u64::from(v) * u64::from(v);
                self.min[c] = self.min[c].min(v);
                self.max[c] = self.max[c].max(v);
            }
        }
    }

    /// Statistics of shape (3, 1, 1) in [0, 1], as LeRobot stores image statistics.
    pub fn to_json(&self) -> Value {
        let n = self.pixels as f64;
        let channel = |f: &dyn Fn(usize) -> f64| -> Vec<Vec<Vec<f64>>> {
            (0..3).map(|c| vec![vec![f(c)]]).collect()
        };
        let mean = |c: usize| self.sum[c] as f64 / n;
        json!({
            "min": channel(&|c| f64::from(self.min[c]) / 255.0),
            "max": channel(&|c| f64::from(self.max[c]) / 255.0),
            "mean": channel(&|c| mean(c) / 255.0),
            "std": channel(&|c| (self.sum_sq[c] as f64 / n - mean(c) * mean(c)).max(0.0).sqrt() / 255.0),
            "count": [self.images],
        })
    }
}

/// The frames of an episode of `len` LeRobot computes image statistics over:
/// `estimate_num_samples` (all frames up to 100, then len^0.75, at most 10000) spread evenly,
/// rounded half to even as numpy's `round` does.
pub fn sample_indices(len: usize) -> Vec<usize> {
    if len == 0 {
        return vec![];
    }
    let min_samples = len.min(100);
    let n = ((len as f64).powf(0.75) as usize).clamp(min_samples, 10_000);
    if n == 1 {
        return vec![0];
    }
    let last = (len - 1) as f64;
    (0..n).map(|i| (last * i as f64 / (n - 1) as f64).round_ties_even() as usize).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lerobot_sample_indices_match_numpy() {
        // numpy: np.round(np.linspace(0, len - 1, n)).astype(int) with LeRobot's n.
        assert_eq!(sample_indices(3), vec![0, 1, 2]);
        assert_eq!(sample_indices(100).len(), 100);
        let s = sample_indices(1000);
        assert_eq!((s.len(), s[0], s[1], s[176]), (177, 0, 6, 999));
        // linspace(0, 200, 101) hits k * 2 exactly; with 150 frames the steps are fractional.
        let s = sample_indices(150);
        assert_eq!((s.len(), s[1], s[2], s[99]), (100, 2, 3, 149));
    }

    #[test]
    fn lerobot_moments_are_population_statistics() {
        let mut m = Moments::new(2);
        for v in [[1.0, -2.0], [3.0, -2.0]] {
            m.add(v);
        }
        assert_eq!(
            m.to_json(),
            json!({"min": [1.0, -2.0], "max": [3.0, -2.0], "mean": [2.0, -2.0], "std": [1.0, 0.0], "count": [2]})
        );
    }
}
