//! `meta/stats.json`: per-feature min, max, mean, std, count and quantiles q01..q99, as LeRobot
//! 0.4.4 computes them (`lerobot/datasets/compute_stats.py`), so that its normalizers (mean/std,
//! min/max or quantiles) read the same numbers.
//!
//! LeRobot computes each episode's statistics and pools them, count-weighted. The pooled mean
//! and (population) variance are exactly those of all values together, so those are running
//! sums over the whole dataset; its quantiles are estimated per episode (a 5000-bin histogram
//! between the episode's min and max) and averaged count-weighted, which is what we do too.
//! Images: per channel, scaled to [0, 1], over the frames LeRobot samples from each episode
//! (`sample_indices`), the count being the number of sampled frames.
//!
//! Two deliberate differences: we compute in f64 where LeRobot keeps float32 data in float32
//! (numbers agree to float32 rounding), and image std is the true one, where LeRobot 0.4.4
//! squares uint8 pixels in uint8 (they wrap around at 256: pixels of 0 and 200 give std 0).

use serde_json::{Value, json};

/// LeRobot's `DEFAULT_QUANTILES` and their keys.
const QUANTILES: [(&str, f64); 5] =
    [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)];
/// `RunningQuantileStats`' `num_quantile_bins`.
const BINS: usize = 5000;

/// Statistics of one feature of `dims` dimensions, episode by episode.
pub struct Moments {
    /// LeRobot's count: frames (vectors) or sampled frames (images).
    count: u64,
    /// Values seen per dimension (frames, or pixels of the sampled frames).
    values: u64,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
    /// Per dimension, the episodes' quantiles times their count.
    weighted_quantiles: Vec<[f64; 5]>,
}

impl Moments {
    pub fn new(dims: usize) -> Self {
        Moments {
            count: 0,
            values: 0,
            sum: vec![0.0; dims],
            sum_sq: vec![0.0; dims],
            min: vec![f64::INFINITY; dims],
            max: vec![f64::NEG_INFINITY; dims],
            weighted_quantiles: vec![[0.0; 5]; dims],
        }
    }

    /// Adds one episode: `columns[d]` holds dimension d's values, `count` LeRobot's count.
    pub fn add_episode(&mut self, columns: &[Vec<f64>], count: u64) {
        self.count += count;
        self.values += columns.first().map_or(0, |c| c.len() as u64);
        for (d, column) in columns.iter().enumerate() {
            for &v in column {
                self.sum[d] += v;
                self.sum_sq[d] += v * v;
                self.min[d] = self.min[d].min(v);
                self.max[d] = self.max[d].max(v);
            }
            for (w, q) in self.weighted_quantiles[d].iter_mut().zip(episode_quantiles(column)) {
                *w += q * count as f64;
            }
        }
    }

    /// The statistics as LeRobot's `serialize_dict` writes them, each a list over dimensions.
    pub fn to_json(&self) -> Value {
        self.json_with(1.0, |v| json!(v))
    }

    /// Image statistics: of shape (3, 1, 1), pixel values scaled to [0, 1].
    pub fn to_image_json(&self) -> Value {
        self.json_with(255.0, |v| json!(v.iter().map(|&c| [[c]]).collect::<Vec<_>>()))
    }

    fn json_with(&self, scale: f64, shape: impl Fn(Vec<f64>) -> Value) -> Value {
        let n = self.values as f64;
        let scaled = |v: &[f64]| v.iter().map(|x| x / scale).collect::<Vec<_>>();
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        // Population deviation, clamped at 0 against rounding, as LeRobot's running stats do.
        let std: Vec<f64> =
            self.sum_sq.iter().zip(&mean).map(|(q, m)| (q / n - m * m).max(0.0).sqrt()).collect();
        let mut out = serde_json::Map::new();
        out.insert("min".into(), shape(scaled(&self.min)));
        out.insert("max".into(), shape(scaled(&self.max)));
        out.insert("mean".into(), shape(scaled(&mean)));
        out.insert("std".into(), shape(scaled(&std)));
        out.insert("count".into(), json!([self.count]));
        for (i, (key, _)) in QUANTILES.iter().enumerate() {
            let q: Vec<f64> =
                self.weighted_quantiles.iter().map(|w| w[i] / self.count as f64).collect();
            out.insert(key.to_string(), shape(scaled(&q)));
        }
        Value::Object(out)
    }
}

/// One episode's quantiles of one dimension as `RunningQuantileStats` estimates them: a
/// histogram of `BINS` bins from min - 1e-10 to max + 1e-10, interpolated within the bin where
/// the cumulative count reaches q * n. Under two values LeRobot gives the mean instead.
fn episode_quantiles(values: &[f64]) -> [f64; 5] {
    let n = values.len();
    if n < 2 {
        let mean = values.iter().sum::<f64>() / n.max(1) as f64;
        return [mean; 5];
    }
    let min = values.iter().copied().fold(f64::INFINITY, f64::min);
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = (min - 1e-10, max + 1e-10);
    // np.linspace: start + i * step, the last edge exactly `hi`.
    let step = (hi - lo) / BINS as f64;
    let edge = |i: usize| if i == BINS { hi } else { lo + i as f64 * step };
    let mut cumsum = vec![0u64; BINS];
    for &v in values {
        // np.histogram's bins: [edge(b), edge(b + 1)), the last one closed.
        let mut b = (((v - lo) / step) as usize).min(BINS - 1);
        if v < edge(b) {
            b -= 1;
        } else if b + 1 < BINS && v >= edge(b + 1) {
            b += 1;
        }
        cumsum[b] += 1;
    }
    let mut total = 0;
    for c in &mut cumsum {
        total += *c;
        *c = total;
    }
    QUANTILES.map(|(_, q)| {
        let target = q * n as f64;
        // np.searchsorted (left): the first bin whose cumulative count reaches the target.
        let idx = cumsum.partition_point(|&c| (c as f64) < target);
        if idx == 0 {
            return edge(0);
        }
        if idx >= BINS {
            return edge(BINS);
        }
        let before = cumsum[idx - 1] as f64;
        let in_bin = cumsum[idx] as f64 - before;
        if in_bin == 0.0 {
            return edge(idx);
        }
        edge(idx) + (target - before) / in_bin * (edge(idx + 1) - edge(idx))
    })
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
    fn lerobot_moments_pool_episodes_as_lerobot_does() {
        let mut m = Moments::new(2);
        m.add_episode(&[vec![1.0, 3.0], vec![-2.0, -2.0]], 2);
        m.add_episode(&[vec![2.0], vec![-2.0]], 1);
        let s = m.to_json();
        assert_eq!(s["min"], json!([1.0, -2.0]));
        assert_eq!(s["max"], json!([3.0, -2.0]));
        assert_eq!(s["mean"], json!([2.0, -2.0]));
        assert_eq!(s["count"], json!([3]));
        let std = s["std"][0].as_f64().unwrap();
        assert!((std - (2.0f64 / 3.0).sqrt()).abs() < 1e-12, "{std}");
        // A one-frame episode's quantiles are its mean; the pool weighs episodes by count.
        let q50 = s["q50"][0].as_f64().unwrap();
        let first = episode_quantiles(&[1.0, 3.0])[2];
        assert!((q50 - (2.0 * first + 2.0) / 3.0).abs() < 1e-12, "{q50}");
    }

    #[test]
    fn lerobot_quantiles_match_lerobots_running_quantile_stats() {
        // LeRobot 0.4.4: get_feature_stats(np.arange(100.0).reshape(-1, 1), axis=0, ...) and the
        // same of [[1.0], [3.0]].
        let expected =
            [-1e-10, 9.0089999999182, 49.004999999999, 89.0010000000798, 98.010000000098];
        let values: Vec<f64> = (0..100).map(f64::from).collect();
        let q = episode_quantiles(&values);
        assert!(q.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-9), "{q:?}");
        let expected = [0.9999999999, 0.9999999999, 0.9999999999, 2.9999200001, 2.99999200001];
        let q = episode_quantiles(&[1.0, 3.0]);
        assert!(q.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-9), "{q:?}");
    }
}
