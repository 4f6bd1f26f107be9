use std::collections::HashMap;
use std::sync::Arc;

use crate::{DType, Data, ParamError};

/// What a tensor is to the federated strategies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// A trainable weight of the model itself.
    Full,
    /// LoRA down-projection `A` (rank x in).
    LoraA,
    /// LoRA up-projection `B` (out x rank).
    LoraB,
    /// SoRA gate vector (rank), soft-thresholded by the server.
    SoraGate,
    /// A weight that is not trained locally (it may still be broadcast, e.g. FLoRA's merged base).
    Frozen,
}

impl Role {
    /// Name used in safetensors metadata.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::LoraA => "lora_a",
            Self::LoraB => "lora_b",
            Self::SoraGate => "sora_gate",
            Self::Frozen => "frozen",
        }
    }

    /// Parses [`Role::as_str`] output.
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "full" => Self::Full,
            "lora_a" => Self::LoraA,
            "lora_b" => Self::LoraB,
            "sora_gate" => Self::SoraGate,
            "frozen" => Self::Frozen,
            _ => return None,
        })
    }

    /// The role PEFT-style names imply (`lora_A`, `lora_B`, `lora_gate`), else [`Role::Full`].
    pub fn infer(name: &str) -> Self {
        if name.contains("lora_A") {
            Self::LoraA
        } else if name.contains("lora_B") {
            Self::LoraB
        } else if name.contains("lora_gate") {
            Self::SoraGate
        } else {
            Self::Full
        }
    }

    /// True for roles the local optimiser updates.
    pub fn is_trainable(self) -> bool {
        !matches!(self, Self::Frozen)
    }
}

/// One tensor of a parameter set.
///
/// The elements are shared copy-on-write: a clone (a checkpoint's snapshot of the server's
/// per-client state, a check of an upload) costs no copy of the values, and the first write
/// through either copy gives that copy its own.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    role: Role,
    data: Arc<Data>,
}

impl Tensor {
    /// Builds a tensor, checking that the data fills the shape.
    pub fn new(name: &str, shape: Vec<usize>, role: Role, data: Data) -> Result<Self, ParamError> {
        let expected = numel(&shape).ok_or_else(|| ParamError::ShapeMismatch {
            name: name.into(),
            shape: shape.clone(),
            expected: usize::MAX,
            actual: data.len(),
        })?;
        if expected != data.len() {
            return Err(ParamError::ShapeMismatch {
                name: name.into(),
                shape,
                expected,
                actual: data.len(),
            });
        }
        Ok(Self { shape, role, data: Arc::new(data) })
    }

    /// Dimensions, outermost first.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Role.
    pub fn role(&self) -> Role {
        self.role
    }

    /// Element type.
    pub fn dtype(&self) -> DType {
        self.data.dtype()
    }

    /// Element count.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// The elements.
    pub fn data(&self) -> &Data {
        &self.data
    }

    /// The elements, mutable in place (the length cannot change through this view).
    pub fn data_mut(&mut self) -> crate::data::DataMut<'_> {
        Arc::make_mut(&mut self.data).as_mut()
    }

    /// Whether `self` and `other` hold the same buffer (a clone not yet written to).
    pub fn shares_data(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.data, &other.data)
    }

    /// Replaces the elements, checking the length.
    pub fn set_data(&mut self, name: &str, data: Data) -> Result<(), ParamError> {
        if data.len() != self.data.len() {
            return Err(ParamError::ShapeMismatch {
                name: name.into(),
                shape: self.shape.clone(),
                expected: self.data.len(),
                actual: data.len(),
            });
        }
        self.data = Arc::new(data);
        Ok(())
    }

    /// Elements widened to f64.
    pub fn to_f64_vec(&self) -> Vec<f64> {
        self.data.to_f64_vec()
    }

    /// This tensor's layout.
    pub fn spec(&self, name: &str) -> TensorSpec {
        TensorSpec {
            name: name.into(),
            shape: self.shape.clone(),
            dtype: self.dtype(),
            role: self.role,
        }
    }
}

/// Product of dimensions; `None` on overflow.
pub(crate) fn numel(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

/// Name, shape, dtype and role of one tensor, without its data.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// Tensor name.
    pub name: String,
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Element type.
    pub dtype: DType,
    /// Role.
    pub role: Role,
}

/// The layout of a parameter set: what an upload must look like.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ParamSpec {
    /// Tensors in order.
    pub tensors: Vec<TensorSpec>,
}

impl ParamSpec {
    /// Total element count.
    pub fn numel(&self) -> usize {
        self.tensors.iter().map(|t| numel(&t.shape).unwrap_or(usize::MAX)).sum()
    }

    /// Total data bytes.
    pub fn nbytes(&self) -> usize {
        self.tensors.iter().map(|t| numel(&t.shape).unwrap_or(0) * t.dtype.size()).sum()
    }
}

/// An ordered set of named tensors.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ParamSet {
    entries: Vec<(String, Tensor)>,
    index: HashMap<String, usize>,
}

impl ParamSet {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends a tensor; names must be unique.
    pub fn push(&mut self, name: impl Into<String>, tensor: Tensor) -> Result<(), ParamError> {
        let name = name.into();
        if self.index.contains_key(&name) {
            return Err(ParamError::Duplicate(name));
        }
        self.index.insert(name.clone(), self.entries.len());
        self.entries.push((name, tensor));
        Ok(())
    }

    /// Appends a tensor built from parts.
    pub fn insert(
        &mut self,
        name: impl Into<String>,
        shape: Vec<usize>,
        role: Role,
        data: Data,
    ) -> Result<(), ParamError> {
        let name = name.into();
        let t = Tensor::new(&name, shape, role, data)?;
        self.push(name, t)
    }

    /// The tensor called `name`.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.index.get(name).map(|&i| &self.entries[i].1)
    }

    /// The tensor called `name`, or a [`ParamError::Missing`].
    pub fn require(&self, name: &str) -> Result<&Tensor, ParamError> {
        self.get(name).ok_or_else(|| ParamError::Missing(name.into()))
    }

    /// The tensor called `name`, mutable.
    pub fn get_mut(&mut self, name: &str) -> Option<&mut Tensor> {
        self.index.get(name).map(|&i| &mut self.entries[i].1)
    }

    /// Tensors in order, with names.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.entries.iter().map(|(n, t)| (n.as_str(), t))
    }

    /// Tensors in order, mutable.
    pub fn iter_mut(&mut self) -> impl Iterator<Item = (&str, &mut Tensor)> {
        self.entries.iter_mut().map(|(n, t)| (n.as_str(), t))
    }

    /// Names in order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|(n, _)| n.as_str())
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Total element count.
    pub fn numel(&self) -> usize {
        self.entries.iter().map(|(_, t)| t.numel()).sum()
    }

    /// Total data bytes.
    pub fn nbytes(&self) -> usize {
        self.entries.iter().map(|(_, t)| t.numel() * t.dtype().size()).sum()
    }

    /// The layout, without data.
    pub fn spec(&self) -> ParamSpec {
        ParamSpec { tensors: self.entries.iter().map(|(n, t)| t.spec(n)).collect() }
    }

    /// Checks that this set has exactly the layout `spec` (names, order-free; shapes; dtypes;
    /// roles), listing every difference. `context` is prefixed to the message.
    pub fn check_layout(&self, spec: &ParamSpec, context: &str) -> Result<(), ParamError> {
        let mut problems = Vec::new();
        for want in &spec.tensors {
            match self.get(&want.name) {
                None => problems.push(format!("missing `{}`", want.name)),
                Some(t) => {
                    if t.shape() != want.shape.as_slice() {
                        problems.push(format!(
                            "`{}` has shape {:?}, expected {:?}",
                            want.name,
                            t.shape(),
                            want.shape
                        ));
                    }
                    if t.dtype() != want.dtype {
                        problems.push(format!(
                            "`{}` has dtype {}, expected {}",
                            want.name,
                            t.dtype(),
                            want.dtype
                        ));
                    }
                    if t.role() != want.role {
                        problems.push(format!(
                            "`{}` has role {}, expected {}",
                            want.name,
                            t.role().as_str(),
                            want.role.as_str()
                        ));
                    }
                }
            }
        }
        if self.len() != spec.tensors.len() || !problems.is_empty() {
            let known: std::collections::HashSet<&str> =
                spec.tensors.iter().map(|t| t.name.as_str()).collect();
            for n in self.names().filter(|n| !known.contains(n)) {
                problems.push(format!("unexpected `{n}`"));
            }
        }
        if problems.is_empty() {
            return Ok(());
        }
        const SHOWN: usize = 20;
        let more = problems.len().saturating_sub(SHOWN);
        let mut details = problems.into_iter().take(SHOWN).collect::<Vec<_>>().join("; ");
        if more > 0 {
            details.push_str(&format!("; and {more} more"));
        }
        Err(ParamError::Layout { context: context.into(), details })
    }

    /// The same tensors reordered to follow `spec` (the layout must match `spec` exactly).
    pub fn into_order(self, spec: &ParamSpec, context: &str) -> Result<Self, ParamError> {
        self.check_layout(spec, context)?;
        if self.entries.iter().zip(&spec.tensors).all(|((n, _), s)| *n == s.name) {
            return Ok(self);
        }
        let mut by_name: HashMap<String, Tensor> = self.entries.into_iter().collect();
        let mut out = Self::new();
        for s in &spec.tensors {
            let t = by_name.remove(&s.name).ok_or_else(|| ParamError::Missing(s.name.clone()))?;
            out.push(s.name.clone(), t)?;
        }
        Ok(out)
    }

    /// Fails on the first NaN or infinity, naming the tensor and index.
    pub fn check_finite(&self) -> Result<(), ParamError> {
        // The parallel pass answers the common case; the scan below only names the culprit.
        if crate::ops::is_finite(self) {
            return Ok(());
        }
        for (name, t) in self.iter() {
            let bad = match t.data() {
                Data::F32(v) => v.iter().position(|x| !x.is_finite()),
                Data::BF16(v) => v.iter().position(|x| !x.is_finite()),
                Data::F64(v) => v.iter().position(|x| !x.is_finite()),
            };
            if let Some(index) = bad {
                let value = t.data().get(index).unwrap_or(f64::NAN);
                return Err(ParamError::NonFinite { name: name.into(), index, value });
            }
        }
        Ok(())
    }

    /// A copy of the tensors for which `keep` is true, in order.
    pub fn filter(&self, mut keep: impl FnMut(&str, &Tensor) -> bool) -> Self {
        let mut out = Self::new();
        for (n, t) in self.iter() {
            if keep(n, t) {
                out.index.insert(n.to_string(), out.entries.len());
                out.entries.push((n.to_string(), t.clone()));
            }
        }
        out
    }

    /// Zeros with this set's layout, every tensor in `dtype` (or its own when `None`).
    pub fn zeros_like(&self, dtype: Option<DType>) -> Self {
        let mut out = Self::new();
        for (n, t) in self.iter() {
            let data = Data::zeros(dtype.unwrap_or(t.dtype()), t.numel());
            out.index.insert(n.to_string(), out.entries.len());
            out.entries.push((
                n.to_string(),
                Tensor { shape: t.shape.clone(), role: t.role, data: Arc::new(data) },
            ));
        }
        out
    }

    /// The same values, every tensor converted to `dtype`.
    pub fn cast(&self, dtype: DType) -> Self {
        let mut out = self.clone();
        for (_, t) in out.entries.iter_mut() {
            t.data = Arc::new(t.data.cast(dtype));
        }
        out
    }

    /// Copies values from `other` into the tensors of the same name here (layout must match).
    pub fn assign(&mut self, other: &Self) -> Result<(), ParamError> {
        other.check_layout(&self.spec(), " in assign")?;
        for (n, t) in self.entries.iter_mut() {
            if let Some(src) = other.get(n) {
                t.data = Arc::clone(&src.data);
            }
        }
        Ok(())
    }

    /// Every element, tensor after tensor, as one f64 vector.
    pub fn to_flat_f64(&self) -> Vec<f64> {
        let mut v = Vec::with_capacity(self.numel());
        for (_, t) in self.iter() {
            v.extend(t.to_f64_vec());
        }
        v
    }

    /// A copy whose elements, tensor after tensor, are `values` (the inverse of
    /// [`ParamSet::to_flat_f64`]; each tensor keeps its dtype).
    pub fn with_flat_f64(&self, values: &[f64]) -> Result<Self, ParamError> {
        if values.len() != self.numel() {
            return Err(ParamError::Layout {
                context: " (flat values)".into(),
                details: format!("{} values for {} elements", values.len(), self.numel()),
            });
        }
        let mut out = self.clone();
        let mut at = 0;
        for (name, t) in out.entries.iter_mut() {
            let n = t.numel();
            t.set_data(name, crate::Data::from_f64(t.dtype(), &values[at..at + n]))?;
            at += n;
        }
        Ok(out)
    }

    /// Euclidean norm over all elements (accumulated in f64).
    pub fn norm(&self) -> f64 {
        self.iter()
            .map(|(_, t)| t.to_f64_vec().iter().map(|x| x * x).sum::<f64>())
            .sum::<f64>()
            .sqrt()
    }

    /// Euclidean distance to a set of the same layout.
    pub fn distance(&self, other: &Self) -> Result<f64, ParamError> {
        other.check_layout(&self.spec(), " in distance")?;
        let mut acc = 0.0;
        for (n, t) in self.iter() {
            let a = t.to_f64_vec();
            let b = other.require(n)?.to_f64_vec();
            acc += a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>();
        }
        Ok(acc.sqrt())
    }

    /// The same tensor names in the same order with the same element counts (what a fused
    /// pass needs of its operands; dtypes and shapes may differ).
    pub fn same_layout(&self, other: &Self) -> bool {
        self.entries.len() == other.entries.len()
            && self
                .entries
                .iter()
                .zip(&other.entries)
                .all(|((a, x), (b, y))| a == b && x.numel() == y.numel())
    }

    pub(crate) fn entries_mut(&mut self) -> &mut [(String, Tensor)] {
        &mut self.entries
    }

    pub(crate) fn entries(&self) -> &[(String, Tensor)] {
        &self.entries
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set() -> ParamSet {
        let mut p = ParamSet::new();
        p.insert("w", vec![2, 3], Role::Full, Data::F32(vec![1.0; 6])).unwrap();
        p.insert("l.lora_A.weight", vec![1, 3], Role::LoraA, Data::BF16(vec![half::bf16::ONE; 3]))
            .unwrap();
        p
    }

    #[test]
    fn flat_values_round_trip_in_each_tensors_dtype() {
        let p = set();
        let flat = p.to_flat_f64();
        assert_eq!(flat, vec![1.0; 9]);
        let values: Vec<f64> = (0..9).map(f64::from).collect();
        let q = p.with_flat_f64(&values).unwrap();
        assert_eq!(q.to_flat_f64(), values);
        assert_eq!(q.get("l.lora_A.weight").unwrap().dtype(), DType::BF16);
        let e = p.with_flat_f64(&values[..8]).unwrap_err().to_string();
        assert!(e.contains("8 values for 9 elements"), "{e}");
    }

    #[test]
    fn a_clone_shares_its_values_until_either_side_writes() {
        let p = set();
        let mut q = p.clone();
        let (pw, qw) = (p.get("w").unwrap(), q.get("w").unwrap());
        assert!(pw.shares_data(qw), "a clone copied the values");
        if let crate::data::DataMut::F32(v) = q.get_mut("w").unwrap().data_mut() {
            v[0] = 5.0;
        }
        assert!(!p.get("w").unwrap().shares_data(q.get("w").unwrap()));
        assert_eq!(p.get("w").unwrap().data(), &Data::F32(vec![1.0; 6]));
        assert_eq!(q.get("w").unwrap().to_f64_vec()[..2], [5.0, 1.0]);
        // The tensor nobody wrote to is still shared.
        assert!(p.get("l.lora_A.weight").unwrap().shares_data(q.get("l.lora_A.weight").unwrap()));
    }

    #[test]
    fn shape_and_duplicate_errors() {
        let mut p = set();
        let err = p.insert("x", vec![2, 2], Role::Full, Data::F32(vec![0.0; 3])).unwrap_err();
        assert!(err.to_string().contains("needs 4 elements, data has 3"), "{err}");
        let err = p.insert("w", vec![1], Role::Full, Data::F32(vec![0.0])).unwrap_err();
        assert!(matches!(err, ParamError::Duplicate(n) if n == "w"));
        let err = p.insert("big", vec![usize::MAX, 2], Role::Full, Data::F32(vec![])).unwrap_err();
        assert!(matches!(err, ParamError::ShapeMismatch { .. }));
    }

    #[test]
    fn layout_check_lists_every_difference() {
        let p = set();
        let mut q = ParamSet::new();
        q.insert("w", vec![3, 2], Role::Full, Data::F64(vec![1.0; 6])).unwrap();
        q.insert("extra", vec![1], Role::Full, Data::F32(vec![0.0])).unwrap();
        let err = q.check_layout(&p.spec(), " in upload from client 3").unwrap_err().to_string();
        assert!(err.contains("in upload from client 3"), "{err}");
        assert!(err.contains("missing `l.lora_A.weight`"), "{err}");
        assert!(err.contains("`w` has shape [3, 2], expected [2, 3]"), "{err}");
        assert!(err.contains("`w` has dtype F64, expected F32"), "{err}");
        assert!(err.contains("unexpected `extra`"), "{err}");
        p.check_layout(&p.spec(), "").unwrap();
    }

    #[test]
    fn finite_check_names_tensor_and_index() {
        let mut p = set();
        p.get_mut("w")
            .unwrap()
            .set_data("w", Data::F32(vec![0.0, 1.0, f32::NAN, 0.0, 0.0, 0.0]))
            .unwrap();
        let err = p.check_finite().unwrap_err().to_string();
        assert!(err.contains("`w`") && err.contains("index 2"), "{err}");
    }

    #[test]
    fn role_inference_follows_peft_names() {
        assert_eq!(Role::infer("a.q_proj.lora_A.weight"), Role::LoraA);
        assert_eq!(Role::infer("a.q_proj.lora_B.weight"), Role::LoraB);
        assert_eq!(Role::infer("a.q_proj.lora_gate"), Role::SoraGate);
        assert_eq!(Role::infer("a.q_proj.weight"), Role::Full);
        for r in [Role::Full, Role::LoraA, Role::LoraB, Role::SoraGate, Role::Frozen] {
            assert_eq!(Role::parse(r.as_str()), Some(r));
        }
    }
}
