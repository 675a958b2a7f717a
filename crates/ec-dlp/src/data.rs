//! Training images from episode datasets (`images` field, u8 `[T, V, 3, R, R]`), split 85/15
//! by episode as ECRL's `process_dlp_data.py`.

use candle_core::{Device, Result, Tensor};
use ec_data::dataset::Dataset;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// Where an image came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageRef {
    pub dataset: usize,
    pub episode: usize,
    pub step: usize,
    pub view: usize,
}

/// Images of one split, kept as u8 in memory.
pub struct ImageSet {
    pub resolution: usize,
    pixels: Vec<u8>,
    pub refs: Vec<ImageRef>,
}

impl ImageSet {
    pub fn len(&self) -> usize {
        self.refs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.refs.is_empty()
    }

    /// A set from raw u8 CHW images (e.g. synthetic ones in tests).
    pub fn from_pixels(resolution: usize, pixels: Vec<u8>, refs: Vec<ImageRef>) -> Result<Self> {
        if pixels.len() != refs.len() * 3 * resolution * resolution {
            candle_core::bail!("{} bytes for {} images of {resolution}²", pixels.len(), refs.len());
        }
        Ok(Self { resolution, pixels, refs })
    }

    /// Image `i` as u8 CHW.
    pub fn pixels(&self, i: usize) -> &[u8] {
        let n = self.image_len();
        &self.pixels[i * n..(i + 1) * n]
    }

    /// `n` image indices of a fixed random subset (seed 0), ascending; all of the set when `n`
    /// ≥ its size. The set is ordered by dataset, episode, step and view, so its first images
    /// are all of the first dataset, and a regular stride can land on one view only: a subset
    /// for validation or evaluation is drawn instead, the same every time.
    pub fn spread(&self, n: usize) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..self.len()).collect();
        if n < idx.len() {
            idx.shuffle(&mut ChaCha8Rng::seed_from_u64(0));
            idx.truncate(n);
            idx.sort_unstable();
        }
        idx
    }

    fn image_len(&self) -> usize {
        3 * self.resolution * self.resolution
    }

    /// Images `idx` as `[N, 3, R, R]` f32 in [0, 1].
    pub fn batch(&self, idx: &[usize], dev: &Device) -> Result<Tensor> {
        let n = self.image_len();
        let mut v = Vec::with_capacity(idx.len() * n);
        for &i in idx {
            v.extend(self.pixels[i * n..(i + 1) * n].iter().map(|&p| f32::from(p) / 255.0));
        }
        Tensor::from_vec(v, (idx.len(), 3, self.resolution, self.resolution), dev)
    }
}

/// The train and validation splits.
pub struct Splits {
    pub train: ImageSet,
    pub val: ImageSet,
}

/// Reads every image of `datasets` (all must have `images` at `resolution`) and splits the
/// episodes 85/15 with a permutation seeded by `seed`.
pub fn load_splits(datasets: &[&Dataset], resolution: usize, seed: u64) -> Result<Splits> {
    let mut episodes = Vec::new();
    for (d, ds) in datasets.iter().enumerate() {
        let spec = ds.field_spec("images").ok_or_else(|| {
            candle_core::Error::msg(format!(
                "{}: no 'images' field (collect with --images {resolution})",
                ds.dir().display()
            ))
        })?;
        let want = [2usize, 3, resolution, resolution];
        if spec.shape.len() != 4 || spec.shape[1..] != want[1..] {
            candle_core::bail!(
                "{}: images have shape {:?} per step, expected [V, 3, {resolution}, {resolution}]",
                ds.dir().display(),
                spec.shape
            );
        }
        episodes.extend((0..ds.num_episodes()).map(|e| (d, e)));
    }
    if episodes.len() < 2 {
        candle_core::bail!(
            "need at least 2 episodes for a train/validation split, got {}",
            episodes.len()
        );
    }
    let mut order = episodes.clone();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let n_val = ((order.len() as f64 * 0.15).round() as usize).clamp(1, order.len() - 1);
    let (val_eps, train_eps) = order.split_at(n_val);
    let read = |eps: &[(usize, usize)]| -> Result<ImageSet> {
        let mut set = ImageSet { resolution, pixels: Vec::new(), refs: Vec::new() };
        let mut sorted = eps.to_vec();
        sorted.sort_unstable();
        for (d, e) in sorted {
            let ds = datasets[d];
            let len = ds.episode_len(e);
            let views = ds.field_spec("images").map_or(1, |s| s.shape[0]);
            let px = ds.read_u8("images", e, 0..len).map_err(candle_core::Error::wrap)?;
            set.pixels.extend_from_slice(&px);
            for step in 0..len {
                for view in 0..views {
                    set.refs.push(ImageRef { dataset: d, episode: e, step, view });
                }
            }
        }
        Ok(set)
    };
    Ok(Splits { train: read(train_eps)?, val: read(val_eps)? })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(n: usize) -> ImageSet {
        // Four datasets of five steps × two views each, in the order load_splits gives.
        let refs = (0..n).map(|i| ImageRef {
            dataset: i / 10,
            episode: 0,
            step: (i % 10) / 2,
            view: i % 2,
        });
        ImageSet::from_pixels(2, vec![0; n * 12], refs.collect()).expect("sizes agree")
    }

    #[test]
    fn spread_reaches_every_dataset_and_view_of_an_ordered_set() {
        let s = set(40);
        // A stride of 2 would give view 0 only, and the first 8 images dataset 0 only.
        let idx = s.spread(8);
        assert_eq!(idx.len(), 8);
        assert!(idx.windows(2).all(|w| w[0] < w[1]), "ascending, distinct: {idx:?}");
        let datasets: std::collections::BTreeSet<usize> =
            idx.iter().map(|&i| s.refs[i].dataset).collect();
        let views: std::collections::BTreeSet<usize> =
            idx.iter().map(|&i| s.refs[i].view).collect();
        assert!(datasets.len() >= 3 && views.len() == 2, "{idx:?}");
        assert_eq!(s.spread(8), idx, "the same subset every time");
        assert_eq!(s.spread(100), (0..40).collect::<Vec<_>>(), "all of a smaller set");
        assert!(s.spread(0).is_empty());
    }
}
