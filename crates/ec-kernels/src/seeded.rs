//! A `VarMap`-backed VarBuilder whose random initialisation is reproducible.
//!
//! candle's CPU device cannot be seeded (`Device::set_seed` fails on CPU), so
//! `VarBuilder::from_varmap` gives a different network on every run. This backend honours the
//! same `Init` hints but draws each new variable from a ChaCha8 stream keyed by the seed and
//! the variable's full path: the values do not depend on the order in which layers are built,
//! and the same seed gives the same bits on every machine.

use candle_core::{DType, Device, Result, Shape, Tensor, Var, bail};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A VarBuilder that creates missing variables in `varmap` (so they train and save like any
/// `VarMap` Var), initialised reproducibly from `seed`. Variables already in `varmap` are
/// returned as they are.
pub fn seeded_var_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededVarMap { varmap: varmap.clone(), seed }),
        dtype,
        device.clone(),
    )
}

struct SeededVarMap {
    varmap: VarMap,
    seed: u64,
}

/// FNV-1a of the path, mixed with the seed by SplitMix64's finaliser.
fn stream_seed(seed: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for byte in name.bytes() {
        h = (h ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3);
    }
    let mut z = seed ^ h;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Draws the values of one variable as `init` prescribes (the same distributions as
/// `candle_nn::Init::var`).
fn sample(init: Init, shape: &Shape, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let n = shape.elem_count();
    let uniform = |lo: f64, up: f64, rng: &mut ChaCha8Rng| -> Vec<f64> {
        (0..n).map(|_| lo + (up - lo) * rng.random::<f64>()).collect()
    };
    let normal = |mean: f64, std: f64, rng: &mut ChaCha8Rng| -> Vec<f64> {
        // Box–Muller, both outputs used.
        let mut out = Vec::with_capacity(n + 1);
        while out.len() < n {
            let u1 = 1.0 - rng.random::<f64>(); // (0, 1]
            let u2 = rng.random::<f64>();
            let r = (-2.0 * u1.ln()).sqrt();
            let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
            out.push(mean + std * r * c);
            out.push(mean + std * r * s);
        }
        out.truncate(n);
        out
    };
    match init {
        Init::Const(v) => vec![v; n],
        Init::Uniform { lo, up } => uniform(lo, up, rng),
        Init::Randn { mean, stdev } => normal(mean, stdev, rng),
        Init::Kaiming { dist, fan, non_linearity } => {
            let fan = fan.for_shape(shape);
            let std = non_linearity.gain() / (fan as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(-bound, bound, rng)
                }
                NormalOrUniform::Normal => normal(0.0, std, rng),
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let Ok(mut vars) = self.varmap.data().lock() else {
            bail!("VarMap lock poisoned while creating {name}");
        };
        if let Some(var) = vars.get(name) {
            if var.shape() != &s {
                bail!("shape mismatch on {name}: requested {s:?}, stored {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(self.seed, name));
        let values = sample(h, &s, &mut rng);
        let tensor = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&tensor)?;
        let out = var.as_tensor().clone();
        vars.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _dev: &Device) -> Result<Tensor> {
        let Ok(vars) = self.varmap.data().lock() else {
            bail!("VarMap lock poisoned while reading {name}");
        };
        match vars.get(name) {
            Some(var) => var.as_tensor().to_dtype(dtype),
            None => bail!("cannot find {name} in the VarMap (get_unchecked creates nothing)"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.data().lock().map(|vars| vars.contains_key(name)).unwrap_or(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn draw(seed: u64, name: &str, init: Init) -> Result<Vec<f32>> {
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, seed, DType::F32, &Device::Cpu);
        vb.get_with_hints(4000, name, init)?.to_vec1::<f32>()
    }

    #[test]
    fn same_seed_same_values_other_seed_or_name_other_values() -> Result<()> {
        let init = Init::Randn { mean: 0.0, stdev: 1.0 };
        assert_eq!(draw(7, "a.weight", init)?, draw(7, "a.weight", init)?);
        assert_ne!(draw(7, "a.weight", init)?, draw(8, "a.weight", init)?);
        assert_ne!(draw(7, "a.weight", init)?, draw(7, "b.weight", init)?);
        Ok(())
    }

    #[test]
    fn distributions_follow_the_hints() -> Result<()> {
        let stats = |v: &[f32]| {
            let n = v.len() as f64;
            let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
            let var = v.iter().map(|&x| (f64::from(x) - mean).powi(2)).sum::<f64>() / n;
            (mean, var.sqrt())
        };
        let normal = draw(1, "n", Init::Randn { mean: 0.5, stdev: 0.02 })?;
        let (m, s) = stats(&normal);
        assert!((m - 0.5).abs() < 0.002 && (s - 0.02).abs() < 0.002, "N(0.5, 0.02): {m} {s}");

        let uniform = draw(1, "u", Init::Uniform { lo: -0.25, up: 0.25 })?;
        assert!(uniform.iter().all(|x| (-0.25..0.25).contains(x)));
        let (m, s) = stats(&uniform);
        // U(−b, b) has std b/√3.
        assert!(m.abs() < 0.01 && (s - 0.25 / 3f64.sqrt()).abs() < 0.005, "U: {m} {s}");

        assert!(draw(1, "z", Init::Const(0.0))?.iter().all(|&x| x == 0.0));
        Ok(())
    }

    #[test]
    fn existing_variables_are_returned_not_recreated() -> Result<()> {
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu);
        let first = vb.get_with_hints((2, 3), "w", Init::Randn { mean: 0.0, stdev: 1.0 })?;
        let again = vb.get_with_hints((2, 3), "w", Init::Const(0.0))?;
        assert_eq!(first.to_vec2::<f32>()?, again.to_vec2::<f32>()?);
        assert!(vb.get_with_hints((3, 2), "w", Init::Const(0.0)).is_err());
        assert_eq!(varmap.all_vars().len(), 1);
        Ok(())
    }
}
