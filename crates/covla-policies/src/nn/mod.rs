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
