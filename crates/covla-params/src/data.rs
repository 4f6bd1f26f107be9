use half::bf16;

/// Element type of a tensor, named as safetensors names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    /// IEEE single precision.
    F32,
    /// bfloat16: the storage type of VLA weights on GPUs.
    BF16,
    /// IEEE double precision: for exact convex tests and high-precision server state.
    F64,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::BF16 => 2,
            Self::F64 => 8,
        }
    }

    /// The safetensors header name (`"F32"`, `"BF16"`, `"F64"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::F32 => "F32",
            Self::BF16 => "BF16",
            Self::F64 => "F64",
        }
    }

    /// Parses a safetensors dtype name; `None` for types a parameter set cannot hold.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "F32" => Some(Self::F32),
            "BF16" => Some(Self::BF16),
            "F64" => Some(Self::F64),
            _ => None,
        }
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The elements of one tensor, flat and row-major.
#[derive(Debug, Clone, PartialEq)]
pub enum Data {
    /// f32 elements.
    F32(Vec<f32>),
    /// bf16 elements.
    BF16(Vec<bf16>),
    /// f64 elements.
    F64(Vec<f64>),
}

impl Data {
    /// `n` zeros of the given type.
    pub fn zeros(dtype: DType, n: usize) -> Self {
        match dtype {
            DType::F32 => Self::F32(vec![0.0; n]),
            DType::BF16 => Self::BF16(vec![bf16::ZERO; n]),
            DType::F64 => Self::F64(vec![0.0; n]),
        }
    }

    /// Converts f64 values into the given type (rounding to nearest).
    pub fn from_f64(dtype: DType, v: &[f64]) -> Self {
        match dtype {
            DType::F32 => Self::F32(v.iter().map(|&x| x as f32).collect()),
            DType::BF16 => Self::BF16(v.iter().map(|&x| bf16::from_f64(x)).collect()),
            DType::F64 => Self::F64(v.to_vec()),
        }
    }

    /// Element type.
    pub fn dtype(&self) -> DType {
        match self {
            Self::F32(_) => DType::F32,
            Self::BF16(_) => DType::BF16,
            Self::F64(_) => DType::F64,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::BF16(v) => v.len(),
            Self::F64(v) => v.len(),
        }
    }

    /// True when there are no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Element `i` widened to f64; `None` past the end.
    pub fn get(&self, i: usize) -> Option<f64> {
        match self {
            Self::F32(v) => v.get(i).map(|&x| f64::from(x)),
            Self::BF16(v) => v.get(i).map(|&x| x.to_f64()),
            Self::F64(v) => v.get(i).copied(),
        }
    }

    /// All elements widened to f64.
    pub fn to_f64_vec(&self) -> Vec<f64> {
        let mut out = vec![0.0; self.len()];
        self.as_ref().load(0, &mut out);
        out
    }

    /// The same values in another element type.
    pub fn cast(&self, dtype: DType) -> Self {
        if dtype == self.dtype() {
            return self.clone();
        }
        Self::from_f64(dtype, &self.to_f64_vec())
    }

    /// The little-endian bytes of the elements (what safetensors stores).
    pub fn to_le_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.len() * self.dtype().size());
        self.write_le(&mut out);
        out
    }

    pub(crate) fn write_le(&self, out: &mut Vec<u8>) {
        match self {
            Self::F32(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            Self::BF16(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            Self::F64(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        }
    }

    /// Decodes little-endian bytes; the byte count must be a multiple of the element size.
    pub fn from_le_bytes(dtype: DType, bytes: &[u8]) -> Option<Self> {
        if !bytes.len().is_multiple_of(dtype.size()) {
            return None;
        }
        Some(match dtype {
            DType::F32 => Self::F32(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            ),
            DType::BF16 => Self::BF16(
                bytes.chunks_exact(2).map(|c| bf16::from_le_bytes([c[0], c[1]])).collect(),
            ),
            DType::F64 => Self::F64(
                bytes
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                    .collect(),
            ),
        })
    }

    /// A borrowed view.
    pub fn as_ref(&self) -> DataRef<'_> {
        match self {
            Self::F32(v) => DataRef::F32(v),
            Self::BF16(v) => DataRef::BF16(v),
            Self::F64(v) => DataRef::F64(v),
        }
    }

    /// A mutable borrowed view.
    pub fn as_mut(&mut self) -> DataMut<'_> {
        match self {
            Self::F32(v) => DataMut::F32(v),
            Self::BF16(v) => DataMut::BF16(v),
            Self::F64(v) => DataMut::F64(v),
        }
    }
}

/// A borrowed run of elements of any type.
#[derive(Debug, Clone, Copy)]
pub enum DataRef<'a> {
    /// f32 elements.
    F32(&'a [f32]),
    /// bf16 elements.
    BF16(&'a [bf16]),
    /// f64 elements.
    F64(&'a [f64]),
}

impl<'a> DataRef<'a> {
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::BF16(v) => v.len(),
            Self::F64(v) => v.len(),
        }
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Widens `out.len()` elements starting at `start` into `out`.
    #[inline]
    pub fn load(&self, start: usize, out: &mut [f64]) {
        let n = out.len();
        match self {
            Self::F32(v) => {
                for (o, &x) in out.iter_mut().zip(&v[start..start + n]) {
                    *o = f64::from(x);
                }
            }
            Self::BF16(v) => {
                for (o, &x) in out.iter_mut().zip(&v[start..start + n]) {
                    *o = x.to_f64();
                }
            }
            Self::F64(v) => out.copy_from_slice(&v[start..start + n]),
        }
    }

    /// Splits into consecutive pieces of `piece` elements (the last may be shorter).
    pub(crate) fn pieces(self, piece: usize) -> Vec<DataRef<'a>> {
        match self {
            Self::F32(v) => v.chunks(piece).map(DataRef::F32).collect(),
            Self::BF16(v) => v.chunks(piece).map(DataRef::BF16).collect(),
            Self::F64(v) => v.chunks(piece).map(DataRef::F64).collect(),
        }
    }
}

/// A mutable borrowed run of elements of any type.
#[derive(Debug)]
pub enum DataMut<'a> {
    /// f32 elements.
    F32(&'a mut [f32]),
    /// bf16 elements.
    BF16(&'a mut [bf16]),
    /// f64 elements.
    F64(&'a mut [f64]),
}

impl<'a> DataMut<'a> {
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::BF16(v) => v.len(),
            Self::F64(v) => v.len(),
        }
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Widens `out.len()` elements starting at `start` into `out`.
    #[inline]
    pub fn load(&self, start: usize, out: &mut [f64]) {
        match self {
            Self::F32(v) => DataRef::F32(v).load(start, out),
            Self::BF16(v) => DataRef::BF16(v).load(start, out),
            Self::F64(v) => DataRef::F64(v).load(start, out),
        }
    }

    /// Narrows `src` into the elements starting at `start` (round to nearest).
    #[inline]
    pub fn store(&mut self, start: usize, src: &[f64]) {
        let n = src.len();
        match self {
            Self::F32(v) => {
                for (o, &x) in v[start..start + n].iter_mut().zip(src) {
                    *o = x as f32;
                }
            }
            Self::BF16(v) => {
                for (o, &x) in v[start..start + n].iter_mut().zip(src) {
                    *o = bf16::from_f64(x);
                }
            }
            Self::F64(v) => v[start..start + n].copy_from_slice(src),
        }
    }

    pub(crate) fn pieces(self, piece: usize) -> Vec<DataMut<'a>> {
        match self {
            Self::F32(v) => v.chunks_mut(piece).map(DataMut::F32).collect(),
            Self::BF16(v) => v.chunks_mut(piece).map(DataMut::BF16).collect(),
            Self::F64(v) => v.chunks_mut(piece).map(DataMut::F64).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_round_trip_every_dtype() {
        let v = [1.5, -2.25, 3.0e-3, 0.0];
        for dt in [DType::F32, DType::BF16, DType::F64] {
            let d = Data::from_f64(dt, &v);
            let back = Data::from_le_bytes(dt, &d.to_le_bytes()).unwrap();
            assert_eq!(back, d);
        }
        assert!(Data::from_le_bytes(DType::F32, &[0, 1, 2]).is_none());
    }

    #[test]
    fn bf16_rounds_to_nearest() {
        let d = Data::from_f64(DType::BF16, &[1.0 + 1.0 / 512.0]);
        // bf16 keeps 7 mantissa bits: the spacing near 1 is 2^-7, so 1 + 2^-9 rounds down,
        // and 1 + 1.5 * 2^-7 is a tie that goes to the even mantissa, 1 + 2^-6.
        assert_eq!(d.get(0), Some(1.0));
        let d = Data::from_f64(DType::BF16, &[1.0 + 3.0 / 256.0]);
        assert_eq!(d.get(0), Some(1.0 + 1.0 / 64.0));
    }
}
