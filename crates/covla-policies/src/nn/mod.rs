//! covla's thin module layer over the tensor engine (libtorch through tch).
//!
//! Models are written against these types only: a [`ParamStore`] of named variables whose names
//! are the checkpoint keys, and layers ([`Linear`], [`RmsNorm`], [`LayerNorm`], [`Embedding`],
//! [`PatchConv`]) that register their variables under a path and run PyTorch's own kernels.
//! Another engine would re-implement this module and leave the models alone.

mod convert;
mod layers;
mod store;

pub use convert::{dtype_of_kind, kind_of_dtype, paramset_tensor, tensor_from_param};
pub use layers::{Conv2d, Embedding, LayerNorm, Linear, LoraAdapter, PatchConv, RmsNorm};
pub use store::{Init, Param, ParamStore};

/// The engine's tensor type.
pub type Tensor = tch::Tensor;
/// The engine's element types.
pub type Kind = tch::Kind;

/// Where tensors live. CPU and CUDA run the same code; only this value differs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    /// Host memory.
    #[default]
    Cpu,
    /// A CUDA device by ordinal.
    Cuda(usize),
}

impl Device {
    /// CUDA device 0 when libtorch sees one, else the CPU.
    pub fn cuda_if_available() -> Self {
        if tch::Cuda::is_available() { Self::Cuda(0) } else { Self::Cpu }
    }

    /// Parses `cpu`, `cuda` or `cuda:N`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "cpu" => Some(Self::Cpu),
            "cuda" => Some(Self::Cuda(0)),
            _ => s.strip_prefix("cuda:").and_then(|n| n.parse().ok()).map(Self::Cuda),
        }
    }

    /// The engine's device.
    pub fn tch(self) -> tch::Device {
        match self {
            Self::Cpu => tch::Device::Cpu,
            Self::Cuda(i) => tch::Device::Cuda(i),
        }
    }
}

/// Number of CUDA devices libtorch sees (0 without a GPU or without libtorch_cuda linked).
pub fn cuda_device_count() -> usize {
    usize::try_from(tch::Cuda::device_count()).unwrap_or(0)
}

/// Sets libtorch's intra-op thread count.
pub fn set_num_threads(n: usize) {
    tch::set_num_threads(i32::try_from(n).unwrap_or(i32::MAX));
}

/// Seeds libtorch's global generators (CPU and CUDA).
pub fn manual_seed(seed: u64) {
    tch::manual_seed(seed as i64);
}

static GLOBAL_GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());

thread_local! {
    /// How many [`GeneratorGuard`]s this thread holds (the lock is reentrant).
    static GENERATOR_DEPTH: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Held use of libtorch's global generator; see [`global_generator_lock`].
#[derive(Debug)]
pub struct GeneratorGuard {
    _inner: Option<std::sync::MutexGuard<'static, ()>>,
}

impl Drop for GeneratorGuard {
    fn drop(&mut self) {
        GENERATOR_DEPTH.with(|d| d.set(d.get().saturating_sub(1)));
    }
}

/// Exclusive use of libtorch's global generator (tch has no per-call generators): whoever
/// seeds it or draws from it (a model's random initialisation, fresh adapters, X-VLA's dropout
/// masks of one training step) holds this, so work on other threads cannot interleave with a
/// seed and its draws. Reentrant on one thread.
pub fn global_generator_lock() -> GeneratorGuard {
    let depth = GENERATOR_DEPTH.with(|d| {
        let v = d.get();
        d.set(v + 1);
        v
    });
    let inner = (depth == 0)
        .then(|| GLOBAL_GENERATOR.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
    GeneratorGuard { _inner: inner }
}
