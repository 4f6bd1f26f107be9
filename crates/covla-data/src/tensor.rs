//! Plain row-major tensors returned by the dataset (no torch dependency).

/// Element type of a [`Tensor`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum DType {
    /// float32.
    F32,
    /// float64.
    F64,
    /// int64.
    I64,
    /// bool (one byte per value when serialised).
    Bool,
}

impl DType {
    /// The safetensors dtype name ("F32", "F64", "I64", "BOOL").
    pub fn safetensors_name(self) -> &'static str {
        match self {
            Self::F32 => "F32",
            Self::F64 => "F64",
            Self::I64 => "I64",
            Self::Bool => "BOOL",
        }
    }

    /// The torch / numpy name ("float32", "float64", "int64", "bool").
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "float32",
            Self::F64 => "float64",
            Self::I64 => "int64",
            Self::Bool => "bool",
        }
    }
}

/// Tensor values.
#[derive(Debug, Clone, PartialEq)]
pub enum TensorData {
    /// float32 values.
    F32(Vec<f32>),
    /// float64 values.
    F64(Vec<f64>),
    /// int64 values.
    I64(Vec<i64>),
    /// Booleans.
    Bool(Vec<bool>),
}

/// A row-major tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Shape; `[]` is a scalar.
    pub shape: Vec<usize>,
    /// Values, `shape.iter().product()` of them.
    pub data: TensorData,
}

impl Tensor {
    /// A float32 tensor.
    pub fn f32(shape: Vec<usize>, values: Vec<f32>) -> Self {
        Self { shape, data: TensorData::F32(values) }
    }

    /// An int64 tensor.
    pub fn i64(shape: Vec<usize>, values: Vec<i64>) -> Self {
        Self { shape, data: TensorData::I64(values) }
    }

    /// A bool tensor.
    pub fn bool(shape: Vec<usize>, values: Vec<bool>) -> Self {
        Self { shape, data: TensorData::Bool(values) }
    }

    /// Element type.
    pub fn dtype(&self) -> DType {
        match self.data {
            TensorData::F32(_) => DType::F32,
            TensorData::F64(_) => DType::F64,
            TensorData::I64(_) => DType::I64,
            TensorData::Bool(_) => DType::Bool,
        }
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        match &self.data {
            TensorData::F32(v) => v.len(),
            TensorData::F64(v) => v.len(),
            TensorData::I64(v) => v.len(),
            TensorData::Bool(v) => v.len(),
        }
    }

    /// The float32 values, if this is a float32 tensor.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            TensorData::F32(v) => Some(v),
            _ => None,
        }
    }

    /// The int64 values, if this is an int64 tensor.
    pub fn as_i64(&self) -> Option<&[i64]> {
        match &self.data {
            TensorData::I64(v) => Some(v),
            _ => None,
        }
    }

    /// The bool values, if this is a bool tensor.
    pub fn as_bool(&self) -> Option<&[bool]> {
        match &self.data {
            TensorData::Bool(v) => Some(v),
            _ => None,
        }
    }

    /// All values converted to f32 (bool gives 0/1).
    pub fn to_f32_vec(&self) -> Vec<f32> {
        match &self.data {
            TensorData::F32(v) => v.clone(),
            TensorData::F64(v) => v.iter().map(|&x| x as f32).collect(),
            TensorData::I64(v) => v.iter().map(|&x| x as f32).collect(),
            TensorData::Bool(v) => v.iter().map(|&x| f32::from(u8::from(x))).collect(),
        }
    }

    /// Little-endian bytes, as safetensors stores them.
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match &self.data {
            TensorData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            TensorData::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            TensorData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            TensorData::Bool(v) => v.iter().map(|&x| u8::from(x)).collect(),
        }
    }

    /// Stacks equally shaped tensors of one dtype along a new leading axis.
    pub fn stack(items: &[Tensor]) -> Option<Tensor> {
        let first = items.first()?;
        let mut shape = vec![items.len()];
        shape.extend_from_slice(&first.shape);
        if items.iter().any(|t| t.shape != first.shape || t.dtype() != first.dtype()) {
            return None;
        }
        let data = match &first.data {
            TensorData::F32(_) => TensorData::F32(
                items.iter().filter_map(Tensor::as_f32).flatten().copied().collect(),
            ),
            TensorData::F64(_) => TensorData::F64(
                items
                    .iter()
                    .filter_map(|t| match &t.data {
                        TensorData::F64(v) => Some(v),
                        _ => None,
                    })
                    .flatten()
                    .copied()
                    .collect(),
            ),
            TensorData::I64(_) => TensorData::I64(
                items.iter().filter_map(Tensor::as_i64).flatten().copied().collect(),
            ),
            TensorData::Bool(_) => TensorData::Bool(
                items.iter().filter_map(Tensor::as_bool).flatten().copied().collect(),
            ),
        };
        Some(Tensor { shape, data })
    }
}
