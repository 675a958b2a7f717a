//! Decoding exported particle vectors back into images (dlp-spec §12 in reverse): what the
//! EC-Diffuser imagination strips show. The particle vector is the one [`Dlp::encode`]
//! produces, `[z (2), z_scale logit (2), z_depth (1), z_f (n), obj_on (1)]`; the background
//! latent is not part of it (EC-Diffuser drops it), so the caller gives a background image,
//! e.g. the `bg` of a deterministic forward pass of a real frame.

use crate::model::Dlp;
use candle_core::{Result, Tensor};

/// Decodes particles `[B, m, 6 + n]` over `bg` `[B, 3, H, W]` into images `[B, 3, H, W]`
/// (values in [0, 1] up to the compositing's rounding). `m` is the model's M, or fewer (a
/// policy that keeps only its top-K particles).
///
/// # Shapes
/// `particles` `[B, M, 6 + n]`, `bg` `[B, 3, H, W]` → `[B, 3, H, W]`
pub fn decode_particles(model: &Dlp, particles: &Tensor, bg: &Tensor) -> Result<Tensor> {
    let (b, m, d) = particles.dims3()?;
    let n = model.cfg.features_dim;
    if d != 6 + n || m == 0 || m > model.cfg.n_kp_enc {
        candle_core::bail!(
            "decode_particles: particles are [{b}, {m}, {d}], the model's are [B, ≤ {}, {}]",
            model.cfg.n_kp_enc,
            6 + n
        );
    }
    let z = particles.narrow(2, 0, 2)?; // [B, M, 2]
    let z_scale = particles.narrow(2, 2, 2)?; // [B, M, 2]
    let z_depth = particles.narrow(2, 4, 1)?; // [B, M, 1]
    let z_f = particles.narrow(2, 5, n)?.contiguous()?; // [B, M, n]
    // The generated transparency may leave [0, 1]; the decoder's compositing assumes it.
    let obj_on = particles.narrow(2, 5 + n, 1)?.clamp(0.0, 1.0)?; // [B, M, 1]
    let (rec, _fg, _dec) = model.decode(&z, &z_scale, &z_depth, &obj_on, &z_f, bg, None)?;
    Ok(rec)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Config, Phase, seeded_var_builder};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn decoding_the_encoding_reproduces_the_deterministic_reconstruction() -> Result<()> {
        let cfg = Config { batch: 2, ..Config::cpu() };
        let vm = VarMap::new();
        let model = Dlp::new(&cfg, seeded_var_builder(&vm, 3, DType::F32, &Device::Cpu))?;
        let x = Tensor::rand(0f32, 1.0, (2, 3, 64, 64), &Device::Cpu)?;
        let o = model.forward(&x, Phase::NORMAL, None)?;
        let p = model.encode(&x)?;
        let rec = decode_particles(&model, &p, &o.bg)?;
        assert_eq!(rec.dims(), &[2, 3, 64, 64]);
        let diff = (&rec - &o.rec)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "max |decode(encode(x)) − forward(x).rec| = {diff}");
        // A subset of the particles decodes too (top-K policies); a wrong shape is refused.
        assert_eq!(decode_particles(&model, &p.narrow(1, 0, 5)?, &o.bg)?.dims(), &[2, 3, 64, 64]);
        assert!(decode_particles(&model, &p.narrow(2, 0, 9)?, &o.bg).is_err());
        let more = Tensor::cat(&[&p, &p.narrow(1, 0, 1)?], 1)?;
        assert!(decode_particles(&model, &more, &o.bg).is_err());
        Ok(())
    }
}
