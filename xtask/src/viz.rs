//! `viz`: look at a dataset: per episode an image grid (sampled steps × views, goal last) and an
//! animated GIF rollout with the goal beside the real frames and a step counter.

use anyhow::{Context, Result, bail};
use clap::Args;
use ec_data::dataset::Dataset;
use ec_render::io;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct VizArgs {
    /// Dataset directory (collected with --images).
    #[arg(long)]
    pub data: PathBuf,
    /// Episodes to show.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub episodes: Vec<usize>,
    /// Steps per grid row (sampled evenly over the episode).
    #[arg(long, default_value_t = 6)]
    pub steps: usize,
    /// Output directory for episode-<i>-grid.png and episode-<i>.gif.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn viz(a: VizArgs) -> Result<()> {
    let ds = Dataset::open_unverified(&a.data)
        .with_context(|| format!("opening {}", a.data.display()))?;
    let spec = ds
        .field_spec("images")
        .with_context(|| format!("{}: no 'images' field: collect with --images", a.data.display()))?
        .clone();
    let [views, _, r, _] = spec.shape[..] else {
        bail!(
            "{}: field 'images' has shape {:?}, expected [V, 3, R, R]",
            a.data.display(),
            spec.shape
        )
    };
    let res = r as u32;
    let scale = (256 / res).max(1);
    for &ep in &a.episodes {
        if ep >= ds.num_episodes() {
            bail!("episode {ep} out of range: the dataset has {}", ds.num_episodes());
        }
        let len = ds.episode_len(ep);
        let goal = io::planar_batch_to_images(&ds.read_episode_u8("goal_images", ep)?, res)?;
        // Grid: one row per sampled step, the views side by side, then the goal views.
        let n = a.steps.clamp(1, len);
        let picks: Vec<usize> =
            (0..n).map(|k| if n == 1 { 0 } else { k * (len - 1) / (n - 1) }).collect();
        let mut cells = Vec::new();
        for &t in &picks {
            let frame = io::planar_batch_to_images(&ds.read_u8("images", ep, t..t + 1)?, res)?;
            for (v, img) in frame.into_iter().enumerate() {
                let mut img = io::upscale(&img, scale);
                io::draw_label(&mut img, 2, 2, &format!("t={t} v{v}"), 2);
                cells.push(img);
            }
            for g in &goal {
                let mut g = io::upscale(g, scale);
                io::draw_label(&mut g, 2, 2, "goal", 2);
                cells.push(g);
            }
        }
        let grid = io::grid(&cells, 2 * views, 4);
        let gp = a.out.join(format!("episode-{ep}-grid.png"));
        io::save_png(&gp, &grid)?;
        // GIF of the whole episode.
        let mut frames = Vec::with_capacity(len);
        for t in 0..len {
            let f = io::planar_batch_to_images(&ds.read_u8("images", ep, t..t + 1)?, res)?;
            frames.push(io::rollout_frame(&f, &goal, t, scale));
        }
        let gif = a.out.join(format!("episode-{ep}.gif"));
        io::save_gif(&gif, &frames, 150)?;
        println!("wrote {} and {}", gp.display(), gif.display());
    }
    Ok(())
}
