//! `cargo xtask <verb>`: the pipeline of the EC-Diffuser workspace.
//!
//! Verbs: `collect` (episode datasets), `expert-eval` (scripted-expert metrics), `bench`
//! (throughput), `viz` (image grids and GIFs of a dataset), `reproduce` (the whole pipeline;
//! stages that are not built yet are listed).

mod bench;
mod collect;
mod configs;
mod dlp;
mod heldout;
mod kitchen;
mod pixels;
mod policy;
mod reproduce;
mod runlog;
mod viz;

use clap::{Parser, Subcommand};

/// glibc malloc unmaps freed tensors and the kernel zeroes fresh pages on the next step (a third
/// of a denoiser training step was page clearing). mimalloc, told never to purge freed memory,
/// reuses it instead.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc v2's `mi_option_e` (libmimalloc-sys 0.1.49, pinned).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory mapped: the next training step's tensors reuse it without page faults.
fn keep_freed_memory() {
    // SAFETY: called first thing in `main`, before any other thread exists (the setter is not
    // thread-safe); the option index is that of the pinned mimalloc version.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    // SAFETY: as above.
    debug_assert_eq!(unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) }, -1);
}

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
    /// A trained policy's loss on demonstrations (e.g. held-out ones), beside the training log's.
    PolicyLoss(heldout::PolicyLossArgs),
    /// Train Deep Latent Particles on dataset images (resumes an interrupted run).
    TrainDlp(dlp::TrainDlpArgs),
    /// Add DLP particles (and the goal's) to an episode dataset.
    Encode(dlp::EncodeArgs),
    /// PNGs of original, keypoints, reconstruction, foreground and background.
    DlpViz(dlp::DlpVizArgs),
    /// Held-out PSNR and cube coverage of a trained DLP.
    DlpEval(dlp::DlpEvalArgs),
}

/// candle runs its element-wise ops on a pool of spinning threads of its own, beside rayon's
/// pool that our kernels and candle's matmuls use: on two cores the spinners steal the cores the
/// matmuls need (a GT training step went from 0.78 s to 0.45 s without them). The hot ops are our
/// fused kernels anyway, so candle's own pool is reduced to the calling thread.
fn single_candle_pool() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: called first thing in `main`, before any other thread exists.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}

fn main() -> anyhow::Result<()> {
    keep_freed_memory();
    single_candle_pool();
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
        Cmd::PolicyLoss(a) => heldout::policy_loss(a),
        Cmd::TrainDlp(a) => dlp::train_dlp(a),
        Cmd::Encode(a) => dlp::encode(a),
        Cmd::DlpViz(a) => dlp::dlp_viz(a),
        Cmd::DlpEval(a) => dlp::dlp_eval(a),
    }
}
