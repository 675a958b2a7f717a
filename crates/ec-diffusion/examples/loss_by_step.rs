//! Diagnostic: the first-action L1 error of a trained policy per diffusion step t, next to
//! answering zero and to copying the noisy input action.
//!
//! `cargo run -p ec-diffusion --example loss_by_step -- POLICY_DIR DATASET_DIR [N]`

use std::collections::HashMap;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use ec_data::dataset::Dataset;
use ec_diffusion::diffusion::Diffusion;

use ec_diffusion::policy::PolicySpec;
use ec_diffusion::windows::Windows;
use rand::SeedableRng;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(pdir), Some(ddir)) = (args.get(1), args.get(2)) else {
        return Err("usage: loss_by_step POLICY_DIR DATASET_DIR [N]".into());
    };
    let n: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(512);
    let dev = Device::Cpu;
    let spec = PolicySpec::load(pdir.as_ref())?;
    let all = candle_core::safetensors::load(
        std::path::Path::new(pdir).join("trainer.safetensors"),
        &dev,
    )?;
    for prefix in ["model.", "ema."] {
        let w: HashMap<String, Tensor> = all
            .iter()
            .filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v.clone())))
            .collect();
        let net = ec_transformer::Denoiser::new(
            &spec.net,
            VarBuilder::from_tensors(w, DType::F32, &dev),
        )?;
        let diffusion = Diffusion::new(spec.diffusion.clone(), &dev)?;
        let ds = Dataset::open_unverified(ddir)?;
        let data = Windows::load(&ds, &spec.fields, spec.diffusion.horizon)?;
        let (h, d) = (data.horizon, data.transition_dim());
        let mut x0 = Vec::new();
        let mut buf = Vec::new();
        for k in 0..n {
            data.window((k * 7919) % data.len(), &mut buf);
            x0.extend_from_slice(&buf);
        }
        let x0 = Tensor::from_vec(x0, (n, h, d), &dev)?;
        let a = spec.diffusion.action_dim;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        println!("{prefix} weights:");
        for t in 0..spec.diffusion.steps as u32 {
            let noise = Diffusion::noise_like(&x0, &mut rng)?;
            let ts = vec![t; n];
            let (state, goal) = diffusion.conditions(&x0)?;
            let xt = diffusion.apply_conditioning(
                &diffusion.q_sample(&x0, &ts, &noise)?,
                &state,
                &goal,
            )?;
            let out = net.forward(&xt, &Tensor::from_vec(ts, n, &dev)?)?;
            let a0 = x0.i((.., 0, ..a))?;
            let err = |p: &Tensor| -> candle_core::Result<f32> {
                (p - &a0)?.abs()?.mean_all()?.to_scalar::<f32>()
            };
            let per_dim = (out.i((.., 0, ..a))? - &a0)?.abs()?.mean(0)?.to_vec1::<f32>()?;
            println!(
                "  t={t}: model {:.4} (per dim {per_dim:.3?})  zero {:.4}  copy-noisy {:.4}",
                err(&out.i((.., 0, ..a))?)?,
                err(&a0.zeros_like()?)?,
                err(&xt.i((.., 0, ..a))?)?
            );
        }
        let (state, goal) = diffusion.conditions(&x0)?;
        let a0 = x0.i((.., 0, ..a))?;
        let plan = diffusion.sample_ddpm(&net, &state, &goal, 5)?;
        let per_dim = (plan.i((.., 0, ..a))? - &a0)?.abs()?.mean(0)?.to_vec1::<f32>()?;
        println!("  full DDPM sampling: a0 error per dim {per_dim:.3?}");
        if prefix == "ema." {
            let policy = ec_diffusion::policy::Policy::load(pdir.as_ref(), &dev)?;
            let mut s = state.flatten_all()?.to_vec1::<f32>()?;
            let mut g = goal.flatten_all()?.to_vec1::<f32>()?;
            spec.entity_norm.unnormalize(&mut s);
            spec.entity_norm.unnormalize(&mut g);
            let act = policy.act(&s, &g, 5)?;
            let mut a0v = a0.flatten_all()?.to_vec1::<f32>()?;
            spec.action_norm.unnormalize(&mut a0v);
            let e: f32 =
                act.iter().zip(&a0v).map(|(p, q)| (p - q).abs()).sum::<f32>() / act.len() as f32;
            let z: f32 = a0v.iter().map(|q| q.abs()).sum::<f32>() / act.len() as f32;
            println!("  policy.act raw a0 L1 {e:.4}, zero {z:.4}");
        }
    }
    Ok(())
}
