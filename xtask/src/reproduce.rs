//! `reproduce`: the whole pipeline on a preset.
//!
//! Stages of the full pipeline: random-policy images → DLP training → expert demonstrations →
//! particle encoding → policy training → evaluation → report. Only the stages whose crates exist
//! run; the others are listed as "not built yet" in the plan and in REPORT.md, never faked.

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use ec_data::atomic::write_atomic;
use ec_data::metrics::MetricsSummary;
use ec_data::seeds::SeedDomain;
use ec_sim_push::rollout::{self, PolicyKind};
use ec_sim_push::{PushEnvConfig, Task};
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Preset {
    /// Toy sizes, minutes on 2 cores (CI).
    Smoke,
    /// PushCube 1 and 2 cubes from pixels, about an hour on 2 cores (default).
    Quick,
    /// The paper's PushCube and PushT tables at CPU scale (overnight).
    Cpu,
    /// The paper's hyper-parameters (large machines).
    Paper,
}

#[derive(Args, Debug)]
pub struct ReproduceArgs {
    #[arg(long, value_enum, default_value = "quick")]
    pub preset: Preset,
    /// Run directory (default data/reproduce-<preset>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the stage plan and exit.
    #[arg(long)]
    pub dry_run: bool,
}

struct Plan {
    /// (task, objects, demo episodes)
    envs: Vec<(Task, usize, usize)>,
    eval_episodes: usize,
}

fn plan(p: Preset) -> Plan {
    match p {
        Preset::Smoke => {
            Plan { envs: vec![(Task::PushCube, 1, 8), (Task::PushT, 1, 4)], eval_episodes: 8 }
        }
        Preset::Quick => Plan {
            envs: vec![(Task::PushCube, 1, 500), (Task::PushCube, 2, 500)],
            eval_episodes: 96,
        },
        Preset::Cpu | Preset::Paper => Plan {
            envs: [1, 2, 3]
                .into_iter()
                .flat_map(|n| [(Task::PushCube, n, 2000), (Task::PushT, n, 2000)])
                .collect(),
            eval_episodes: 96,
        },
    }
}

const NOT_BUILT: [(&str, &str); 5] = [
    ("random-policy images", "needs the renderer (issue 'ec-render')"),
    ("DLP training", "needs ec-dlp (issue 'ec-dlp')"),
    ("particle encoding", "needs ec-dlp (issue 'ec-dlp')"),
    ("policy training", "needs ec-transformer / ec-diffusion (issue 'EC-Diffuser')"),
    ("policy evaluation", "needs a trained policy (issue 'EC-Diffuser')"),
];

pub fn reproduce(a: ReproduceArgs) -> Result<()> {
    let name = format!("{:?}", a.preset).to_lowercase();
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from(format!("data/reproduce-{name}")));
    let p = plan(a.preset);
    println!("reproduce --preset {name} → {}", out.display());
    println!("stages:");
    for (t, n, e) in &p.envs {
        println!("  [run]       expert demonstrations: {} × {n}, {e} episodes", t.name());
        println!(
            "  [run]       expert evaluation:     {} × {n}, {} episodes",
            t.name(),
            p.eval_episodes
        );
    }
    for (s, why) in NOT_BUILT {
        println!("  [not built] {s}: {why}");
    }
    if a.dry_run {
        return Ok(());
    }
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut report = String::new();
    writeln!(report, "# EC-Diffuser reproduction: preset `{name}`\n")?;
    writeln!(report, "Stages not built yet (nothing is faked; these rows are missing):\n")?;
    for (s, why) in NOT_BUILT {
        writeln!(report, "- {s}: {why}")?;
    }
    writeln!(report, "\n## Scripted expert (the demonstrator)\n")?;
    writeln!(
        report,
        "| env | objects | demos | demo success | eval episodes | eval success | avg obj dist (m) | avg ori dist (rad) |"
    )?;
    writeln!(report, "|---|---|---|---|---|---|---|---|")?;
    let mut results = Vec::new();
    for (task, n, episodes) in p.envs {
        let cfg = PushEnvConfig::new(task, n);
        let dir = out.join(format!("demos-{}-{n}", task.name()));
        let t0 = Instant::now();
        let demo = if dir.join(ec_data::dataset::META_FILE).exists() {
            let ds = ec_data::dataset::Dataset::open_unverified(&dir)
                .with_context(|| format!("reopening finished stage {}", dir.display()))?;
            println!("demos {} × {n}: cached at {}", task.name(), dir.display());
            let ok = ds.meta().episodes.iter().filter(|e| e.success).count();
            ok as f64 / ds.num_episodes() as f64
        } else {
            println!("demos {} × {n}: collecting {episodes} episodes", task.name());
            // An unfinished collection (killed mid-stage) is redone from scratch.
            let s = rollout::collect_dataset(
                &cfg,
                PolicyKind::Expert,
                episodes,
                0,
                16,
                &dir,
                rollout::Existing::Overwrite,
                None,
                |_| {},
            )?;
            MetricsSummary::from_episodes(&s.metrics).context("no episodes")?.success.mean
        };
        let seeds = rollout::seeds_for(SeedDomain::Eval, 0, p.eval_episodes);
        let mut metrics = Vec::new();
        rollout::run_episodes(&cfg, PolicyKind::Expert, &seeds, 16, None, |r| {
            metrics.push(r.metrics);
            Ok(())
        })?;
        let m = MetricsSummary::from_episodes(&metrics).context("no episodes")?;
        let f = |x: Option<ec_data::metrics::MeanStd>| {
            x.map(|v| format!("{:.4}", v.mean)).unwrap_or("–".into())
        };
        writeln!(
            report,
            "| {} | {n} | {episodes} | {demo:.3} | {} | {:.3} | {} | {} |",
            task.name(),
            p.eval_episodes,
            m.success.mean,
            f(m.avg_obj_dist),
            f(m.avg_ori_dist)
        )?;
        println!(
            "  expert {} × {n}: eval success {:.3} ({:.1} s)",
            task.name(),
            m.success.mean,
            t0.elapsed().as_secs_f64()
        );
        results.push(
            serde_json::json!({"env": task.name(), "objects": n, "demo_success": demo, "eval": m}),
        );
    }
    write_atomic(&out.join("REPORT.md"), report.as_bytes())?;
    let json = serde_json::json!({"format": "ec-reproduce-results", "version": 1, "preset": name, "expert": results});
    write_atomic(&out.join("results.json"), serde_json::to_string_pretty(&json)?.as_bytes())?;
    println!("wrote {}", out.join("REPORT.md").display());
    Ok(())
}
