//! Branch-free f32 `exp` and `erf` for the fused kernels in [`super::ops`]. libm's versions are
//! scalar calls that keep a loop from vectorising (erf and exp were ~10% of a training step);
//! these are plain arithmetic and bit operations, so the loops that inline them vectorise, and
//! [`vectorized`] compiles such a loop for AVX2 where the CPU has it.

use std::f32::consts::LOG2_E;

/// 1.5 * 2^23: adding and subtracting it rounds an f32 of magnitude below 2^22 to an integer,
/// which then sits in the low mantissa bits of the sum (no call to `round` needed).
const ROUND_MAGIC: f32 = 12_582_912.0;
/// ln 2 split so that n * LN2_HI is exact for the |n| <= 127 used here (Cody and Waite).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// e^x to within ~2 ulp; 0 below -87 (where e^x nears the smallest normal f32) and e^88 above 88.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let xc = x.clamp(-87.0, 88.0);
    // x = n ln 2 + r with |r| <= ln 2 / 2, then e^x = 2^n e^r.
    let shifted = xc * LOG2_E + ROUND_MAGIC;
    let n = shifted - ROUND_MAGIC;
    let r = xc - n * LN2_HI - n * LN2_LO;
    // Cephes' expf minimax polynomial for e^r on [-ln 2 / 2, ln 2 / 2].
    let p = 1.987_569_2e-4;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 5e-1;
    let er = p * r * r + r + 1.0;
    // Wrapping (never actually wrapping) so that overflow checks, on in test builds, do not
    // keep the loop from vectorising.
    let n_int = (shifted.to_bits() as i32).wrapping_sub(ROUND_MAGIC.to_bits() as i32);
    let two_n = f32::from_bits((n_int.wrapping_add(127) << 23) as u32);
    if x < -87.0 { 0.0 } else { er * two_n }
}

/// erf(x) to within 5e-7 absolute and relative (4.4e-7 at worst, near |x| = 3.9): x P(x^2) / Q(x^2)
/// on [-4, 4], the rational fit Eigen and XLA use for f32. No exp and no cancellation near 0.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let p = -2.726_142_3e-10;
    let p = p * x2 + 2.770_681_4e-8;
    let p = p * x2 - 2.101_024e-6;
    let p = p * x2 - 5.692_506_4e-5;
    let p = p * x2 - 7.349_906_3e-4;
    let p = p * x2 - 2.954_6e-3;
    let p = p * x2 - 1.609_603_3e-2;
    let q = -1.456_607_2e-5;
    let q = q * x2 - 2.133_740_6e-4;
    let q = q * x2 - 1.682_827e-3;
    let q = q * x2 - 7.373_329_2e-3;
    let q = q * x2 - 1.426_473_9e-2;
    x * p / q
}

/// Runs `kernel` compiled for AVX2 where the CPU has it, so the loops inlined into it vectorise
/// eight lanes wide (the default x86-64 target has only SSE2's four); elsewhere it runs as is.
#[inline(always)]
pub fn vectorized<R>(kernel: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        fn with_avx2<R>(kernel: impl FnOnce() -> R) -> R {
            kernel()
        }
        // SAFETY: the CPU has AVX2.
        return unsafe { with_avx2(kernel) };
    }
    kernel()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every 997th f32 in [lo, hi]: a dense, irregular sample of the range.
    fn grid(lo: f32, hi: f32) -> impl Iterator<Item = f32> {
        let n = 200_000;
        (0..=n).map(move |i| lo + (hi - lo) * ((i * 997) % (n + 1)) as f32 / n as f32)
    }

    #[test]
    fn exp_matches_f64_exp_to_two_ulp() {
        for x in grid(-87.0, 88.0) {
            let want = (x as f64).exp();
            let got = exp(x) as f64;
            assert!(((got - want) / want).abs() < 2.5e-7, "exp({x}) = {got}, want {want}");
        }
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-1e9), 0.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert!(exp(1e9).is_finite());
    }

    #[test]
    fn erf_matches_an_independent_f64_erf() {
        for x in grid(-6.0, 6.0) {
            let want = candle_core::cpu::erf::erf_f64(x as f64);
            let got = erf(x) as f64;
            assert!((got - want).abs() < 5e-7, "erf({x}) = {got}, want {want}");
            assert!(
                x.abs() < 1e-3 || ((got - want) / want).abs() < 5e-7,
                "erf({x}) = {got}, want {want}"
            );
        }
        assert_eq!(erf(0.0), 0.0);
        assert!((erf(40.0) - 1.0).abs() < 5e-7 && (erf(-40.0) + 1.0).abs() < 5e-7);
    }

    #[test]
    fn vectorized_runs_the_kernel() {
        let xs: Vec<f32> = grid(-3.0, 3.0).take(1000).collect();
        let fast = vectorized(|| xs.iter().map(|&x| erf(x)).collect::<Vec<_>>());
        let plain: Vec<f32> = xs.iter().map(|&x| erf(x)).collect();
        assert_eq!(fast.len(), plain.len());
        for (a, b) in fast.iter().zip(&plain) {
            assert!((a - b).abs() < 1e-6);
        }
    }
}
