//! Offline check of a trained policy: its first action against the expert's on dataset
//! states (with each episode's goal), next to the error of always answering zero.
//!
//! `cargo run -p ec-diffusion --example policy_check -- POLICY_DIR DATASET_DIR [N]`

use candle_core::Device;
use ec_data::dataset::Dataset;
use ec_diffusion::policy::Policy;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(pdir), Some(ddir)) = (args.get(1), args.get(2)) else {
        return Err("usage: policy_check POLICY_DIR DATASET_DIR [N]".into());
    };
    let n: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(256);
    let policy = Policy::load(pdir.as_ref(), &Device::Cpu)?;
    let ds = Dataset::open_unverified(ddir)?;
    let e = policy.spec.diffusion.entity_dim;
    let a = policy.spec.diffusion.action_dim;
    let (mut states, mut goals, mut acts) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..n {
        let ep = (k * 7919) % ds.num_episodes();
        let t = (k * 104_729) % ds.episode_len(ep).saturating_sub(1).max(1);
        states.extend(ds.read_f32("states", ep, t..t + 1)?);
        goals.extend(ds.read_episode_f32("goal_state", ep)?);
        acts.extend(ds.read_f32("actions", ep, t..t + 1)?);
    }
    let pred = policy.act(&states, &goals, 1)?;
    let mse =
        |x: &[f32]| x.iter().zip(&acts).map(|(p, q)| (p - q).powi(2)).sum::<f32>() / x.len() as f32;
    println!(
        "{n} states: policy MSE {:.4}, zero-action MSE {:.4} (action dim {a}, entity dim {e})",
        mse(&pred),
        mse(&vec![0.0; acts.len()])
    );
    let cos: f32 = pred
        .chunks(a)
        .zip(acts.chunks(a))
        .map(|(p, q)| {
            let d = p.iter().zip(q).map(|(x, y)| x * y).sum::<f32>();
            let np = p.iter().map(|x| x * x).sum::<f32>().sqrt();
            let nq = q.iter().map(|x| x * x).sum::<f32>().sqrt();
            if np * nq > 0.0 { d / (np * nq) } else { 0.0 }
        })
        .sum::<f32>()
        / n as f32;
    println!("mean cosine between policy and expert actions: {cos:.3}");
    // Is the policy slower than the expert? Mean length of the planar (first two) components.
    let planar = |x: &[f32]| -> f32 {
        x.chunks(a).map(|v| v.iter().take(2).map(|c| c * c).sum::<f32>().sqrt()).sum::<f32>()
            / n as f32
    };
    let (lp, le) = (planar(&pred), planar(&acts));
    println!("mean planar action length: policy {lp:.4}, expert {le:.4} (ratio {:.3})", lp / le);
    for k in 0..6 {
        println!("expert {:?}  policy {:?}", &acts[k * a..(k + 1) * a], &pred[k * a..(k + 1) * a]);
    }
    Ok(())
}
