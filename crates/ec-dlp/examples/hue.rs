//! Diagnostic for the DLP's missing hue (docs/ARCHITECTURE.md, "DLP"): how much of the
//! glimpses' colour the decoded glimpses carry.
//!
//! - `hue ckpt DIR... [--data DATASET]`: for each trained model, on 16 held-out images.
//! - `hue synth STEPS LR warm|normal [ADAM_EPS]`: trains the cpu preset from scratch on 256
//!   synthetic images (four saturated 5-pixel squares on light grey) in the warm-up (glimpse
//!   reconstruction) or the normal phase, printing the measures every 100 steps.
//!
//! The measures, with chroma `c = rgb − mean_rgb` per pixel: the glimpse-mean share
//! `1 − Σ|c̄_glimpse − c̄_decoded|² / Σ|c̄_glimpse|²` over the glimpses' mean chroma vectors, and
//! the per-pixel share, the same over every pixel's chroma (0: grey decodes, 1: exact). The
//! first can be moved by a faint tint of a whole glimpse; the second cannot.
use candle_core::{Device, Tensor};
use ec_data::dataset::Dataset;
use ec_dlp::data::{ImageRef, ImageSet};
use ec_dlp::{Dlp, Phase};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// The glimpse-mean share, the per-pixel share and the PSNR of the reconstruction.
fn explained(model: &Dlp, x: &Tensor, phase: Phase) -> Res<(f32, f32, f64)> {
    let o = model.forward(x, phase, None)?;
    // Chroma: RGB minus its mean over the channels (dim 2 of [B, M, 3, S, S]).
    let chroma = |t: &Tensor| t.broadcast_sub(&t.mean_keepdim(2)?);
    let share = |g: &Tensor, d: &Tensor| -> candle_core::Result<f32> {
        let err = (g - d)?.sqr()?.sum_all()?.to_scalar::<f32>()?;
        Ok(1.0 - err / g.sqr()?.sum_all()?.to_scalar::<f32>()?)
    };
    let (pg, pd) = (chroma(&o.glimpses)?, chroma(&o.dec_rgb)?);
    let mean = |t: &Tensor| t.flatten_from(3)?.mean(3);
    let glimpse_mean = share(&mean(&pg)?, &mean(&pd)?)?;
    Ok((glimpse_mean, share(&pg, &pd)?, ec_dlp::loss::psnr(x, &o.rec)?))
}

fn squares(n: usize, r: usize) -> Res<ImageSet> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let colors = [[230u8, 30, 30], [30, 200, 40], [40, 60, 230], [230, 220, 30]];
    let mut pixels = Vec::new();
    for _ in 0..n {
        let mut img = vec![200u8; 3 * r * r];
        for col in &colors {
            let (y0, x0) = (rng.random_range(4..r - 9), rng.random_range(4..r - 9));
            for y in y0..y0 + 5 {
                for x in x0..x0 + 5 {
                    for (c, v) in col.iter().enumerate() {
                        img[(c * r + y) * r + x] = *v;
                    }
                }
            }
        }
        pixels.extend(img);
    }
    let refs = (0..n).map(|i| ImageRef { dataset: 0, episode: i, step: 0, view: 0 }).collect();
    Ok(ImageSet::from_pixels(r, pixels, refs)?)
}

fn synth(steps: usize, lr: f64, warm: bool, eps: Option<f64>) -> Res<()> {
    let dev = Device::Cpu;
    let mut cfg = ec_dlp::Config::cpu();
    // One Adam group, as in the runs ARCHITECTURE reports.
    (cfg.fast_lr, cfg.fast_adam_eps) = (None, None);
    cfg.lr = lr;
    if let Some(eps) = eps {
        cfg.adam_eps = eps;
    }
    cfg.lr_gamma = 1.0;
    let phase_steps = if warm { 1_000_000 } else { 0 };
    (cfg.warmup_steps, cfg.noisy_steps) = (Some(phase_steps), Some(phase_steps));
    let set = squares(256, cfg.image_size)?;
    let (vm, model) = ec_dlp::train::new_model(&cfg, 0, &dev)?;
    let mut t = ec_dlp::train::Trainer::new(&cfg, &vm, 0)?;
    let probe = set.batch(&(0..16).collect::<Vec<_>>(), &dev)?;
    for s in 0..=steps {
        if t.step_in_epoch >= t.steps_per_epoch(set.len()) {
            t.end_epoch();
        }
        let x = set.batch(&t.next_batch(set.len()), &dev)?;
        let log = t.train_step(&model, &x)?;
        if s % 100 == 0 {
            let (e, ep, psnr) = explained(&model, &probe, t.phase())?;
            println!(
                "step {s}: rec {:.2}, glimpse chroma explained {e:.3}, per-pixel {ep:.3}, \
                 PSNR {psnr:.2}",
                log.loss.rec
            );
        }
    }
    Ok(())
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("synth") if args.len() == 4 || args.len() == 5 => synth(
            args[1].parse()?,
            args[2].parse()?,
            args[3] == "warm",
            args.get(4).map(|e| e.parse()).transpose()?,
        ),
        Some("ckpt") if args.len() >= 2 => {
            let (dirs, data) = match args.iter().position(|a| a == "--data") {
                Some(i) => (&args[1..i], args.get(i + 1).cloned().ok_or("--data needs a path")?),
                None => (&args[1..], "data/random-3c-64".to_string()),
            };
            let dev = Device::Cpu;
            let ds = Dataset::open(Path::new(&data))?;
            for d in dirs {
                let (cfg, _vm, model) = ec_dlp::train::load_model(Path::new(d), &dev)?;
                let sp = ec_dlp::data::load_splits(&[&ds], cfg.image_size, 0)?;
                let x = sp.val.batch(&(0..16).collect::<Vec<_>>(), &dev)?;
                let (e, ep, psnr) = explained(&model, &x, Phase::NORMAL)?;
                println!(
                    "{d}: glimpse chroma explained {e:.3}, per-pixel {ep:.3}, PSNR {psnr:.2} \
                     (16 held-out images of {data})"
                );
            }
            Ok(())
        }
        _ => Err(
            "usage: hue synth STEPS LR warm|normal [ADAM_EPS] | hue ckpt DIR... [--data DATASET]"
                .into(),
        ),
    }
}
