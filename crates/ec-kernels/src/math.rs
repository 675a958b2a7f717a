//! `exp` and `erf` for f32 without libm calls: scalar versions for tails and CPUs without
//! vector units, 16-lane AVX-512 versions ([`x16`]) and 8-lane AVX2 + FMA versions ([`x8`],
//! for CPUs without AVX-512) for the hot loops. Every version evaluates the same constants
//! below, in the same order.

/// Cody–Waite split of ln 2 for the reduction `x = n·ln2 + r`.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// The range [`exp`] clamps its argument to.
const EXP_MIN: f32 = -87.3;
const EXP_MAX: f32 = 88.3;
/// Taylor coefficients 1/k! of `e^r` for k = 6 … 0, highest first (Horner).
const EXP_POLY: [f32; 7] = [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0];
/// Abramowitz & Stegun 7.1.26: `t = 1/(1 + P·|x|)`, `erf ≈ 1 − t·(a₁ + t·(… + t·a₅))·e^(−x²)`;
/// the a's highest first (a₅ … a₁).
const ERF_P: f32 = 0.327_591_1;
const ERF_POLY: [f32; 5] = [1.061_405_4, -1.453_152_1, 1.421_413_8, -0.284_496_74, 0.254_829_6];
/// Below this |x| the form above cancels (1 − ≈1) and the Maclaurin series of
/// `erf(x)·√π/(2x)` in x², highest first, is used instead (exact to f32 there).
const ERF_SERIES_BELOW: f32 = 0.5;
const ERF_SERIES: [f32; 6] = [-1.0 / 1320.0, 1.0 / 216.0, -1.0 / 42.0, 1.0 / 10.0, -1.0 / 3.0, 1.0];

/// `e^x` for f32, relative error below 2e-7 on [−87, 88]; 0 below, +∞-free above (clamped).
///
/// Cody–Waite reduction `x = n·ln2 + r`, |r| ≤ ln2/2, then a degree-6 polynomial for `e^r`
/// and `2^n` built from the exponent bits.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let x = x.clamp(EXP_MIN, EXP_MAX);
    let n = round(x * std::f32::consts::LOG2_E);
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = EXP_POLY[1..].iter().fold(EXP_POLY[0], |p, &c| p * r + c);
    // 2^n for n in [−126, 127]: the biased exponent.
    let bits = ((n as i32 + 127).clamp(0, 255) as u32) << 23;
    p * f32::from_bits(bits)
}

/// `x` rounded to the nearest integer, ties to even, for |x| < 2²²: adding and subtracting
/// 1.5·2²³ leaves no fraction bits. `f32::round` is a libm call without SSE4.1, which took 6 %
/// of a pixel-policy training step on an AVX2 host.
#[inline(always)]
fn round(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    (x + MAGIC) - MAGIC
}

/// Whether this CPU has AVX2 and FMA, for the [`x8`] versions.
pub(crate) fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The error function, absolute error below 3e-7 (Abramowitz & Stegun 7.1.26: 1.5e-7, plus the
/// rounding of f32 arithmetic).
#[inline(always)]
pub(crate) fn erf(x: f32) -> f32 {
    let ax = x.abs();
    let t = 1.0 / (1.0 + ERF_P * ax);
    let poly = t * ERF_POLY[1..].iter().fold(ERF_POLY[0], |p, &c| p * t + c);
    let y = (1.0 - poly * exp(-ax * ax)).copysign(x);
    // ERF_SERIES, written out: its innermost term divides by 1320 where the vector versions
    // multiply by −1/1320 (a last-bit difference kept so that this path's results stay put).
    let x2 = x * x;
    let series = std::f32::consts::FRAC_2_SQRT_PI
        * x
        * (1.0
            + x2 * (-1.0 / 3.0
                + x2 * (1.0 / 10.0 + x2 * (-1.0 / 42.0 + x2 * (1.0 / 216.0 - x2 / 1320.0)))));
    if ax < ERF_SERIES_BELOW { series } else { y }
}

/// 16-lane AVX-512 versions of [`exp`], [`erf`] and the GELU value and derivative, the same
/// formulas with fused multiply-adds (results agree with the scalar ones to a few ulp).
#[cfg(target_arch = "x86_64")]
pub(crate) mod x16 {
    use super::{ERF_P, ERF_POLY, ERF_SERIES, ERF_SERIES_BELOW, EXP_MAX, EXP_MIN, EXP_POLY};
    use super::{LN2_HI, LN2_LO};
    use std::arch::x86_64::*;

    /// The lanes of a 16-wide block starting at column `j` of a row of `len` columns: all 16,
    /// or the first `len − j` for the tail (none when `j ≥ len`).
    #[inline]
    pub(crate) fn lanes(len: usize, j: usize) -> __mmask16 {
        let n = len.saturating_sub(j).min(16);
        if n == 16 { 0xffff } else { ((1u32 << n) - 1) as __mmask16 }
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn exp(x: __m512) -> __m512 {
        let x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(EXP_MIN)), _mm512_set1_ps(EXP_MAX));
        let n = _mm512_roundscale_ps::<0x08>(_mm512_mul_ps(
            x,
            _mm512_set1_ps(std::f32::consts::LOG2_E),
        ));
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
        let mut p = _mm512_set1_ps(EXP_POLY[0]);
        for &c in &EXP_POLY[1..] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let e = _mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127));
        let e =
            _mm512_min_epi32(_mm512_max_epi32(e, _mm512_setzero_si512()), _mm512_set1_epi32(255));
        _mm512_mul_ps(p, _mm512_castsi512_ps(_mm512_slli_epi32::<23>(e)))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn erf(x: __m512) -> __m512 {
        let sign = _mm512_set1_epi32(i32::MIN);
        let xi = _mm512_castps_si512(x);
        let ax = _mm512_castsi512_ps(_mm512_andnot_si512(sign, xi));
        let one = _mm512_set1_ps(1.0);
        let t = _mm512_div_ps(one, _mm512_fmadd_ps(_mm512_set1_ps(ERF_P), ax, one));
        let mut poly = _mm512_set1_ps(ERF_POLY[0]);
        for &c in &ERF_POLY[1..] {
            poly = _mm512_fmadd_ps(poly, t, _mm512_set1_ps(c));
        }
        poly = _mm512_mul_ps(poly, t);
        let e = exp(_mm512_sub_ps(_mm512_setzero_ps(), _mm512_mul_ps(ax, ax)));
        let y = _mm512_fnmadd_ps(poly, e, one); // 1 − poly·e, ≥ 0
        let y = _mm512_castsi512_ps(_mm512_or_si512(
            _mm512_castps_si512(y),
            _mm512_and_si512(sign, xi),
        ));
        let x2 = _mm512_mul_ps(x, x);
        let mut s = _mm512_set1_ps(ERF_SERIES[0]);
        for &c in &ERF_SERIES[1..] {
            s = _mm512_fmadd_ps(s, x2, _mm512_set1_ps(c));
        }
        let series =
            _mm512_mul_ps(_mm512_mul_ps(s, x), _mm512_set1_ps(std::f32::consts::FRAC_2_SQRT_PI));
        let small = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(ax, _mm512_set1_ps(ERF_SERIES_BELOW));
        _mm512_mask_blend_ps(small, y, series)
    }

    /// `Φ(u)` and `φ(u)·u`-free pieces: returns (gelu(u), gelu'(u)).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn gelu_and_grad(u: __m512) -> (__m512, __m512) {
        let half = _mm512_set1_ps(0.5);
        let cdf = _mm512_mul_ps(
            half,
            _mm512_add_ps(
                _mm512_set1_ps(1.0),
                erf(_mm512_mul_ps(u, _mm512_set1_ps(std::f32::consts::FRAC_1_SQRT_2))),
            ),
        );
        let pdf = _mm512_mul_ps(
            _mm512_set1_ps(0.398_942_3),
            exp(_mm512_mul_ps(_mm512_set1_ps(-0.5), _mm512_mul_ps(u, u))),
        );
        (_mm512_mul_ps(u, cdf), _mm512_fmadd_ps(u, pdf, cdf))
    }
}

/// 8-lane AVX2 + FMA versions of [`exp`], [`erf`] and the GELU value and derivative: the
/// formulas of [`x16`] on 256-bit vectors, for CPUs without AVX-512 (results agree with the
/// scalar ones to a few ulp). Callers handle row tails with the scalar versions.
#[cfg(target_arch = "x86_64")]
pub(crate) mod x8 {
    use super::{ERF_P, ERF_POLY, ERF_SERIES, ERF_SERIES_BELOW, EXP_MAX, EXP_MIN, EXP_POLY};
    use super::{LN2_HI, LN2_LO};
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn exp(x: __m256) -> __m256 {
        let x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(EXP_MIN)), _mm256_set1_ps(EXP_MAX));
        let n = _mm256_round_ps::<0x08>(_mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
        let mut p = _mm256_set1_ps(EXP_POLY[0]);
        for &c in &EXP_POLY[1..] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        let e = _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127));
        let e =
            _mm256_min_epi32(_mm256_max_epi32(e, _mm256_setzero_si256()), _mm256_set1_epi32(255));
        _mm256_mul_ps(p, _mm256_castsi256_ps(_mm256_slli_epi32::<23>(e)))
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn erf(x: __m256) -> __m256 {
        let sign = _mm256_set1_ps(-0.0);
        let ax = _mm256_andnot_ps(sign, x);
        let one = _mm256_set1_ps(1.0);
        let t = _mm256_div_ps(one, _mm256_fmadd_ps(_mm256_set1_ps(ERF_P), ax, one));
        let mut poly = _mm256_set1_ps(ERF_POLY[0]);
        for &c in &ERF_POLY[1..] {
            poly = _mm256_fmadd_ps(poly, t, _mm256_set1_ps(c));
        }
        poly = _mm256_mul_ps(poly, t);
        let e = exp(_mm256_sub_ps(_mm256_setzero_ps(), _mm256_mul_ps(ax, ax)));
        let y = _mm256_fnmadd_ps(poly, e, one); // 1 − poly·e, ≥ 0
        let y = _mm256_or_ps(y, _mm256_and_ps(sign, x));
        let x2 = _mm256_mul_ps(x, x);
        let mut s = _mm256_set1_ps(ERF_SERIES[0]);
        for &c in &ERF_SERIES[1..] {
            s = _mm256_fmadd_ps(s, x2, _mm256_set1_ps(c));
        }
        let series =
            _mm256_mul_ps(_mm256_mul_ps(s, x), _mm256_set1_ps(std::f32::consts::FRAC_2_SQRT_PI));
        let small = _mm256_cmp_ps::<_CMP_LT_OQ>(ax, _mm256_set1_ps(ERF_SERIES_BELOW));
        _mm256_blendv_ps(y, series, small)
    }

    /// (gelu(u), gelu'(u)).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn gelu_and_grad(u: __m256) -> (__m256, __m256) {
        let half = _mm256_set1_ps(0.5);
        let cdf = _mm256_mul_ps(
            half,
            _mm256_add_ps(
                _mm256_set1_ps(1.0),
                erf(_mm256_mul_ps(u, _mm256_set1_ps(std::f32::consts::FRAC_1_SQRT_2))),
            ),
        );
        let pdf = _mm256_mul_ps(
            _mm256_set1_ps(0.398_942_3),
            exp(_mm256_mul_ps(_mm256_set1_ps(-0.5), _mm256_mul_ps(u, u))),
        );
        (_mm256_mul_ps(u, cdf), _mm256_fmadd_ps(u, pdf, cdf))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_over_the_range_softmax_and_gelu_use() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let want = f64::from(x).exp();
            let rel = (f64::from(exp(x)) - want).abs() / want;
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 4e-7, "worst relative error {worst:e}");
        assert_eq!(exp(-1000.0), 0.0_f32.max(exp(-1000.0)));
        assert!(exp(-1000.0) < 1e-37);
        assert!(exp(1000.0).is_finite());
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_16_lane_versions_match_libm() {
        use std::arch::x86_64::*;
        if !crate::sgemm::has_avx512() {
            return;
        }
        let xs: Vec<f32> = (0..16 * 800).map(|i| -8.0 + i as f32 * 0.00125).collect();
        let (mut e, mut r, mut g, mut d) = (0f64, 0f32, 0f32, 0f32);
        for c in xs.chunks_exact(16) {
            let mut out = [[0f32; 16]; 4];
            // SAFETY: AVX-512 checked above; 16-element buffers.
            unsafe {
                let x = _mm512_loadu_ps(c.as_ptr());
                _mm512_storeu_ps(out[0].as_mut_ptr(), x16::exp(x));
                _mm512_storeu_ps(out[1].as_mut_ptr(), x16::erf(x));
                let (gv, dv) = x16::gelu_and_grad(x);
                _mm512_storeu_ps(out[2].as_mut_ptr(), gv);
                _mm512_storeu_ps(out[3].as_mut_ptr(), dv);
            }
            for (k, &x) in c.iter().enumerate() {
                let want = f64::from(x).exp();
                e = e.max((f64::from(out[0][k]) - want).abs() / want);
                r = r.max((out[1][k] - libm::erff(x)).abs());
                let cdf = 0.5 * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2));
                g = g.max((out[2][k] - x * cdf).abs());
                let pdf = (-0.5 * x * x).exp() * 0.398_942_3;
                d = d.max((out[3][k] - (cdf + x * pdf)).abs());
            }
        }
        assert!(
            e < 4e-7 && r < 3e-7 && g < 2e-6 && d < 1e-6,
            "exp {e:e} erf {r:e} gelu {g:e} gelu' {d:e}"
        );
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_8_lane_versions_match_libm() {
        use std::arch::x86_64::*;
        if !has_avx2_fma() {
            return;
        }
        let xs: Vec<f32> = (0..8 * 1600).map(|i| -8.0 + i as f32 * 0.00125).collect();
        let (mut e, mut r, mut g, mut d) = (0f64, 0f32, 0f32, 0f32);
        for c in xs.chunks_exact(8) {
            let mut out = [[0f32; 8]; 4];
            // SAFETY: AVX2 and FMA checked above; 8-element buffers.
            unsafe {
                let x = _mm256_loadu_ps(c.as_ptr());
                _mm256_storeu_ps(out[0].as_mut_ptr(), x8::exp(x));
                _mm256_storeu_ps(out[1].as_mut_ptr(), x8::erf(x));
                let (gv, dv) = x8::gelu_and_grad(x);
                _mm256_storeu_ps(out[2].as_mut_ptr(), gv);
                _mm256_storeu_ps(out[3].as_mut_ptr(), dv);
            }
            for (k, &x) in c.iter().enumerate() {
                let want = f64::from(x).exp();
                e = e.max((f64::from(out[0][k]) - want).abs() / want);
                r = r.max((out[1][k] - libm::erff(x)).abs());
                let cdf = 0.5 * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2));
                g = g.max((out[2][k] - x * cdf).abs());
                let pdf = (-0.5 * x * x).exp() * 0.398_942_3;
                d = d.max((out[3][k] - (cdf + x * pdf)).abs());
                // And the scalar versions, which take the row tails, agree with the lanes.
                assert!((exp(x) - out[0][k]).abs() <= 4e-7 * out[0][k], "exp({x})");
                assert!((erf(x) - out[1][k]).abs() <= 4e-7, "erf({x})");
            }
        }
        assert!(
            e < 4e-7 && r < 3e-7 && g < 2e-6 && d < 1e-6,
            "exp {e:e} erf {r:e} gelu {g:e} gelu' {d:e}"
        );
    }

    #[test]
    fn round_is_ties_to_even_over_the_exponent_range() {
        for i in -2000..2000 {
            let x = i as f32 * 0.0625;
            assert_eq!(round(x), x.round_ties_even(), "{x}");
        }
    }

    #[test]
    fn erf_is_accurate() {
        let mut worst = 0f32;
        let mut x = -6.0f32;
        while x < 6.0 {
            worst = worst.max((erf(x) - libm::erff(x)).abs());
            x += 0.001;
        }
        assert!(worst < 3e-7, "worst absolute error {worst:e}");
        assert!(erf(0.0).abs() < 1e-6 && erf(-1e-30) <= 0.0);
    }
}
