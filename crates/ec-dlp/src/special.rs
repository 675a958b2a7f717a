//! Special functions for the transparency latent (dlp-spec §5.3, §10.2, §13).
//!
//! candle has neither `lgamma` nor `digamma`; [`lgamma`] and [`digamma`] are built from
//! differentiable candle ops (shift by the recurrence to `x + 6`, then the asymptotic series),
//! so the Beta KL trains with autodiff. [`beta_rsample`] draws `Beta(a, b)` with our seeded RNG
//! and gives implicit reparameterisation gradients `dx/dθ = −(∂I_x(a,b)/∂θ) / pdf(x)`, which is
//! what PyTorch's `Beta.rsample` computes (there through the Dirichlet).

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, bail};
use rand::Rng;
use rand_distr::Distribution;

const SHIFT: usize = 6;

/// `Σ_{k<6} f(x + k)` and `x + 6`.
fn shifted(x: &Tensor, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<(Tensor, Tensor)> {
    let mut acc = f(x)?;
    for k in 1..SHIFT {
        acc = (acc + f(&(x + k as f64)?)?)?;
    }
    Ok((acc, (x + SHIFT as f64)?))
}

/// ln Γ(x) for x > 0, differentiable (error < 1e-7 relative to f64 references at x ≥ 1e-5).
pub fn lgamma(x: &Tensor) -> Result<Tensor> {
    let (logs, y) = shifted(x, |t| t.log())?;
    let r = y.recip()?;
    let r2 = r.sqr()?;
    // Stirling: (y − ½)ln y − y + ½ln 2π + 1/(12y) − 1/(360y³) + 1/(1260y⁵) − 1/(1680y⁷)
    let h = (&r2 * (-1.0 / 1680.0))?.affine(1.0, 1.0 / 1260.0)?;
    let h = (h * &r2)?.affine(1.0, -1.0 / 360.0)?;
    let h = (h * &r2)?.affine(1.0, 1.0 / 12.0)?;
    let series = (h * &r)?;
    let main = (((&y - 0.5)? * y.log()?)? - &y)?;
    ((main + series)? + 0.5 * (2.0 * std::f64::consts::PI).ln())? - logs
}

/// ψ(x) = d ln Γ(x)/dx for x > 0, differentiable.
pub fn digamma(x: &Tensor) -> Result<Tensor> {
    let (recips, y) = shifted(x, |t| t.recip())?;
    let r = y.recip()?;
    let r2 = r.sqr()?;
    // ln y − 1/(2y) − 1/(12y²) + 1/(120y⁴) − 1/(252y⁶) + 1/(240y⁸)
    let h = (&r2 * (1.0 / 240.0))?.affine(1.0, -1.0 / 252.0)?;
    let h = (h * &r2)?.affine(1.0, 1.0 / 120.0)?;
    let h = (h * &r2)?.affine(1.0, -1.0 / 12.0)?;
    let series = (h * &r2)?;
    ((y.log()? - (r * 0.5)?)? + series)? - recips
}

/// KL(Beta(a, b) ‖ Beta(a0, b0)) elementwise, with the original's `+1e-5` inside every lgamma
/// and digamma (`calc_kl_beta_dist`).
pub fn beta_kl(a: &Tensor, b: &Tensor, a0: f64, b0: f64) -> Result<Tensor> {
    const EPS: f64 = 1e-5;
    let log_beta = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
        (lgamma(&(a + EPS)?)? + lgamma(&(b + EPS)?)?)? - lgamma(&((a + b)? + EPS)?)?
    };
    let prior = ln_gamma_f64(a0 + EPS) + ln_gamma_f64(b0 + EPS) - ln_gamma_f64(a0 + b0 + EPS);
    let ab = (a + b)?;
    let t1 = (log_beta(a, b)?.neg()? + prior)?;
    let t2 = ((a - a0)? * digamma(&(a + EPS)?)?)?;
    let t3 = ((b - b0)? * digamma(&(b + EPS)?)?)?;
    let t4 = (((&ab * -1.0)? + (a0 + b0))? * digamma(&(&ab + EPS)?)?)?;
    ((t1 + t2)? + t3)? + t4
}

/// ln Γ in f64 (Lanczos, g = 7), for the sampler's gradients and for tests.
pub fn ln_gamma_f64(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma_f64(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (k, g) in G.iter().enumerate().skip(1) {
        a += g / (x + k as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// ln B(a, b) in f64.
pub fn ln_beta_f64(a: f64, b: f64) -> f64 {
    ln_gamma_f64(a) + ln_gamma_f64(b) - ln_gamma_f64(a + b)
}

/// Continued fraction of the incomplete beta (modified Lentz).
fn betacf(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..=300 {
        let m = f64::from(m);
        let m2 = 2.0 * m;
        let aa = m * (b - m) * x / ((qam + m2) * (a + m2));
        d = 1.0 + aa * d;
        d = if d.abs() < TINY { TINY } else { d };
        c = 1.0 + aa / c;
        c = if c.abs() < TINY { TINY } else { c };
        d = 1.0 / d;
        h *= d * c;
        let aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        d = 1.0 + aa * d;
        d = if d.abs() < TINY { TINY } else { d };
        c = 1.0 + aa / c;
        c = if c.abs() < TINY { TINY } else { c };
        d = 1.0 / d;
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

/// The regularised incomplete beta function I_x(a, b).
pub fn betainc_f64(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_bt = -ln_beta_f64(a, b) + a * x.ln() + b * (1.0 - x).ln();
    if x < (a + 1.0) / (a + b + 2.0) {
        ln_bt.exp() * betacf(a, b, x) / a
    } else {
        1.0 - ln_bt.exp() * betacf(b, a, 1.0 - x) / b
    }
}

/// Implicit reparameterisation gradients (dx/da, dx/db) of a Beta(a, b) sample x.
pub fn beta_sample_grads(a: f64, b: f64, x: f64) -> (f64, f64) {
    let ln_pdf = (a - 1.0) * x.ln() + (b - 1.0) * (1.0 - x).ln() - ln_beta_f64(a, b);
    let pdf = ln_pdf.exp();
    let d = |f: &dyn Fn(f64) -> f64, v: f64| {
        let h = 1e-5 * v.max(1e-3);
        (f(v + h) - f(v - h)) / (2.0 * h)
    };
    let dia = d(&|aa| betainc_f64(aa, b, x), a);
    let dib = d(&|bb| betainc_f64(a, bb, x), b);
    let guard = |g: f64| if g.is_finite() { g.clamp(-1e3, 1e3) } else { 0.0 };
    if !(pdf.is_finite() && pdf > 1e-300) {
        return (0.0, 0.0);
    }
    (guard(-dia / pdf), guard(-dib / pdf))
}

/// Forward: the pre-drawn samples; backward: implicit gradients.
struct BetaSample {
    x: Vec<f64>,
}

impl CustomOp2 for BetaSample {
    fn name(&self) -> &'static str {
        "beta-rsample"
    }

    fn cpu_fwd(
        &self,
        _s1: &CpuStorage,
        l1: &Layout,
        _s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() || l1.shape().elem_count() != self.x.len() {
            bail!("beta_rsample: a {:?} and b {:?} differ", l1.shape(), l2.shape());
        }
        let v = self.x.iter().map(|&v| v as f32).collect();
        Ok((CpuStorage::F32(v), l1.shape().clone()))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let av = a.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let bv = b.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let g = grad.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let (mut ga, mut gb) = (Vec::with_capacity(g.len()), Vec::with_capacity(g.len()));
        for k in 0..g.len() {
            let (da, db) = beta_sample_grads(av[k], bv[k], self.x[k]);
            ga.push((g[k] * da) as f32);
            gb.push((g[k] * db) as f32);
        }
        Ok((
            Some(Tensor::from_vec(ga, a.shape(), a.device())?),
            Some(Tensor::from_vec(gb, b.shape(), b.device())?),
        ))
    }
}

/// A reparameterised sample of Beta(a, b) (f32 tensors of equal shape), drawn from `rng`,
/// clamped to `[1e-6, 1 − 1e-6]`.
pub fn beta_rsample(a: &Tensor, b: &Tensor, rng: &mut impl Rng) -> Result<Tensor> {
    if a.dtype() != DType::F32 || b.dtype() != DType::F32 {
        bail!("beta_rsample: a and b must be f32");
    }
    let av = a.flatten_all()?.to_vec1::<f32>()?;
    let bv = b.flatten_all()?.to_vec1::<f32>()?;
    let mut x = Vec::with_capacity(av.len());
    for (&ak, &bk) in av.iter().zip(&bv) {
        let dist = rand_distr::Beta::new(f64::from(ak).max(1e-5), f64::from(bk).max(1e-5))
            .map_err(|e| candle_core::Error::msg(format!("beta_rsample: Beta({ak}, {bk}): {e}")))?;
        let v: f64 = dist.sample(rng);
        x.push(if v.is_finite() { v.clamp(1e-6, 1.0 - 1e-6) } else { 0.5 });
    }
    a.contiguous()?.apply_op2(&b.contiguous()?, BetaSample { x })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::SeedableRng;

    const XS: [f64; 9] = [1e-5, 0.01, 0.1, 0.5, 1.0, 2.0, 3.7, 10.0, 150.0];
    // References: mpmath at 30 digits.
    const LGAMMA: [f64; 9] = [
        11.512_919_692_895_824,
        4.599_479_878_042_022,
        2.252_712_651_734_205_5,
        0.572_364_942_924_700_4,
        0.0,
        0.0,
        1.428_072_326_665_388_3,
        12.801_827_480_081_467,
        600.009_470_555_327_4,
    ];
    const DIGAMMA: [f64; 9] = [
        -100_000.577_199_216,
        -100.560_885_457_869,
        -10.423_754_940_411_1,
        -1.963_510_026_021_42,
        -0.577_215_664_901_533,
        0.422_784_335_098_467,
        1.167_153_539_361_51,
        2.251_752_589_066_72,
        5.007_298_257_075_68,
    ];

    fn eval(f: fn(&Tensor) -> Result<Tensor>, dt: DType) -> Result<Vec<f64>> {
        let x = Tensor::new(&XS, &Device::Cpu)?.to_dtype(dt)?;
        f(&x)?.to_dtype(DType::F64)?.to_vec1::<f64>()
    }

    #[test]
    fn lgamma_and_digamma_match_known_values() -> Result<()> {
        for (dt, tol) in [(DType::F64, 1e-9), (DType::F32, 2e-5)] {
            let lg = eval(lgamma, dt)?;
            let dg = eval(digamma, dt)?;
            for k in 0..XS.len() {
                let rel = |got: f64, want: f64| (got - want).abs() / want.abs().max(1.0);
                assert!(
                    rel(lg[k], LGAMMA[k]) < tol,
                    "{dt:?} lgamma({}) = {} vs {}",
                    XS[k],
                    lg[k],
                    LGAMMA[k]
                );
                assert!(
                    rel(dg[k], DIGAMMA[k]) < tol,
                    "{dt:?} digamma({}) = {} vs {}",
                    XS[k],
                    dg[k],
                    DIGAMMA[k]
                );
                assert!((ln_gamma_f64(XS[k]) - LGAMMA[k]).abs() < 1e-9 * LGAMMA[k].abs().max(1.0));
            }
        }
        Ok(())
    }

    #[test]
    fn lgamma_gradient_is_digamma_and_digamma_gradient_is_trigamma() -> Result<()> {
        let x = Var::new(&[0.3f64, 1.0, 4.5], &Device::Cpu)?;
        let g = lgamma(x.as_tensor())?.sum_all()?.backward()?;
        let got = g.get(x.as_tensor()).expect("grad").to_vec1::<f64>()?;
        let want = digamma(x.as_tensor())?.to_vec1::<f64>()?;
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-9, "{got:?} vs {want:?}");
        }
        // trigamma(1) = π²/6.
        let one = Var::new(&[1.0f64], &Device::Cpu)?;
        let g = digamma(one.as_tensor())?.sum_all()?.backward()?;
        let t = g.get(one.as_tensor()).expect("grad").to_vec1::<f64>()?[0];
        assert!((t - std::f64::consts::PI.powi(2) / 6.0).abs() < 1e-9, "{t}");
        Ok(())
    }

    #[test]
    fn beta_kl_matches_closed_forms() -> Result<()> {
        let a = Tensor::new(&[1.0f64, 0.1, 3.0], &Device::Cpu)?;
        let b = Tensor::new(&[1.0f64, 0.1, 0.5], &Device::Cpu)?;
        let kl = beta_kl(&a, &b, 0.1, 0.1)?.to_vec1::<f64>()?;
        // KL(Beta(1,1) ‖ Beta(.1,.1)) = lnB(.1,.1) + 1.8ψ(1) − 1.8ψ(2) = lnB(.1,.1) − 1.8.
        let want = ln_beta_f64(0.1, 0.1) - 1.8;
        assert!((kl[0] - want).abs() < 1e-3, "{} vs {want}", kl[0]);
        assert!(kl[1].abs() < 1e-9, "KL(p ‖ p) = {}", kl[1]);
        // Direct f64 formula for the third.
        let (a1, b1, a0, b0) = (3.0f64, 0.5f64, 0.1f64, 0.1f64);
        let dg = |x: f64| {
            let t = Tensor::new(&[x], &Device::Cpu).expect("t");
            digamma(&t).expect("d").to_vec1::<f64>().expect("v")[0]
        };
        let e = 1e-5;
        let lb =
            |a: f64, b: f64| ln_gamma_f64(a + e) + ln_gamma_f64(b + e) - ln_gamma_f64(a + b + e);
        let w = lb(a0, b0) - lb(a1, b1)
            + (a1 - a0) * dg(a1 + e)
            + (b1 - b0) * dg(b1 + e)
            + (a0 - a1 + b0 - b1) * dg(a1 + b1 + e);
        assert!((kl[2] - w).abs() < 1e-9, "{} vs {w}", kl[2]);
        assert!(kl.iter().all(|&k| k > -1e-9));
        Ok(())
    }

    #[test]
    fn incomplete_beta_matches_known_values() {
        // I_x(1, b) = 1 − (1 − x)^b; I_x(a, 1) = x^a; I_.5(a, a) = .5.
        assert!((betainc_f64(1.0, 3.0, 0.3) - (1.0 - 0.7f64.powi(3))).abs() < 1e-12);
        assert!((betainc_f64(0.4, 1.0, 0.2) - 0.2f64.powf(0.4)).abs() < 1e-12);
        assert!((betainc_f64(0.1, 0.1, 0.5) - 0.5).abs() < 1e-12);
        assert!((betainc_f64(2.0, 2.0, 0.3) - 0.216).abs() < 1e-12);
        let arcsine = |x: f64| 2.0 / std::f64::consts::PI * x.sqrt().asin();
        for x in [0.01, 0.3, 0.8, 0.999] {
            assert!((betainc_f64(0.5, 0.5, x) - arcsine(x)).abs() < 1e-10, "x={x}");
        }
    }

    #[test]
    fn beta_sample_gradients_match_the_mean_gradient_on_average() -> Result<()> {
        // E[x] = a/(a+b), so E[dx/da] = b/(a+b)² and E[dx/db] = −a/(a+b)².
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let n = 4000;
        let a = Var::from_tensor(&Tensor::full(2.0f32, n, &Device::Cpu)?)?;
        let b = Var::from_tensor(&Tensor::full(0.7f32, n, &Device::Cpu)?)?;
        let x = beta_rsample(a.as_tensor(), b.as_tensor(), &mut rng)?;
        let mean = x.mean_all()?.to_scalar::<f32>()?;
        assert!((mean - 2.0 / 2.7).abs() < 0.02, "mean {mean}");
        let g = x.sum_all()?.backward()?;
        let ga = g.get(a.as_tensor()).expect("ga").mean_all()?.to_scalar::<f32>()?;
        let gb = g.get(b.as_tensor()).expect("gb").mean_all()?.to_scalar::<f32>()?;
        let (wa, wb) = (0.7 / 2.7f32.powi(2), -2.0 / 2.7f32.powi(2));
        assert!((ga - wa).abs() < 0.1 * wa.abs(), "dx/da {ga} vs {wa}");
        assert!((gb - wb).abs() < 0.1 * wb.abs(), "dx/db {gb} vs {wb}");
        Ok(())
    }
}
