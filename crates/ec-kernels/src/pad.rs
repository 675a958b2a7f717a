//! Replicate ("same") padding of the two spatial axes, forward and backward.
//!
//! DLP pads before every convolution with `padding_mode='replicate'`. candle's `pad_with_same`
//! builds each axis from `narrow` + `cat` (two copies per axis forward, a chain of narrow/add
//! backward); here it is one parallel pass over the planes each way.

use candle_core::{CpuStorage, CustomOp1, Error, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{f32_slice, with_f32};

/// Pads `x` by `p` on every side of the last two axes, repeating the border values.
///
/// # Shapes
/// - `x`: `[N, C, H, W]`
/// - returns `[N, C, H + 2p, W + 2p]`
pub fn pad_replicate(x: &Tensor, p: usize) -> Result<Tensor> {
    if p == 0 {
        return Ok(x.clone());
    }
    x.contiguous()?.apply_op1(PadReplicate { p })
}

/// The same computation with candle's `pad_with_same`.
pub fn pad_replicate_reference(x: &Tensor, p: usize) -> Result<Tensor> {
    x.pad_with_same(2, p, p)?.pad_with_same(3, p, p)
}

struct PadReplicate {
    p: usize,
}

fn dims(s: &Shape) -> Result<(usize, usize, usize)> {
    let (n, c, h, w) = s.dims4()?;
    if h == 0 || w == 0 {
        return Err(Error::Msg(format!("pad_replicate: empty spatial axes in {s:?}")));
    }
    Ok((n * c, h, w))
}

/// Source index of padded position `i` (clamped to the input).
#[inline]
fn src(i: usize, p: usize, n: usize) -> usize {
    i.saturating_sub(p).min(n - 1)
}

fn forward(x: &[f32], planes: usize, h: usize, w: usize, p: usize) -> Vec<f32> {
    let (hp, wp) = (h + 2 * p, w + 2 * p);
    let mut y = vec![0f32; planes * hp * wp];
    y.par_chunks_mut(hp * wp).zip(x.par_chunks(h * w)).for_each(|(yp, xp)| {
        for (i, row) in yp.chunks_exact_mut(wp).enumerate() {
            let s = &xp[src(i, p, h) * w..][..w];
            row[..p].fill(s[0]);
            row[p..p + w].copy_from_slice(s);
            row[p + w..].fill(s[w - 1]);
        }
    });
    y
}

fn backward(g: &[f32], planes: usize, h: usize, w: usize, p: usize) -> Vec<f32> {
    let (hp, wp) = (h + 2 * p, w + 2 * p);
    let mut dx = vec![0f32; planes * h * w];
    dx.par_chunks_mut(h * w).zip(g.par_chunks(hp * wp)).for_each(|(dp, gp)| {
        // Rows in order, so every element sums its contributions in a fixed order.
        for (i, grow) in gp.chunks_exact(wp).enumerate() {
            let d = &mut dp[src(i, p, h) * w..][..w];
            d[0] += grow[..p].iter().sum::<f32>();
            d.iter_mut().zip(&grow[p..p + w]).for_each(|(o, v)| *o += v);
            d[w - 1] += grow[p + w..].iter().sum::<f32>();
        }
    });
    dx
}

impl CustomOp1 for PadReplicate {
    fn name(&self) -> &'static str {
        "ec-pad-replicate"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (planes, h, w) = dims(l.shape())?;
        let (n, c, _, _) = l.shape().dims4()?;
        let y = forward(f32_slice(s, l, "pad_replicate x")?, planes, h, w, self.p);
        Ok((CpuStorage::F32(y), Shape::from((n, c, h + 2 * self.p, w + 2 * self.p))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (planes, h, w) = dims(x.shape())?;
        let dx =
            with_f32(grad, "pad_replicate gradient", |g| Ok(backward(g, planes, h, w, self.p)))?;
        Ok(Some(Tensor::from_vec(dx, x.shape(), x.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close, grads_of, uniform};

    #[test]
    fn matches_pad_with_same_in_values_and_gradients() -> Result<()> {
        // Padding wider than the input (every padded position reads a corner), one pixel wide.
        for (dims, p) in
            [([2, 3, 5, 7], 1), ([1, 2, 4, 4], 3), ([2, 1, 1, 3], 2), ([1, 1, 6, 1], 1)]
        {
            let x = uniform(&dims, 1)?;
            let r = uniform(&[dims[0], dims[1], dims[2] + 2 * p, dims[3] + 2 * p], 2)?;
            let (y, g) = grads_of(&x, |x| pad_replicate(x, p), &r)?;
            let (yr, gr) = grads_of(&x, |x| pad_replicate_reference(x, p), &r)?;
            assert_close(&y, &yr, 0.0, &format!("{dims:?} p {p}: values"))?;
            assert_close(&g, &gr, 1e-6, &format!("{dims:?} p {p}: gradient"))?;
        }
        Ok(())
    }
}
