//! A seeded, shuffled batch sampler with background prefetch threads and bounded memory.
//! Batches are plain row-major f32 arrays with shapes (no torch dependency).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

use crate::dataset::{Item, LeRobotDataset};
use crate::error::{DataError, Result};
use crate::normalize::Normalizer;
use crate::split::pad_last_dim;
use crate::transform::{imagenet_normalize, smolvla_image};

/// A collated batch.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Batch {
    /// Key -> (shape with the batch axis first, row-major values). Integers and bools become f32.
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    /// Global frame indices of the rows.
    pub indices: Vec<usize>,
    /// Task string of each row.
    pub tasks: Vec<String>,
}

/// Image preprocessing applied to camera keys while batching.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImageTransform {
    /// Keep float32 CHW in [0, 1].
    #[default]
    None,
    /// SmolVLA: resize-with-pad to `size` x `size`, then [-1, 1].
    SmolVla {
        /// Target side (512 for SmolVLA).
        size: usize,
    },
    /// X-VLA: ImageNet mean/std.
    ImageNet,
}

/// Sampler settings.
#[derive(Debug, Clone)]
pub struct SamplerConfig {
    /// Rows per batch.
    pub batch_size: usize,
    /// Shuffle seed; with `epoch` it fixes the order.
    pub seed: u64,
    /// Epoch number mixed into the seed.
    pub epoch: u64,
    /// Shuffle the frames (false keeps their order).
    pub shuffle: bool,
    /// Drop a last, smaller batch.
    pub drop_last: bool,
    /// Background threads building batches (0 builds them on the caller's thread).
    pub num_workers: usize,
    /// Finished batches each worker may hold ahead of the consumer.
    pub prefetch_per_worker: usize,
    /// Zero-pad the last axis of these keys (e.g. `observation.state`, `action`) to a width.
    pub pad_to: BTreeMap<String, usize>,
    /// Image preprocessing of camera keys.
    pub image_transform: ImageTransform,
    /// Normalisation applied before padding and image transforms.
    pub normalizer: Option<Normalizer>,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self {
            batch_size: 8,
            seed: 0,
            epoch: 0,
            shuffle: true,
            drop_last: false,
            num_workers: 2,
            prefetch_per_worker: 2,
            pad_to: BTreeMap::new(),
            image_transform: ImageTransform::None,
            normalizer: None,
        }
    }
}

/// The batches of one epoch: a seeded shuffle of `frames` cut into `batch_size` pieces.
pub fn epoch_batches(frames: &[usize], cfg: &SamplerConfig) -> Vec<Vec<usize>> {
    let mut order = frames.to_vec();
    if cfg.shuffle {
        let seed = cfg.seed ^ cfg.epoch.wrapping_mul(0xD1B5_4A32_D192_ED03);
        order.shuffle(&mut StdRng::seed_from_u64(seed));
    }
    let bs = cfg.batch_size.max(1);
    order.chunks(bs).filter(|c| !cfg.drop_last || c.len() == bs).map(<[usize]>::to_vec).collect()
}

/// The batches of one epoch over several datasets (`parts[k]`: frames of dataset `k`), each
/// batch drawn from one dataset: every part is cut as [`epoch_batches`] cuts it (part `k > 0`
/// with its own shuffle seed), then the batches are interleaved in a seeded order, so a
/// dataset contributes batches in proportion to its frames. One part gives exactly
/// [`epoch_batches`], tagged 0.
pub fn epoch_batches_of_parts(parts: &[&[usize]], cfg: &SamplerConfig) -> Vec<(usize, Vec<usize>)> {
    let mut out: Vec<(usize, Vec<usize>)> = Vec::new();
    for (k, frames) in parts.iter().enumerate() {
        let seed = cfg.seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let part_cfg = SamplerConfig { seed, ..cfg.clone() };
        out.extend(epoch_batches(frames, &part_cfg).into_iter().map(|b| (k, b)));
    }
    if parts.len() > 1 && cfg.shuffle {
        let seed = cfg.seed ^ cfg.epoch.wrapping_mul(0xA076_1D64_78BD_642F) ^ 0x5EED_0FA2;
        out.shuffle(&mut StdRng::seed_from_u64(seed));
    }
    out
}

/// All frames of the given episodes, in order.
pub fn frames_of_episodes(ds: &LeRobotDataset, episodes: &[usize]) -> Result<Vec<usize>> {
    let mut out = Vec::new();
    for &e in episodes {
        out.extend(ds.episode_range(e)?);
    }
    Ok(out)
}

/// Builds one batch on the calling thread.
pub fn build_batch(ds: &LeRobotDataset, indices: &[usize], cfg: &SamplerConfig) -> Result<Batch> {
    let cameras = ds.meta().info.camera_keys();
    let mut rows: BTreeMap<String, (Vec<usize>, Vec<f32>)> = BTreeMap::new();
    let mut tasks = Vec::with_capacity(indices.len());
    for (n, &i) in indices.iter().enumerate() {
        let Item { tensors, task, .. } = ds.get(i)?;
        tasks.push(task);
        for (key, t) in tensors {
            let (mut shape, mut vals) = (t.shape.clone(), t.to_f32_vec());
            if let Some(norm) = &cfg.normalizer {
                norm.normalize(&key, &shape, &mut vals)?;
            }
            if cameras.contains(&key) {
                (shape, vals) = transform_image(&shape, vals, cfg.image_transform)?;
            }
            if let Some(&w) = cfg.pad_to.get(&key) {
                (shape, vals) = pad_last_dim(&shape, &vals, w)?;
            }
            let entry = rows.entry(key.clone()).or_insert_with(|| {
                let mut s = vec![indices.len()];
                s.extend_from_slice(&shape);
                (s, Vec::with_capacity(vals.len() * indices.len()))
            });
            if entry.0[1..] != shape[..] || entry.1.len() != n * vals.len() {
                return Err(DataError::Inconsistent(format!(
                    "`{key}` of frame {i} has shape {shape:?}, other rows {:?}",
                    &entry.0[1..]
                )));
            }
            entry.1.extend_from_slice(&vals);
        }
    }
    Ok(Batch { tensors: rows, indices: indices.to_vec(), tasks })
}

fn transform_image(
    shape: &[usize],
    vals: Vec<f32>,
    tf: ImageTransform,
) -> Result<(Vec<usize>, Vec<f32>)> {
    let (lead, chw) = match shape.len() {
        3 => (1, shape),
        4 => (shape[0], &shape[1..]),
        _ => {
            return Err(DataError::InvalidArgument(format!(
                "image of shape {shape:?} is not CHW or TCHW"
            )));
        }
    };
    let (c, h, w) = (chw[0], chw[1], chw[2]);
    match tf {
        ImageTransform::None => Ok((shape.to_vec(), vals)),
        ImageTransform::ImageNet => {
            let mut vals = vals;
            for f in vals.chunks_mut(c * h * w) {
                imagenet_normalize(f, c);
            }
            Ok((shape.to_vec(), vals))
        }
        ImageTransform::SmolVla { size } => {
            let mut out = Vec::with_capacity(lead * c * size * size);
            for f in vals.chunks(c * h * w) {
                out.extend(smolvla_image(f, c, h, w, size));
            }
            let mut s = shape[..shape.len() - 2].to_vec();
            s.extend([size, size]);
            Ok((s, out))
        }
    }
}

/// Iterates the batches of one epoch, built by background workers. Worker `w` builds batches
/// `w, w + W, ...` into its own bounded channel, so the order is fixed by the seed alone and at
/// most `W * (prefetch_per_worker + 1)` batches exist at once.
pub struct BatchLoader {
    ds: Arc<Vec<Arc<LeRobotDataset>>>,
    cfg: Arc<SamplerConfig>,
    /// (dataset, frame indices) of each batch.
    batches: Arc<Vec<(usize, Vec<usize>)>>,
    next: usize,
    receivers: Vec<Receiver<Result<Batch>>>,
    handles: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for BatchLoader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BatchLoader")
            .field("next", &self.next)
            .field("batches", &self.batches.len())
            .finish()
    }
}

impl BatchLoader {
    /// Starts the workers for one epoch over `frames` (global frame indices).
    pub fn new(ds: Arc<LeRobotDataset>, frames: &[usize], cfg: SamplerConfig) -> Result<Self> {
        Self::starting_at(ds, frames, cfg, 0)
    }

    /// As [`BatchLoader::new`], skipping the epoch's first `first` batches without building
    /// them (a resumed run continues mid-epoch with the same order).
    pub fn starting_at(
        ds: Arc<LeRobotDataset>,
        frames: &[usize],
        cfg: SamplerConfig,
        first: usize,
    ) -> Result<Self> {
        Self::of_parts(vec![(ds, frames)], cfg, first)
    }

    /// One epoch over several datasets (`(dataset, its frames)`), batched and ordered by
    /// [`epoch_batches_of_parts`], skipping the first `first` batches.
    pub fn of_parts(
        parts: Vec<(Arc<LeRobotDataset>, &[usize])>,
        cfg: SamplerConfig,
        first: usize,
    ) -> Result<Self> {
        for (ds, frames) in &parts {
            if let Some(&bad) = frames.iter().find(|&&i| i >= ds.len()) {
                return Err(DataError::IndexOutOfRange { index: bad, len: ds.len() });
            }
        }
        let frames: Vec<&[usize]> = parts.iter().map(|p| p.1).collect();
        let mut all = epoch_batches_of_parts(&frames, &cfg);
        all.drain(..first.min(all.len()));
        let ds: Arc<Vec<Arc<LeRobotDataset>>> = Arc::new(parts.into_iter().map(|p| p.0).collect());
        let batches = Arc::new(all);
        let cfg = Arc::new(cfg);
        let mut receivers = Vec::new();
        let mut handles = Vec::new();
        let workers = cfg.num_workers.min(batches.len());
        for w in 0..workers {
            let (tx, rx): (SyncSender<Result<Batch>>, _) =
                sync_channel(cfg.prefetch_per_worker.max(1));
            let (ds, cfg, batches) = (ds.clone(), cfg.clone(), batches.clone());
            let handle = std::thread::Builder::new()
                .name(format!("covla-data-prefetch-{w}"))
                .spawn(move || {
                    let mut b = w;
                    while b < batches.len() {
                        let (k, idx) = &batches[b];
                        // A closed channel means the loader was dropped: stop quietly.
                        if tx.send(build_batch(&ds[*k], idx, &cfg)).is_err() {
                            return;
                        }
                        b += workers;
                    }
                })
                .map_err(|e| {
                    DataError::InvalidArgument(format!("cannot start prefetch thread: {e}"))
                })?;
            receivers.push(rx);
            handles.push(handle);
        }
        Ok(Self { ds, cfg, batches, next: 0, receivers, handles })
    }

    /// Batches in this epoch.
    pub fn num_batches(&self) -> usize {
        self.batches.len()
    }
}

impl Iterator for BatchLoader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.batches.len() {
            return None;
        }
        let b = self.next;
        self.next += 1;
        if self.receivers.is_empty() {
            let (k, idx) = &self.batches[b];
            return Some(build_batch(&self.ds[*k], idx, &self.cfg));
        }
        let rx = &self.receivers[b % self.receivers.len()];
        Some(rx.recv().unwrap_or_else(|_| {
            Err(DataError::InvalidArgument(format!("prefetch worker for batch {b} stopped")))
        }))
    }
}

impl Drop for BatchLoader {
    fn drop(&mut self) {
        // Closing the channels unblocks workers waiting to send; then they exit.
        self.receivers.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_are_batched_apart_and_interleaved_by_the_seed() {
        let cfg = SamplerConfig { batch_size: 3, seed: 5, ..SamplerConfig::default() };
        let a: Vec<usize> = (0..10).collect();
        let b: Vec<usize> = (0..7).collect();
        let one = epoch_batches_of_parts(&[&a], &cfg);
        let plain: Vec<(usize, Vec<usize>)> =
            epoch_batches(&a, &cfg).into_iter().map(|x| (0, x)).collect();
        assert_eq!(one, plain);
        let two = epoch_batches_of_parts(&[&a, &b], &cfg);
        assert_eq!(two, epoch_batches_of_parts(&[&a, &b], &cfg));
        assert_eq!(two.len(), 4 + 3);
        for (k, frames) in [(0, &a), (1, &b)] {
            let mut got: Vec<usize> =
                two.iter().filter(|(p, _)| *p == k).flat_map(|(_, x)| x.clone()).collect();
            got.sort_unstable();
            assert_eq!(&got, frames);
        }
        // Interleaved, not one dataset after the other, and another epoch another order.
        let tags: Vec<usize> = two.iter().map(|(k, _)| *k).collect();
        assert_ne!(tags, [0, 0, 0, 0, 1, 1, 1]);
        let next = epoch_batches_of_parts(&[&a, &b], &SamplerConfig { epoch: 1, ..cfg.clone() });
        assert_ne!(next, two);
    }
}
