//! Helpers of the kernel tests.

use candle_core::{Device, Result, Tensor, Var};
use rand::{Rng, SeedableRng};

/// A seeded tensor with entries uniform in [−1, 1).
pub(crate) fn uniform(dims: &[usize], seed: u64) -> Result<Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = dims.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    Tensor::from_vec(v, dims, &Device::Cpu)
}

/// `f(x)` and the gradient of `sum(f(x) ⊙ w)` with respect to `x`.
pub(crate) fn grads_of(
    x: &Tensor,
    f: impl Fn(&Tensor) -> Result<Tensor>,
    w: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let v = Var::from_tensor(x)?;
    let y = f(v.as_tensor())?;
    let grads = (&y * w)?.sum_all()?.backward()?;
    let g = grads.get(v.as_tensor()).expect("gradient reaches the input").clone();
    Ok((y, g))
}

/// Asserts `|a − b| ≤ tol · (1 + |b|)` element-wise.
pub(crate) fn assert_close(a: &Tensor, b: &Tensor, tol: f32, what: &str) -> Result<()> {
    assert_eq!(a.dims(), b.dims(), "{what}: shapes");
    let a = a.flatten_all()?.to_vec1::<f32>()?;
    let b = b.flatten_all()?.to_vec1::<f32>()?;
    let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs() / (1.0 + y.abs())).fold(0f32, f32::max);
    assert!(worst <= tol, "{what}: worst relative difference {worst:e} > {tol:e}");
    assert!(a.iter().any(|v| *v != 0.0) || b.iter().all(|v| *v == 0.0), "{what}: all zero");
    Ok(())
}
