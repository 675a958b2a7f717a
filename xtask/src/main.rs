//! `cargo xtask <verb>`: the pipeline of the EC-Diffuser workspace.
//!
//! Verbs: `collect` (episode datasets), `expert-eval` (scripted-expert metrics), `bench`
//! (throughput), `viz` (image grids and GIFs of a dataset), `reproduce` (the whole pipeline;
//! stages that are not built yet are listed).

mod bench;
mod collect;
mod kitchen;
mod policy;
mod reproduce;
mod viz;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "cargo xtask", about = "EC-Diffuser in Rust: the pipeline verbs", version)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Roll out a policy and write an episode dataset.
    Collect(collect::CollectArgs),
    /// Evaluate the scripted expert and print the paper's metrics.
    ExpertEval(collect::ExpertEvalArgs),
    /// Measure throughput (environment steps/s, ...).
    Bench(bench::BenchArgs),
    /// Run the whole pipeline on a preset and write the report.
    Reproduce(reproduce::ReproduceArgs),
    /// Write image grids and GIF rollouts of a dataset's episodes.
    Viz(viz::VizArgs),
    /// Train the EC-Diffuser policy on an episode dataset (resumes an interrupted run).
    Train(policy::TrainArgs),
    /// Evaluate a trained policy with MPC on fresh evaluation episodes.
    Eval(policy::EvalArgs),
}

fn main() -> anyhow::Result<()> {
    // Before any thread starts: the renderer's Vulkan driver wants a runtime directory.
    ec_render::private_runtime_dir();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Collect(a) => collect::collect(a),
        Cmd::ExpertEval(a) => collect::expert_eval(a),
        Cmd::Bench(a) => bench::bench(a),
        Cmd::Reproduce(a) => reproduce::reproduce(a),
        Cmd::Viz(a) => viz::viz(a),
        Cmd::Train(a) => policy::train(a),
        Cmd::Eval(a) => policy::eval(a),
    }
}
