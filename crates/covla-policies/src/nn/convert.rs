//! Conversions between covla parameter tensors and engine tensors, byte-exact both ways.

use covla_params::{DType, Data, Role};

use super::{Device, Kind, Tensor};
use crate::{PolicyError, Result};

/// The engine kind of a parameter dtype.
pub fn kind_of_dtype(d: DType) -> Kind {
    match d {
        DType::F32 => Kind::Float,
        DType::BF16 => Kind::BFloat16,
        DType::F64 => Kind::Double,
    }
}

/// The parameter dtype of an engine kind, if a parameter set can hold it.
pub fn dtype_of_kind(k: Kind) -> Option<DType> {
    match k {
        Kind::Float => Some(DType::F32),
        Kind::BFloat16 => Some(DType::BF16),
        Kind::Double => Some(DType::F64),
        _ => None,
    }
}

/// An engine tensor (on `device`) holding the same bits as a parameter tensor.
pub fn tensor_from_param(t: &covla_params::Tensor, device: Device) -> Result<Tensor> {
    let shape: Vec<i64> = t.shape().iter().map(|&d| d as i64).collect();
    let kind = kind_of_dtype(t.dtype());
    let bytes = t.data().to_le_bytes();
    Ok(Tensor::f_from_data_size(&bytes, &shape, kind)?.f_to_device(device.tch())?)
}

/// A parameter tensor with the same bits as an engine tensor (copied to the host).
pub fn paramset_tensor(name: &str, t: &Tensor, role: Role) -> Result<covla_params::Tensor> {
    let dtype = dtype_of_kind(t.kind()).ok_or_else(|| {
        PolicyError::Input(format!("`{name}` has kind {:?}, not a parameter type", t.kind()))
    })?;
    let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
    let t = t.f_detach()?.f_to_device(tch::Device::Cpu)?.f_contiguous()?;
    let n = t.numel();
    let mut bytes = vec![0u8; n * dtype.size()];
    t.f_copy_data_u8(&mut bytes, n)?;
    let data = Data::from_le_bytes(dtype, &bytes).ok_or_else(|| {
        PolicyError::Input(format!("`{name}`: {} bytes for {n} elements", bytes.len()))
    })?;
    Ok(covla_params::Tensor::new(name, shape, role, data)?)
}
