//! `policy-loss`: a trained policy's loss on demonstrations, typically ones it was not trained
//! on. Training logs only the loss on the batches it trains on; this tells fitting from
//! overfitting.

use anyhow::{Context, Result, bail};
use candle_core::Device;
use clap::Args;
use ec_data::dataset::Dataset;
use ec_diffusion::policy::{Measures, Policy, Sampler};
use ec_diffusion::windows::{WindowOptions, Windows};
use serde::Serialize;
use std::collections::HashSet;
use std::ops::Range;
use std::path::PathBuf;

#[derive(Args, Debug, Clone)]
pub struct PolicyLossArgs {
    /// Policy directory (from `train`).
    #[arg(long)]
    pub policy: PathBuf,
    /// Episode dataset with the fields the policy was trained on (for a pixel policy: particles
    /// encoded by its DLP).
    #[arg(long)]
    pub data: PathBuf,
    /// Only these episodes of the dataset, as START..END (END excluded; default all).
    #[arg(long, value_parser = parse_range)]
    pub episodes: Option<Range<usize>>,
    /// Seed of the diffusion steps, noise and sampled plans.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Windows per forward pass.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Sample the plans with DDIM over this many steps instead of the policy's sampler (as
    /// `eval --ddim` does).
    #[arg(long)]
    pub ddim: Option<usize>,
    /// DLP model directory of a pixel policy, if it moved since training.
    #[arg(long)]
    pub dlp: Option<PathBuf>,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
}

fn parse_range(s: &str) -> std::result::Result<Range<usize>, String> {
    let (a, b) = s.split_once("..").ok_or_else(|| format!("'{s}' is not START..END"))?;
    let num = |x: &str| x.trim().parse::<usize>().map_err(|e| format!("'{x}' in '{s}': {e}"));
    let r = num(a)?..num(b)?;
    if r.is_empty() {
        return Err(format!("'{s}' is an empty range"));
    }
    Ok(r)
}

/// What `policy-loss` prints.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyLoss {
    pub policy: String,
    pub policy_step: Option<usize>,
    pub data: String,
    pub episodes: Range<usize>,
    /// How many of those episodes have the seed of an episode of the policy's training dataset
    /// (`None`: that dataset is not there to compare with).
    pub in_training_data: Option<usize>,
    /// The policy's training dataset, as recorded in its `policy.json`.
    pub training_data: String,
    pub seed: u64,
    /// The sampler of the sampled plans.
    pub sampler: Sampler,
    #[serde(flatten)]
    pub measures: Measures,
}

pub fn policy_loss_of(a: &PolicyLossArgs) -> Result<PolicyLoss> {
    if a.batch == 0 {
        bail!("--batch must be at least 1");
    }
    let dev = Device::Cpu;
    let mut policy = Policy::load(&a.policy, &dev)?;
    if let Some(k) = a.ddim {
        policy.spec.sampler = Sampler::Ddim(k);
    }
    let spec = &policy.spec;
    let ds = Dataset::open_unverified(&a.data)
        .with_context(|| format!("opening {}", a.data.display()))?;
    if let Some(src) = crate::pixels::DlpSource::load(&a.policy)? {
        let dlp = a.dlp.clone().unwrap_or_else(|| PathBuf::from(&src.path));
        let (_, here) = crate::pixels::dlp_training_inputs(&ds, Some(&dlp))?;
        if here.hash != src.hash {
            bail!(
                "{} was encoded by the DLP in {} (hash {}), the policy in {} was trained on \
                 particles of hash {}",
                a.data.display(),
                dlp.display(),
                here.hash,
                a.policy.display(),
                src.hash
            );
        }
    }
    let episodes = a.episodes.clone().unwrap_or(0..ds.num_episodes());
    let opts = WindowOptions {
        idle_tail: spec.train.idle_tail,
        episodes: Some(episodes.clone()),
        norms: Some((spec.entity_norm.clone(), spec.action_norm.clone())),
    };
    let data = Windows::load_with(&ds, &spec.fields, spec.diffusion.horizon, &opts)
        .with_context(|| format!("windows of {}", a.data.display()))?;
    let in_training_data = Dataset::open_unverified(&spec.dataset).ok().map(|train| {
        let seeds: HashSet<u64> = train.meta().episodes.iter().map(|e| e.seed).collect();
        episodes.clone().filter(|&e| seeds.contains(&ds.meta().episodes[e].seed)).count()
    });
    let measures = policy.measure(&data, a.batch, a.seed)?;
    Ok(PolicyLoss {
        policy: a.policy.display().to_string(),
        policy_step: policy.step,
        data: a.data.display().to_string(),
        episodes,
        in_training_data,
        training_data: spec.dataset.clone(),
        seed: a.seed,
        sampler: spec.sampler,
        measures,
    })
}

pub fn policy_loss(a: PolicyLossArgs) -> Result<()> {
    let r = policy_loss_of(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    let step = r.policy_step.map_or("step unknown".into(), |s| format!("step {s}"));
    let n = r.episodes.len();
    println!(
        "{} ({step}) on {} windows of episodes {}..{} of {}",
        r.policy, r.measures.windows, r.episodes.start, r.episodes.end, r.data
    );
    let m = &r.measures;
    println!(
        "loss                 {:.5}   the training loss: weighted L1 of the denoised plan at a random diffusion step",
        m.loss
    );
    println!("first-action loss    {:.5}   its first action's L1", m.a0_loss);
    println!(
        "sampled first action {:.5}   L1 of the first action of a plan sampled as the MPC samples it ({}), against the demonstration's (normalised units)",
        m.sampled_a0_l1,
        match r.sampler {
            Sampler::Ddpm => "DDPM".to_string(),
            Sampler::Ddim(k) => format!("DDIM, {k} steps"),
        }
    );
    match r.in_training_data {
        Some(k) => println!(
            "{k} of these {n} episodes have the seed of an episode of the training data ({})",
            r.training_data
        ),
        None => println!(
            "the training data ({}) is not there: which of these episodes it held is unknown",
            r.training_data
        ),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::parse_range;

    #[test]
    fn episode_ranges_parse_and_bad_ones_are_named() {
        assert_eq!(parse_range("500..2000"), Ok(500..2000));
        for bad in ["500", "5..2", "3..3", "a..4"] {
            let e = parse_range(bad).expect_err(bad);
            assert!(e.contains(&format!("'{bad}'")), "{bad}: {e}");
        }
    }
}
