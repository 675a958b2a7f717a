//! `collect` and `expert-eval`.

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use ec_data::metrics::MetricsSummary;
use ec_data::seeds::SeedDomain;
use ec_sim_push::expert::ObjectOrder;
use ec_sim_push::rollout::{self, ActionNoise, Existing, ExpertSetup, PolicyKind};
use ec_sim_push::{PushEnvConfig, Task};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum EnvName {
    PushCube,
    PushT,
    /// The FrankaKitchen-style environment (ec-kitchen): verbs collect, expert-eval, bench kitchen.
    Kitchen,
}

impl EnvName {
    fn task(self) -> Result<Task> {
        match self {
            EnvName::PushCube => Ok(Task::PushCube),
            EnvName::PushT => Ok(Task::PushT),
            EnvName::Kitchen => {
                bail!(
                    "--env kitchen is not a push environment: use collect, expert-eval or bench kitchen"
                )
            }
        }
    }
}

/// The environment options shared by every verb.
#[derive(Args, Clone, Debug)]
pub struct EnvArgs {
    /// Environment.
    #[arg(long, value_enum)]
    pub env: EnvName,
    /// Number of objects (cubes or T-blocks).
    #[arg(long, default_value_t = 1)]
    pub objects: usize,
    /// Distinct colours (PushT: distinct goal orientations); default one per object.
    #[arg(long)]
    pub num_colors: Option<usize>,
    /// Draw the colours at random (out of 6) at every reset.
    #[arg(long)]
    pub rand_color: bool,
    /// Steps per episode; default the paper's (cubes 30/50/100/150/200, T-blocks 50·N).
    #[arg(long)]
    pub episode_len: Option<usize>,
}

impl EnvArgs {
    pub fn config(&self) -> Result<PushEnvConfig> {
        let mut cfg = PushEnvConfig::new(self.env.task()?, self.objects);
        if let Some(c) = self.num_colors {
            cfg.num_colors = c;
        }
        cfg.rand_color = self.rand_color;
        if let Some(l) = self.episode_len {
            cfg.episode_len = l;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PolicyName {
    Expert,
    Random,
}

#[derive(Args, Debug)]
pub struct CollectArgs {
    #[command(flatten)]
    pub env: EnvArgs,
    /// Number of episodes.
    #[arg(long)]
    pub episodes: usize,
    /// Which policy acts.
    #[arg(long, value_enum, default_value = "expert")]
    pub policy: PolicyName,
    /// PushCube/PushT expert only: standard deviation of Gaussian noise added to the x and y
    /// of every *executed* action, the expert's clean action being recorded (DART), so the
    /// demonstrations show recoveries from states off the expert's own path. 0 = none.
    #[arg(long, default_value_t = 0.0)]
    pub action_noise: f32,
    /// PushCube expert only: how the next cube is chosen, `random` (an order drawn per
    /// episode), `nearest` (the cube whose staging point is nearest to the end effector, a
    /// function of the state, kept until it is done) or `nearest-fresh` (the same, chosen
    /// afresh at every step that does not push the current cube).
    #[arg(long, value_enum, default_value = "random")]
    pub expert_order: OrderName,
    /// Also render the two camera views (front, side) of every observation and of the goal at
    /// this square resolution (128 in the paper, 64 for CPU presets).
    #[arg(long)]
    pub images: Option<u32>,
    /// Base seed; episode seeds are derived from it in the stream of the policy kind.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environments stepped in parallel.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Output dataset directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace a dataset (or the leftovers of an unfinished collection) already at --out.
    #[arg(long)]
    pub overwrite: bool,
}

/// `--expert-order` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OrderName {
    Random,
    Nearest,
    NearestFresh,
}

impl OrderName {
    fn order(self) -> ObjectOrder {
        match self {
            OrderName::Random => ObjectOrder::Random,
            OrderName::Nearest => ObjectOrder::Nearest,
            OrderName::NearestFresh => ObjectOrder::NearestFresh,
        }
    }
}

/// The expert setup of `--expert-order`, refused where it has no effect (the random policy,
/// PushT: the T-block expert keeps its random order).
fn expert_order(o: OrderName, policy: PolicyKind, task: Task) -> Result<ObjectOrder> {
    if o != OrderName::Random {
        if policy != PolicyKind::Expert {
            bail!("--expert-order applies to the expert; it cannot be used with --policy random");
        }
        if task != Task::PushCube {
            bail!("--expert-order is implemented for push-cube only, got {}", task.name());
        }
    }
    Ok(o.order())
}

/// A progress bar over `len` episodes labelled `what` (collection and expert evaluation).
pub(crate) fn bar(len: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg} [{bar:30}] {pos}/{len} episodes  {elapsed_precise} elapsed, ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

pub fn collect(a: CollectArgs) -> Result<()> {
    if let EnvName::Kitchen = a.env.env {
        return crate::kitchen::collect(a);
    }
    let cfg = a.env.config()?;
    if a.episodes == 0 {
        bail!("--episodes must be ≥ 1");
    }
    let mut renderer = match a.images {
        Some(res) => Some(
            ec_render::Renderer::new(ec_render::RendererOptions::paper(res))
                .with_context(|| format!("--images {res}: creating the renderer"))?,
        ),
        None => None,
    };
    let policy = match a.policy {
        PolicyName::Expert => PolicyKind::Expert,
        PolicyName::Random => PolicyKind::Random,
    };
    let noise = ActionNoise::new(a.action_noise).context("--action-noise")?;
    let expert = ExpertSetup { noise, order: expert_order(a.expert_order, policy, cfg.task)? };
    if noise.sigma > 0.0 && policy != PolicyKind::Expert {
        bail!(
            "--action-noise applies to the expert's actions; it cannot be used with --policy random"
        );
    }
    let pb = bar(
        a.episodes,
        &format!("collect {} {}×{}", policy.name(), cfg.task.name(), cfg.num_objects),
    );
    let t0 = Instant::now();
    let existing = if a.overwrite { Existing::Overwrite } else { Existing::Refuse };
    let summary = rollout::collect_dataset(
        &cfg,
        policy,
        expert,
        a.episodes,
        a.seed,
        a.batch,
        &a.out,
        existing,
        renderer.as_mut().map(|r| r as &mut dyn ec_render::SceneRenderer),
        |k| pb.set_position(k as u64),
    )
    .with_context(|| format!("collecting into {}", a.out.display()))?;
    pb.finish();
    let secs = t0.elapsed().as_secs_f64();
    let m = MetricsSummary::from_episodes(&summary.metrics).context("no episodes")?;
    println!(
        "wrote {} episodes to {} in {:.1} s ({:.0} env steps/s)",
        summary.episodes,
        a.out.display(),
        secs,
        (summary.episodes * cfg.episode_len) as f64 / secs
    );
    print!("{}", m.to_table());
    Ok(())
}

#[derive(Args, Debug)]
pub struct ExpertEvalArgs {
    #[command(flatten)]
    pub env: EnvArgs,
    /// Number of evaluation episodes (the paper uses 96).
    #[arg(long, default_value_t = 96)]
    pub episodes: usize,
    /// Base seed of the evaluation stream.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environments stepped in parallel.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// How the PushCube expert chooses the next cube (as `collect --expert-order`).
    #[arg(long, value_enum, default_value = "random")]
    pub expert_order: OrderName,
    /// Print the summary as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn expert_eval(a: ExpertEvalArgs) -> Result<()> {
    if let EnvName::Kitchen = a.env.env {
        return crate::kitchen::expert_eval(a);
    }
    let cfg = a.env.config()?;
    if a.episodes == 0 {
        bail!("--episodes must be ≥ 1");
    }
    let expert = ExpertSetup {
        order: expert_order(a.expert_order, PolicyKind::Expert, cfg.task)?,
        ..ExpertSetup::PLAIN
    };
    let seeds = rollout::seeds_for(SeedDomain::Eval, a.seed, a.episodes);
    let pb = bar(a.episodes, &format!("expert-eval {}×{}", cfg.task.name(), cfg.num_objects));
    if a.json {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut metrics = Vec::with_capacity(a.episodes);
    let t0 = Instant::now();
    rollout::run_episodes(&cfg, PolicyKind::Expert, expert, &seeds, a.batch, None, |r| {
        metrics.push(r.metrics);
        pb.set_position(metrics.len() as u64);
        Ok(())
    })?;
    pb.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    let m = MetricsSummary::from_episodes(&metrics).context("no episodes")?;
    if a.json {
        let out = serde_json::json!({
            "env": cfg.task.name(), "objects": cfg.num_objects, "episode_len": cfg.episode_len,
            "episodes": a.episodes, "seed": a.seed, "seconds": secs, "summary": m,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "expert on {} with {} object(s), {} episodes of {} steps ({:.1} s):",
            cfg.task.name(),
            cfg.num_objects,
            a.episodes,
            cfg.episode_len,
            secs
        );
        print!("{}", m.to_table());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_order_is_refused_where_it_has_no_effect() {
        let ok = expert_order(OrderName::Nearest, PolicyKind::Expert, Task::PushCube);
        assert_eq!(ok.expect("push-cube expert"), ObjectOrder::Nearest);
        let e = expert_order(OrderName::Nearest, PolicyKind::Random, Task::PushCube);
        assert!(e.expect_err("random policy").to_string().contains("--policy random"));
        let e = expert_order(OrderName::Nearest, PolicyKind::Expert, Task::PushT);
        assert!(e.expect_err("push-t").to_string().contains("push-cube only"));
        let plain = expert_order(OrderName::Random, PolicyKind::Random, Task::PushT);
        assert_eq!(plain.expect("the default applies everywhere"), ObjectOrder::Random);
    }
}
