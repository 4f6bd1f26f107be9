//! A client's training batches: epochs of covla-data's prefetching loader over the client's
//! frames, normalised on the loader threads, then tokenised, moved to the policy's device and
//! through the policy's own pipeline steps (X-VLA: ImageNet normalisation, domain id).

use std::sync::Arc;

use covla_data::LeRobotDataset;
use covla_data::sampler::{BatchLoader, SamplerConfig};
use covla_policies::nn::Device;
use covla_policies::processor::ModelSteps;
use covla_policies::smolvla::Batch;
use covla_policies::smolvla::policy::{OBS_TOKEN_MASK, OBS_TOKENS};
use covla_policies::tokenizer::LanguageTokenizer;
use covla_policies::train::{BatchSource, batch_from_host};
use covla_policies::{PolicyError, Result};

/// Batches of one client's frames, epoch after epoch, with a seeded order. The frames may
/// span several datasets (the centralized baseline over a split by dataset); each batch then
/// comes from one of them.
pub struct DatasetSource {
    /// (dataset, its frames), never empty.
    parts: Vec<(Arc<LeRobotDataset>, Vec<usize>)>,
    cfg: SamplerConfig,
    tokenizer: Arc<LanguageTokenizer>,
    device: Device,
    loader: Option<BatchLoader>,
    /// Epoch of the loader in progress (or the next to start).
    epoch: u64,
    /// Batches taken from that epoch.
    consumed: usize,
    /// Dataset key -> policy key.
    rename: covla_policies::features::RenameMap,
    /// The policy's own pipeline steps.
    steps: ModelSteps,
}

impl std::fmt::Debug for DatasetSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetSource")
            .field("frames", &self.num_samples())
            .field("epoch", &self.epoch)
            .field("consumed", &self.consumed)
            .finish()
    }
}

impl DatasetSource {
    /// A source over `frames` of `ds`; `cfg.epoch` is where the epoch count starts.
    pub fn new(
        ds: Arc<LeRobotDataset>,
        frames: Vec<usize>,
        cfg: SamplerConfig,
        tokenizer: Arc<LanguageTokenizer>,
        device: Device,
    ) -> Result<Self> {
        Self::of_parts(vec![(ds, frames)], cfg, tokenizer, device)
    }

    /// A source over frames of several datasets (`(dataset, its frames)`).
    pub fn of_parts(
        parts: Vec<(Arc<LeRobotDataset>, Vec<usize>)>,
        cfg: SamplerConfig,
        tokenizer: Arc<LanguageTokenizer>,
        device: Device,
    ) -> Result<Self> {
        if parts.is_empty() || parts.iter().any(|p| p.1.is_empty()) {
            return Err(PolicyError::Input("a client has no training frames".into()));
        }
        let epoch = cfg.epoch;
        Ok(Self {
            parts,
            cfg,
            tokenizer,
            device,
            loader: None,
            epoch,
            consumed: 0,
            rename: Default::default(),
            steps: ModelSteps::default(),
        })
    }

    /// Batches with each dataset feature key in `rename` under its policy key.
    pub fn renamed(mut self, rename: covla_policies::features::RenameMap) -> Self {
        self.rename = rename;
        self
    }

    /// Batches through the policy's own pipeline steps.
    pub fn with_steps(mut self, steps: ModelSteps) -> Self {
        self.steps = steps;
        self
    }

    /// Where the next batch comes from: (epoch, batches already taken from it).
    pub fn position(&self) -> (u64, usize) {
        (self.epoch, self.consumed)
    }

    /// Continues from a [`DatasetSource::position`] (a resumed run sees the same batches).
    pub fn seek(&mut self, epoch: u64, consumed: usize) {
        self.loader = None;
        self.epoch = epoch;
        self.consumed = consumed;
    }

    fn start_epoch(&mut self) -> Result<()> {
        let cfg = SamplerConfig { epoch: self.epoch, ..self.cfg.clone() };
        let parts = self.parts.iter().map(|(ds, f)| (ds.clone(), f.as_slice())).collect();
        let loader = BatchLoader::of_parts(parts, cfg, self.consumed)
            .map_err(|e| PolicyError::Input(e.to_string()))?;
        self.loader = Some(loader);
        Ok(())
    }

    /// A fixed batch of evenly spaced frames (a client's evaluation batch; of the first
    /// dataset when the frames span several).
    pub fn fixed_batch(&self, size: usize) -> Result<Batch> {
        let (ds, frames) = &self.parts[0];
        let n = size.min(frames.len());
        // Evenly spaced frames, so the batch spans the client's episodes.
        let idx: Vec<usize> = (0..n).map(|i| frames[i * frames.len() / n]).collect();
        let b = covla_data::sampler::build_batch(ds, &idx, &self.cfg)
            .map_err(|e| PolicyError::Input(e.to_string()))?;
        self.to_device(&b)
    }

    fn to_device(&self, b: &covla_data::sampler::Batch) -> Result<Batch> {
        let mut out = batch_from_host(b, self.device)?;
        for (from, to) in &self.rename {
            if let Some(t) = out.remove(from) {
                out.insert(to.clone(), t);
            }
        }
        let tasks: Vec<&str> = b.tasks.iter().map(String::as_str).collect();
        let (ids, mask) = self.tokenizer.tokenize(&tasks)?;
        out.insert(OBS_TOKENS.into(), ids.f_to_device(self.device.tch())?);
        out.insert(OBS_TOKEN_MASK.into(), mask.f_to_device(self.device.tch())?);
        self.steps.apply(&mut out)?;
        Ok(out)
    }
}

impl BatchSource for DatasetSource {
    fn next_batch(&mut self) -> Result<Batch> {
        for _ in 0..2 {
            if self.loader.is_none() {
                self.start_epoch()?;
            }
            if let Some(l) = &mut self.loader {
                match l.next() {
                    Some(b) => {
                        let b = b.map_err(|e| PolicyError::Input(e.to_string()))?;
                        self.consumed += 1;
                        return self.to_device(&b);
                    }
                    None => {
                        self.loader = None;
                        self.epoch += 1;
                        self.consumed = 0;
                    }
                }
            }
        }
        Err(PolicyError::Input("the client's loader yields no batches".into()))
    }

    fn num_samples(&self) -> u64 {
        self.parts.iter().map(|p| p.1.len() as u64).sum()
    }
}
