//! Named parameter sets: the unit that federated strategies exchange and keep as state.
//!
//! A [`ParamSet`] is an ordered list of named tensors, each with a shape, an element type
//! ([`DType`]) and a [`Role`] (full weight, LoRA factor, SoRA gate, frozen). It reads and writes
//! the safetensors format, streaming, so a multi-gigabyte set is never held twice, and it
//! offers fused elementwise kernels ([`ops`]) that touch every operand once, in parallel.
//!
//! The crate deliberately knows nothing of any tensor engine: policies convert to and from it
//! at the edge, and the algorithms stay testable on plain numbers.

mod data;
mod error;
pub mod ops;
mod set;
pub mod st;

pub use data::{DType, Data, DataMut, DataRef};
pub use error::ParamError;
pub use set::{ParamSet, ParamSpec, Role, Tensor, TensorSpec};
