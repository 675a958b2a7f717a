//! Differentiable separable bilinear resampling (dlp-spec §5.1, §7, §13).
//!
//! DLP's spatial transformers are axis-aligned (scale + translate), so `grid_sample` reduces
//! to a separable map: output row `i` reads input row coordinate `src_y(i) = a_y·i + b_y` and
//! output column `j` reads input column `src_x(j) = a_x·j + b_x` (both in input pixels), with
//! bilinear weights and zero padding (or clamping to the border, for the ×2 upsampling of the
//! decoders). The op takes the affine coefficients `[a_y, b_y, a_x, b_x]` of every output
//! item and returns gradients for both the input values and the coefficients; the conversions
//! from particle position/scale to coefficients are ordinary (differentiable) candle ops on
//! tiny tensors.
//!
//! Bilinear weights follow `grid_sample`: `y0 = floor(src)`, `f = src − y0`, weights `1 − f`
//! and `f` for rows `y0` and `y0 + 1`; the derivative with respect to `src` is the difference
//! of the two neighbours (the right derivative at integer coordinates, as PyTorch).

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

/// What lies outside the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Edge {
    /// Zeros (`grid_sample`'s default padding); coefficients get gradients.
    Zeros,
    /// Coordinates are clamped to `[0, n − 1]` (PyTorch's bilinear `Upsample` with
    /// `align_corners=False`); a clamped coordinate has no gradient.
    Border,
}

/// The op: output `n` reads input item `n / group` (one image feeds `group` glimpses).
#[derive(Debug, Clone, Copy)]
struct Resample {
    out_h: usize,
    out_w: usize,
    group: usize,
    edge: Edge,
}

/// Interpolation taps of one output coordinate. `idx` indexes a zero-padded line (`line[k]` is
/// input `k − 1`), so `idx` and `idx + 1` are always valid for a padded line of length `n + 2`.
#[derive(Debug, Clone, Copy, Default)]
struct Tap<T> {
    idx: usize,
    w0: T,
    w1: T,
    /// d w·line / d src: `d0·line[idx] + d1·line[idx + 1]`.
    d0: T,
    d1: T,
}

/// Float arithmetic the kernels need, for f32 (training) and f64 (gradient checks).
trait Real:
    Copy
    + Send
    + Sync
    + Default
    + PartialEq
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::AddAssign
    + candle_core::WithDType
{
    fn of(v: f64) -> Self;
    fn f64(self) -> f64;
}
impl Real for f32 {
    fn of(v: f64) -> Self {
        v as f32
    }
    fn f64(self) -> f64 {
        f64::from(self)
    }
}
impl Real for f64 {
    fn of(v: f64) -> Self {
        v
    }
    fn f64(self) -> f64 {
        self
    }
}

fn tap<T: Real>(src: f64, n: usize, edge: Edge) -> Tap<T> {
    let (s, clamped) = match edge {
        Edge::Zeros => (src, false),
        Edge::Border => {
            let c = src.clamp(0.0, (n - 1) as f64);
            (c, c != src)
        }
    };
    if !s.is_finite() {
        return Tap::default();
    }
    let x0 = s.floor();
    let f = s - x0;
    let n = n as f64;
    let in0 = x0 >= 0.0 && x0 < n;
    let in1 = x0 + 1.0 >= 0.0 && x0 + 1.0 < n;
    if !in0 && !in1 {
        return Tap::default();
    }
    let one = |b: bool, v: f64| if b { T::of(v) } else { T::default() };
    Tap {
        idx: (x0 + 1.0) as usize,
        w0: one(in0, 1.0 - f),
        w1: one(in1, f),
        d0: one(in0 && !clamped, -1.0),
        d1: one(in1 && !clamped, 1.0),
    }
}

fn taps<T: Real>(a: f64, b: f64, len: usize, n: usize, edge: Edge) -> Vec<Tap<T>> {
    (0..len).map(|i| tap(a * i as f64 + b, n, edge)).collect()
}

fn is_zero<T: Real>(t: &Tap<T>) -> bool {
    t.w0 == T::default() && t.w1 == T::default() && t.d0 == T::default() && t.d1 == T::default()
}

/// `out[k] = w0·a[k] + w1·b[k]` over padded lines (vectorised).
#[inline]
fn blend<T: Real>(out: &mut [T], a: &[T], w0: T, b: &[T], w1: T) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = w0 * x + w1 * y;
    }
}

/// Copies input row `r` (if it exists) into the interior of a padded line.
#[inline]
fn load_row<T: Real>(line: &mut [T], img: &[T], r: Option<usize>, w: usize) {
    match r {
        Some(r) => line[1..=w].copy_from_slice(&img[r * w..(r + 1) * w]),
        None => line.fill(T::default()),
    }
}

/// Row index `idx − 1 + k` of a tap, if inside the input.
#[inline]
fn row(t: usize, k: usize, h: usize) -> Option<usize> {
    let r = (t + k).checked_sub(1)?;
    (r < h).then_some(r)
}

struct Dims {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
}

impl Resample {
    fn dims(&self, l1: &Layout, l2: &Layout) -> Result<Dims> {
        let (ni, c, h, w) = l1.shape().dims4()?;
        let (n, four) = l2.shape().dims2()?;
        if four != 4 || n != ni * self.group || h == 0 || w == 0 {
            bail!(
                "resample: input {:?}, affine {:?}, group {}: affine must be [input·group, 4]",
                l1.shape(),
                l2.shape(),
                self.group
            );
        }
        Ok(Dims { n, c, h, w, oh: self.out_h, ow: self.out_w })
    }

    fn fwd<T: Real>(&self, img: &[T], aff: &[T], d: &Dims) -> Vec<T> {
        let mut out = vec![T::default(); d.n * d.c * d.oh * d.ow];
        out.par_chunks_mut(d.oh * d.ow).enumerate().for_each(|(k, o)| {
            let (n, c) = (k / d.c, k % d.c);
            let a = &aff[4 * n..4 * n + 4];
            let ty: Vec<Tap<T>> = taps(a[0].f64(), a[1].f64(), d.oh, d.h, self.edge);
            let tx: Vec<Tap<T>> = taps(a[2].f64(), a[3].f64(), d.ow, d.w, self.edge);
            let src = &img[((n / self.group) * d.c + c) * d.h * d.w..][..d.h * d.w];
            let (mut r0, mut r1, mut tp) = (
                vec![T::default(); d.w + 2],
                vec![T::default(); d.w + 2],
                vec![T::default(); d.w + 2],
            );
            for (i, t) in ty.iter().enumerate() {
                if t.w0 == T::default() && t.w1 == T::default() {
                    continue; // the row stays zero
                }
                load_row(&mut r0, src, row(t.idx, 0, d.h), d.w);
                load_row(&mut r1, src, row(t.idx, 1, d.h), d.w);
                blend(&mut tp, &r0, t.w0, &r1, t.w1);
                for (o, x) in o[i * d.ow..(i + 1) * d.ow].iter_mut().zip(&tx) {
                    *o = x.w0 * tp[x.idx] + x.w1 * tp[x.idx + 1];
                }
            }
        });
        out
    }

    /// Gradients for the input and the affine coefficients.
    fn bwd<T: Real>(&self, img: &[T], aff: &[T], g: &[T], d: &Dims) -> (Vec<T>, Vec<T>) {
        let plane = d.oh * d.ow;
        let ni = d.n / self.group;
        // Input gradient: one task per input plane, looping over the outputs that read it.
        let mut gx = vec![T::default(); ni * d.c * d.h * d.w];
        gx.par_chunks_mut(d.h * d.w).enumerate().for_each(|(k, gxp)| {
            let (b, c) = (k / d.c, k % d.c);
            let mut line = vec![T::default(); d.w + 2];
            for n in b * self.group..(b + 1) * self.group {
                let a = &aff[4 * n..4 * n + 4];
                let ty: Vec<Tap<T>> = taps(a[0].f64(), a[1].f64(), d.oh, d.h, self.edge);
                let tx: Vec<Tap<T>> = taps(a[2].f64(), a[3].f64(), d.ow, d.w, self.edge);
                let gp = &g[(n * d.c + c) * plane..][..plane];
                for (i, t) in ty.iter().enumerate() {
                    if t.w0 == T::default() && t.w1 == T::default() {
                        continue;
                    }
                    line.fill(T::default());
                    for (&gv, x) in gp[i * d.ow..(i + 1) * d.ow].iter().zip(&tx) {
                        line[x.idx] += x.w0 * gv;
                        line[x.idx + 1] += x.w1 * gv;
                    }
                    for (kk, w) in [(0, t.w0), (1, t.w1)] {
                        if let Some(r) = row(t.idx, kk, d.h) {
                            for (o, &l) in gxp[r * d.w..(r + 1) * d.w].iter_mut().zip(&line[1..]) {
                                *o += w * l;
                            }
                        }
                    }
                }
            }
        });
        // Coefficient gradients: one task per output plane, then summed over channels.
        let partial: Vec<[f64; 4]> = (0..d.n * d.c)
            .into_par_iter()
            .map(|k| {
                let (n, c) = (k / d.c, k % d.c);
                let a = &aff[4 * n..4 * n + 4];
                let ty: Vec<Tap<T>> = taps(a[0].f64(), a[1].f64(), d.oh, d.h, self.edge);
                let tx: Vec<Tap<T>> = taps(a[2].f64(), a[3].f64(), d.ow, d.w, self.edge);
                let src = &img[((n / self.group) * d.c + c) * d.h * d.w..][..d.h * d.w];
                let gp = &g[k * plane..][..plane];
                let (mut r0, mut r1, mut tp) = (
                    vec![T::default(); d.w + 2],
                    vec![T::default(); d.w + 2],
                    vec![T::default(); d.w + 2],
                );
                let mut acc = [0f64; 4];
                for (i, t) in ty.iter().enumerate() {
                    if is_zero(t) {
                        continue;
                    }
                    load_row(&mut r0, src, row(t.idx, 0, d.h), d.w);
                    load_row(&mut r1, src, row(t.idx, 1, d.h), d.w);
                    blend(&mut tp, &r0, t.w0, &r1, t.w1);
                    let (mut gy, mut gxs) = (T::default(), T::default());
                    let grow = &gp[i * d.ow..(i + 1) * d.ow];
                    for (j, (&gv, x)) in grow.iter().zip(&tx).enumerate() {
                        // d out / d src_x(j) on the row-interpolated line.
                        let dx = (x.d0 * tp[x.idx] + x.d1 * tp[x.idx + 1]) * gv;
                        gxs += dx;
                        acc[2] += dx.f64() * j as f64;
                        // d out / d src_y(i): column-interpolate both rows.
                        let c0 = x.w0 * r0[x.idx] + x.w1 * r0[x.idx + 1];
                        let c1 = x.w0 * r1[x.idx] + x.w1 * r1[x.idx + 1];
                        gy += (t.d0 * c0 + t.d1 * c1) * gv;
                    }
                    acc[0] += gy.f64() * i as f64;
                    acc[1] += gy.f64();
                    acc[3] += gxs.f64();
                }
                acc
            })
            .collect();
        let mut ga = vec![T::default(); d.n * 4];
        for (k, p) in partial.iter().enumerate() {
            let n = k / d.c;
            for q in 0..4 {
                ga[4 * n + q] += T::of(p[q]);
            }
        }
        (gx, ga)
    }
}

fn slice<'a, T: candle_core::WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    let Some((a, b)) = l.contiguous_offsets() else { bail!("resample: inputs must be contiguous") };
    Ok(&s.as_slice::<T>()?[a..b])
}

impl CustomOp2 for Resample {
    fn name(&self) -> &'static str {
        "separable-bilinear-resample"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = self.dims(l1, l2)?;
        let shape = Shape::from((d.n, d.c, d.oh, d.ow));
        let out = match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                CpuStorage::F32(self.fwd(slice::<f32>(s1, l1)?, slice::<f32>(s2, l2)?, &d))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                CpuStorage::F64(self.fwd(slice::<f64>(s1, l1)?, slice::<f64>(s2, l2)?, &d))
            }
            _ => bail!("resample: input and affine must both be f32 or both f64"),
        };
        Ok((out, shape))
    }

    fn bwd(
        &self,
        img: &Tensor,
        aff: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let d = {
            let (ni, c, h, w) = img.dims4()?;
            Dims { n: ni * self.group, c, h, w, oh: self.out_h, ow: self.out_w }
        };
        let dev = img.device();
        match img.dtype() {
            candle_core::DType::F32 => {
                let (gx, ga) = self.bwd(
                    &img.flatten_all()?.to_vec1::<f32>()?,
                    &aff.flatten_all()?.to_vec1::<f32>()?,
                    &grad.flatten_all()?.to_vec1::<f32>()?,
                    &d,
                );
                Ok((
                    Some(Tensor::from_vec(gx, img.shape(), dev)?),
                    Some(Tensor::from_vec(ga, aff.shape(), dev)?),
                ))
            }
            candle_core::DType::F64 => {
                let (gx, ga) = self.bwd(
                    &img.flatten_all()?.to_vec1::<f64>()?,
                    &aff.flatten_all()?.to_vec1::<f64>()?,
                    &grad.flatten_all()?.to_vec1::<f64>()?,
                    &d,
                );
                Ok((
                    Some(Tensor::from_vec(gx, img.shape(), dev)?),
                    Some(Tensor::from_vec(ga, aff.shape(), dev)?),
                ))
            }
            dt => bail!("resample: unsupported dtype {dt:?}"),
        }
    }
}

/// Resamples every item of `x` `[N/group, C, H, W]` to `[N, C, out_h, out_w]`, output `n`
/// reading item `n / group` at row `a_y·i + b_y` and column `a_x·j + b_x`, with
/// `affine[n] = [a_y, b_y, a_x, b_x]` (`[N, 4]`, input pixels per output pixel).
pub fn resample(
    x: &Tensor,
    affine: &Tensor,
    out_h: usize,
    out_w: usize,
    group: usize,
    edge: Edge,
) -> Result<Tensor> {
    if group == 0 || out_h == 0 || out_w == 0 {
        bail!("resample: group and output size must be ≥ 1");
    }
    x.contiguous()?.apply_op2(&affine.contiguous()?, Resample { out_h, out_w, group, edge })
}

/// Glimpses (forward spatial transform, §5.1): crops of `img` `[B, C, H, W]` at positions
/// `pos` `[B, M, 2]` (row, col in [-1, 1], align_corners) with window sizes `scale`
/// `[B, M, 2]` (fraction of the image side, (row, col)), each resampled to `S×S`.
///
/// # Shapes
/// returns `[B, M, C, S, S]`
pub fn glimpse(img: &Tensor, pos: &Tensor, scale: &Tensor, s: usize) -> Result<Tensor> {
    let (b, c, h, w) = img.dims4()?;
    let (_, m, _) = pos.dims3()?;
    let k = |n: usize| (n - 1) as f64;
    // src_y(i) = ((s_y·(−1 + 2i/(S−1)) + p_y) + 1)/2·(H−1).
    let (py, px) = (pos.narrow(2, 0, 1)?, pos.narrow(2, 1, 1)?);
    let (sy, sx) = (scale.narrow(2, 0, 1)?, scale.narrow(2, 1, 1)?);
    let ay = (&sy * (k(h) / k(s)))?;
    let by = (((&py - &sy)? + 1.0)? * (k(h) / 2.0))?;
    let ax = (&sx * (k(w) / k(s)))?;
    let bx = (((&px - &sx)? + 1.0)? * (k(w) / 2.0))?;
    let aff = Tensor::cat(&[ay, by, ax, bx], 2)?.reshape((b * m, 4))?; // [B·M, 4]
    resample(img, &aff, s, s, m, Edge::Zeros)?.reshape((b, m, c, s, s))
}

/// Pasting (inverse spatial transform, §7.1): each patch `[B, M, C, S, S]` is placed on an
/// `H×W` canvas at `pos` with size `scale` (the inverse of [`glimpse`], theta
/// `[[1/s, −p/s]]`, `s + 1e-9` as the original).
///
/// # Shapes
/// returns `[B, M, C, H, W]`
pub fn paste(patch: &Tensor, pos: &Tensor, scale: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, m, c, s, s2) = patch.dims5()?;
    if s != s2 {
        bail!("paste: patches must be square, got {s}×{s2}");
    }
    let k = |n: usize| (n - 1) as f64;
    // src_y(i) = (((−1 + 2i/(H−1)) − p)/s + 1)/2·(S−1).
    let (py, px) = (pos.narrow(2, 0, 1)?, pos.narrow(2, 1, 1)?);
    let (sy, sx) = ((scale.narrow(2, 0, 1)? + 1e-9)?, (scale.narrow(2, 1, 1)? + 1e-9)?);
    let ay = (sy.recip()? * (k(s) / k(h)))?;
    let by = ((1.0 - ((&py + 1.0)? / &sy)?)? * (k(s) / 2.0))?;
    let ax = (sx.recip()? * (k(s) / k(w)))?;
    let bx = ((1.0 - ((&px + 1.0)? / &sx)?)? * (k(s) / 2.0))?;
    let aff = Tensor::cat(&[ay, by, ax, bx], 2)?.reshape((b * m, 4))?;
    resample(&patch.reshape((b * m, c, s, s))?, &aff, h, w, 1, Edge::Zeros)?
        .reshape((b, m, c, h, w))
}

/// ×2 bilinear upsampling with `align_corners=False` (PyTorch's `nn.Upsample`), which candle's
/// `upsample_bilinear2d` cannot differentiate.
///
/// # Shapes
/// `[N, C, H, W]` → `[N, C, 2H, 2W]`
pub fn upsample2x(x: &Tensor) -> Result<Tensor> {
    let (n, _, h, w) = x.dims4()?;
    // src = (i + 0.5)/2 − 0.5, clamped to the border.
    let row = Tensor::new(&[0.5f64, -0.25, 0.5, -0.25], x.device())?.to_dtype(x.dtype())?;
    let aff = row.unsqueeze(0)?.repeat((n, 1))?;
    resample(x, &aff, 2 * h, 2 * w, 1, Edge::Border)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rand_tensor(shape: &[usize], lo: f64, hi: f64, seed: u64, dt: DType) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| lo + (hi - lo) * rng.random::<f64>()).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("t").to_dtype(dt).expect("dt")
    }

    /// Direct (non-separable) bilinear sampling: four corners per output pixel, zero padding.
    fn direct(
        x: &[f64],
        dims: [usize; 4],
        aff: &[f64],
        oh: usize,
        ow: usize,
        group: usize,
    ) -> Vec<f64> {
        let [ni, c, h, w] = dims;
        let n = ni * group;
        let mut out = vec![0.0; n * c * oh * ow];
        let at = |b: usize, ch: usize, y: i64, xx: i64| {
            if y < 0 || xx < 0 || y >= h as i64 || xx >= w as i64 {
                0.0
            } else {
                x[((b * c + ch) * h + y as usize) * w + xx as usize]
            }
        };
        for k in 0..n {
            for ch in 0..c {
                for i in 0..oh {
                    for j in 0..ow {
                        let sy = aff[4 * k] * i as f64 + aff[4 * k + 1];
                        let sx = aff[4 * k + 2] * j as f64 + aff[4 * k + 3];
                        let (y0, x0) = (sy.floor(), sx.floor());
                        let (fy, fx) = (sy - y0, sx - x0);
                        let (y0, x0) = (y0 as i64, x0 as i64);
                        let b = k / group;
                        out[((k * c + ch) * oh + i) * ow + j] =
                            (1.0 - fy) * (1.0 - fx) * at(b, ch, y0, x0)
                                + (1.0 - fy) * fx * at(b, ch, y0, x0 + 1)
                                + fy * (1.0 - fx) * at(b, ch, y0 + 1, x0)
                                + fy * fx * at(b, ch, y0 + 1, x0 + 1);
                    }
                }
            }
        }
        out
    }

    #[test]
    fn separable_equals_direct_bilinear() -> Result<()> {
        let x = rand_tensor(&[2, 3, 9, 11], 0.0, 1.0, 1, DType::F64);
        // Scales and shifts that reach outside the image on every side.
        let aff = Tensor::new(
            &[
                [0.7f64, -1.3, 0.45, 2.2],
                [1.9, -3.0, 1.1, -0.6],
                [0.31, 6.5, 0.8, 8.7],
                [0.25, 0.0, 1.0, 0.0],
                [0.5, 4.25, -0.6, 10.1],
                [2.5, -12.0, 2.5, -14.0],
            ],
            &Device::Cpu,
        )?;
        let got = resample(&x, &aff, 7, 8, 3, Edge::Zeros)?.flatten_all()?.to_vec1::<f64>()?;
        let want = direct(
            &x.flatten_all()?.to_vec1::<f64>()?,
            [2, 3, 9, 11],
            &aff.flatten_all()?.to_vec1::<f64>()?,
            7,
            8,
            3,
        );
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-12, "{g} vs {w}");
        }
        // f32 agrees with f64.
        let got32 =
            resample(&x.to_dtype(DType::F32)?, &aff.to_dtype(DType::F32)?, 7, 8, 3, Edge::Zeros)?
                .flatten_all()?
                .to_vec1::<f32>()?;
        for (g, w) in got32.iter().zip(&want) {
            assert!((f64::from(*g) - w).abs() < 1e-5, "{g} vs {w}");
        }
        Ok(())
    }

    /// Central finite differences of `sum(out · r)` against the analytic gradients.
    #[test]
    fn gradients_match_finite_differences() -> Result<()> {
        for edge in [Edge::Zeros, Edge::Border] {
            let x = Var::from_tensor(&rand_tensor(&[2, 2, 6, 7], 0.0, 1.0, 2, DType::F64))?;
            // Non-integer sources so the loss is smooth around the evaluation point.
            let aff = Var::from_tensor(&Tensor::new(
                &[
                    [0.73f64, -1.37, 0.41, 2.23],
                    [1.13, -0.61, 0.87, 0.19],
                    [0.53, 3.31, 1.29, -2.07],
                    [0.37, 0.29, 0.61, 4.43],
                ],
                &Device::Cpu,
            )?)?;
            let r = rand_tensor(&[4, 2, 5, 4], -1.0, 1.0, 3, DType::F64);
            let loss = |x: &Tensor, a: &Tensor| -> Result<f64> {
                (resample(x, a, 5, 4, 2, edge)? * &r)?.sum_all()?.to_scalar::<f64>()
            };
            let grads = (resample(x.as_tensor(), aff.as_tensor(), 5, 4, 2, edge)? * &r)?
                .sum_all()?
                .backward()?;
            for var in [&x, &aff] {
                let g =
                    grads.get(var.as_tensor()).expect("grad").flatten_all()?.to_vec1::<f64>()?;
                let base = var.as_tensor().flatten_all()?.to_vec1::<f64>()?;
                for k in 0..base.len() {
                    let h = 1e-6;
                    let mut p = base.clone();
                    p[k] += h;
                    let mut q = base.clone();
                    q[k] -= h;
                    let tp = Tensor::from_vec(p, var.shape(), &Device::Cpu)?;
                    let tq = Tensor::from_vec(q, var.shape(), &Device::Cpu)?;
                    let fd = if std::ptr::eq(var, &x) {
                        (loss(&tp, aff.as_tensor())? - loss(&tq, aff.as_tensor())?) / (2.0 * h)
                    } else {
                        (loss(x.as_tensor(), &tp)? - loss(x.as_tensor(), &tq)?) / (2.0 * h)
                    };
                    assert!(
                        (fd - g[k]).abs() < 1e-6 * (1.0 + fd.abs()),
                        "{edge:?} k={k}: fd {fd} vs {}",
                        g[k]
                    );
                }
            }
        }
        Ok(())
    }

    #[test]
    fn glimpse_and_paste_follow_the_align_corners_convention() -> Result<()> {
        // A single bright pixel at (row 10, col 40) of a 64×64 image.
        let mut img = vec![0f32; 64 * 64];
        img[10 * 64 + 40] = 1.0;
        let img = Tensor::from_vec(img, (1, 1, 64, 64), &Device::Cpu)?;
        let to_u = |px: f64| (px / 63.0 * 2.0 - 1.0) as f32;
        let pos = Tensor::new(&[[[to_u(10.0), to_u(40.0)]]], &Device::Cpu)?;
        // S=17 with scale 16/63 samples exactly one input pixel per output pixel: the bright
        // pixel lands at the glimpse centre.
        let scale = Tensor::new(&[[[16f32 / 63.0, 16.0 / 63.0]]], &Device::Cpu)?;
        let g = glimpse(&img, &pos, &scale, 17)?.flatten_all()?.to_vec1::<f32>()?;
        assert!((g[8 * 17 + 8] - 1.0).abs() < 1e-5, "centre {}", g[8 * 17 + 8]);
        assert!((g.iter().sum::<f32>() - 1.0).abs() < 1e-4);
        // Pasting the glimpse back restores the pixel.
        let patch = Tensor::from_vec(g, (1, 1, 1, 17, 17), &Device::Cpu)?;
        let back = paste(&patch, &pos, &scale, 64, 64)?.flatten_all()?.to_vec1::<f32>()?;
        assert!((back[10 * 64 + 40] - 1.0).abs() < 1e-4, "{}", back[10 * 64 + 40]);
        assert!((back.iter().sum::<f32>() - 1.0).abs() < 1e-3);
        Ok(())
    }

    #[test]
    fn upsample_matches_pytorch_align_corners_false() -> Result<()> {
        let x = Tensor::new(&[[[[1f32, 2.0], [3.0, 4.0]]]], &Device::Cpu)?;
        let y = upsample2x(&x)?.flatten_all()?.to_vec1::<f32>()?;
        // torch.nn.Upsample(scale_factor=2, mode='bilinear', align_corners=False)
        let want = [
            1.0, 1.25, 1.75, 2.0, 1.5, 1.75, 2.25, 2.5, 2.5, 2.75, 3.25, 3.5, 3.0, 3.25, 3.75, 4.0,
        ];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
        Ok(())
    }
}
