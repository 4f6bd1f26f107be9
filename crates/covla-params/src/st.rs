//! The safetensors format, streamed: headers are validated before any data is trusted, tensor
//! bytes go straight into their final buffers, and files are replaced atomically.
//!
//! Layout: an 8-byte little-endian header length, a JSON header (padded with spaces to a
//! multiple of 8) mapping each name to `{dtype, shape, data_offsets}` plus an optional
//! `__metadata__` string map, then the tensors' bytes back to back. covla keeps tensor roles in
//! the metadata key [`ROLES_KEY`] (only where a role differs from what the name implies), so
//! LeRobot and PEFT files read with sensible roles and covla files round-trip exactly.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::Path;

use half::bf16;
use serde_json::Value;

use crate::set::numel;
use crate::{DType, Data, ParamError, ParamSet, Role, Tensor};

/// Metadata key holding a JSON object of tensor name -> role, for roles not implied by names.
pub const ROLES_KEY: &str = "covla.roles";
/// Largest header accepted (as the reference implementation).
pub const MAX_HEADER: u64 = 100 * 1024 * 1024;

/// String-to-string metadata stored in the header.
pub type Metadata = BTreeMap<String, String>;

/// The header bytes, length prefix included, for `set` with `metadata`.
pub fn header(set: &ParamSet, metadata: &Metadata) -> Vec<u8> {
    let mut meta = metadata.clone();
    let roles: serde_json::Map<String, Value> = set
        .iter()
        .filter(|(n, t)| Role::infer(n) != t.role())
        .map(|(n, t)| (n.to_string(), Value::String(t.role().as_str().into())))
        .collect();
    if !roles.is_empty() {
        meta.insert(ROLES_KEY.into(), Value::Object(roles).to_string());
    }
    let mut obj = serde_json::Map::new();
    if !meta.is_empty() {
        obj.insert(
            "__metadata__".into(),
            Value::Object(meta.into_iter().map(|(k, v)| (k, Value::String(v))).collect()),
        );
    }
    let mut offset = 0usize;
    for (name, t) in set.iter() {
        let end = offset + t.numel() * t.dtype().size();
        let mut e = serde_json::Map::new();
        e.insert("dtype".into(), Value::String(t.dtype().as_str().into()));
        e.insert("shape".into(), Value::from(t.shape().to_vec()));
        e.insert("data_offsets".into(), Value::from(vec![offset, end]));
        obj.insert(name.to_string(), Value::Object(e));
        offset = end;
    }
    let mut json = Value::Object(obj).to_string().into_bytes();
    while !json.len().is_multiple_of(8) {
        json.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + json.len());
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out
}

/// Total serialised size in bytes.
pub fn serialized_len(set: &ParamSet, metadata: &Metadata) -> u64 {
    (header(set, metadata).len() + set.nbytes()) as u64
}

/// Streams `set` to `w` (no second copy of the data is made).
pub fn write(set: &ParamSet, metadata: &Metadata, mut w: impl Write) -> Result<(), ParamError> {
    w.write_all(&header(set, metadata))?;
    let mut buf = Vec::with_capacity(1 << 16);
    for (_, t) in set.iter() {
        match t.data() {
            // On little-endian hosts the in-memory bytes are the file bytes.
            Data::F32(v) if cfg!(target_endian = "little") => {
                w.write_all(bytemuck::cast_slice(v))?
            }
            Data::BF16(v) if cfg!(target_endian = "little") => {
                w.write_all(bytemuck::cast_slice(v))?
            }
            Data::F64(v) if cfg!(target_endian = "little") => {
                w.write_all(bytemuck::cast_slice(v))?
            }
            other => {
                buf.clear();
                other.write_le(&mut buf);
                w.write_all(&buf)?;
            }
        }
    }
    w.flush()?;
    Ok(())
}

/// The whole file as bytes.
pub fn to_bytes(set: &ParamSet, metadata: &Metadata) -> Vec<u8> {
    let mut out = Vec::with_capacity(serialized_len(set, metadata) as usize);
    // Writing into a Vec cannot fail.
    let _ = write(set, metadata, &mut out);
    out
}

/// Writes `path` atomically through [`covla_fs::write_with`] (temporary file, fsync, rename,
/// fsync of the folder).
pub fn save(set: &ParamSet, metadata: &Metadata, path: &Path) -> Result<(), ParamError> {
    covla_fs::write_with(path, covla_fs::Options::default(), |w| write(set, metadata, w))
        .map_err(|e: ParamError| e.in_source(&path.display().to_string()))
}

/// Limits applied while reading untrusted bytes.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest header accepted.
    pub max_header: u64,
    /// Largest total tensor data accepted.
    pub max_data: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self { max_header: MAX_HEADER, max_data: u64::MAX }
    }
}

struct Entry {
    name: String,
    dtype: DType,
    shape: Vec<usize>,
    begin: u64,
    end: u64,
}

/// Header entries in file order, refusing duplicate names (a plain JSON map would keep the last).
struct Entries(Vec<(String, Value)>);

impl<'de> serde::Deserialize<'de> for Entries {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Entries;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut m: A,
            ) -> Result<Entries, A::Error> {
                let mut out: Vec<(String, Value)> = Vec::new();
                let mut seen = std::collections::HashSet::new();
                while let Some((k, v)) = m.next_entry::<String, Value>()? {
                    if !seen.insert(k.clone()) {
                        return Err(serde::de::Error::custom(format!("duplicate key `{k}`")));
                    }
                    out.push((k, v));
                }
                Ok(Entries(out))
            }
        }
        d.deserialize_map(V)
    }
}

fn parse_header(json: &[u8], limits: Limits) -> Result<(Vec<Entry>, Metadata), ParamError> {
    let Entries(raw) = serde_json::from_slice(json)
        .map_err(|e| ParamError::format(format!("header is not a JSON object: {e}")))?;
    let mut metadata = Metadata::new();
    let mut entries = Vec::with_capacity(raw.len());
    for (name, v) in raw {
        if name == "__metadata__" {
            let Value::Object(m) = v else {
                return Err(ParamError::format("`__metadata__` is not an object"));
            };
            for (k, v) in m {
                let Value::String(s) = v else {
                    return Err(ParamError::format(format!("metadata `{k}` is not a string")));
                };
                metadata.insert(k, s);
            }
            continue;
        }
        let bad = |what: &str| ParamError::format(format!("tensor `{name}`: {what}"));
        let dtype_s = v.get("dtype").and_then(Value::as_str).ok_or_else(|| bad("no dtype"))?;
        let dtype = DType::parse(dtype_s).ok_or_else(|| {
            bad(&format!("dtype {dtype_s} is not a parameter type (F32, BF16, F64)"))
        })?;
        let shape = v
            .get("shape")
            .and_then(Value::as_array)
            .ok_or_else(|| bad("no shape"))?
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| bad("shape is not a list of non-negative integers"))?;
        let offs = v
            .get("data_offsets")
            .and_then(Value::as_array)
            .filter(|a| a.len() == 2)
            .and_then(|a| Some((a[0].as_u64()?, a[1].as_u64()?)))
            .ok_or_else(|| bad("data_offsets is not a pair of integers"))?;
        let want = numel(&shape)
            .and_then(|n| n.checked_mul(dtype.size()))
            .ok_or_else(|| bad("shape overflows"))? as u64;
        if offs.1 < offs.0 || offs.1 - offs.0 != want {
            return Err(bad(&format!(
                "data_offsets {:?} span {} bytes, shape {shape:?} of {dtype} needs {want}",
                offs,
                offs.1.saturating_sub(offs.0)
            )));
        }
        entries.push(Entry { name, dtype, shape, begin: offs.0, end: offs.1 });
    }
    entries.sort_by_key(|e| (e.begin, e.end));
    let mut expect = 0u64;
    for e in &entries {
        if e.begin != expect {
            return Err(ParamError::format(format!(
                "tensor `{}` starts at byte {} but the previous one ends at {expect} \
                 (overlapping or gapped data)",
                e.name, e.begin
            )));
        }
        expect = e.end;
    }
    if expect > limits.max_data {
        return Err(ParamError::format(format!(
            "header declares {expect} data bytes, more than the {} allowed",
            limits.max_data
        )));
    }
    Ok((entries, metadata))
}

fn roles_from(metadata: &Metadata) -> Result<BTreeMap<String, Role>, ParamError> {
    let Some(s) = metadata.get(ROLES_KEY) else { return Ok(BTreeMap::new()) };
    let v: serde_json::Map<String, Value> = serde_json::from_str(s)
        .map_err(|e| ParamError::format(format!("metadata `{ROLES_KEY}` is not an object: {e}")))?;
    v.into_iter()
        .map(|(k, v)| {
            let r = v.as_str().and_then(Role::parse).ok_or_else(|| {
                ParamError::format(format!("metadata `{ROLES_KEY}`: bad role for `{k}`: {v}"))
            })?;
            Ok((k, r))
        })
        .collect()
}

fn read_tensor(r: &mut impl Read, dtype: DType, n: usize) -> std::io::Result<Data> {
    // Read straight into the final buffer; only big-endian hosts need a fix-up pass.
    Ok(match dtype {
        DType::F32 => {
            let mut v = vec![0f32; n];
            r.read_exact(bytemuck::cast_slice_mut(&mut v))?;
            if cfg!(target_endian = "big") {
                v.iter_mut().for_each(|x| *x = f32::from_bits(x.to_bits().swap_bytes()));
            }
            Data::F32(v)
        }
        DType::BF16 => {
            let mut v = vec![bf16::ZERO; n];
            r.read_exact(bytemuck::cast_slice_mut(&mut v))?;
            if cfg!(target_endian = "big") {
                v.iter_mut().for_each(|x| *x = bf16::from_bits(x.to_bits().swap_bytes()));
            }
            Data::BF16(v)
        }
        DType::F64 => {
            let mut v = vec![0f64; n];
            r.read_exact(bytemuck::cast_slice_mut(&mut v))?;
            if cfg!(target_endian = "big") {
                v.iter_mut().for_each(|x| *x = f64::from_bits(x.to_bits().swap_bytes()));
            }
            Data::F64(v)
        }
    })
}

/// Reads a parameter set from a stream, validating the header before reading any data.
/// Trailing bytes after the last tensor are an error.
pub fn read(mut r: impl Read, limits: Limits) -> Result<(ParamSet, Metadata), ParamError> {
    let mut len = [0u8; 8];
    r.read_exact(&mut len)
        .map_err(|_| ParamError::format("shorter than the 8-byte header length"))?;
    let hlen = u64::from_le_bytes(len);
    if hlen > limits.max_header {
        return Err(ParamError::format(format!(
            "header length {hlen} exceeds the limit of {}",
            limits.max_header
        )));
    }
    let mut json = Vec::new();
    (&mut r).take(hlen).read_to_end(&mut json)?;
    if json.len() as u64 != hlen {
        return Err(ParamError::format(format!(
            "header claims {hlen} bytes, stream ends after {}",
            json.len()
        )));
    }
    let (entries, metadata) = parse_header(&json, limits)?;
    let roles = roles_from(&metadata)?;
    let mut set = ParamSet::new();
    for e in entries {
        let n = (e.end - e.begin) as usize / e.dtype.size();
        let data = read_tensor(&mut r, e.dtype, n).map_err(|err| {
            ParamError::format(format!("data of tensor `{}` is truncated ({err})", e.name))
        })?;
        let role = roles.get(&e.name).copied().unwrap_or_else(|| Role::infer(&e.name));
        let t = Tensor::new(&e.name, e.shape, role, data)?;
        set.push(e.name, t)?;
    }
    let mut probe = [0u8; 1];
    if r.read(&mut probe)? != 0 {
        return Err(ParamError::format("trailing bytes after the last tensor"));
    }
    Ok((set, metadata))
}

/// Reads a parameter set from bytes in memory.
/// The declared data may not exceed what `bytes` holds, so a crafted header cannot make the
/// reader allocate more than the message's size.
pub fn from_bytes(bytes: &[u8], limits: Limits) -> Result<(ParamSet, Metadata), ParamError> {
    let held = (bytes.len() as u64).saturating_sub(8);
    read(bytes, Limits { max_data: limits.max_data.min(held), ..limits })
}

/// Reads a safetensors file.
pub fn load(path: &Path) -> Result<(ParamSet, Metadata), ParamError> {
    let name = path.display().to_string();
    let f = std::fs::File::open(path).map_err(|e| ParamError::from(e).in_source(&name))?;
    // A header may not declare more data than the file holds: the tensors are allocated before
    // they are read, so a 100-byte file declaring a [2^40] tensor must fail here, not abort.
    let len = f.metadata().map_err(|e| ParamError::from(e).in_source(&name))?.len();
    let limits = Limits { max_data: len.saturating_sub(8), ..Limits::default() };
    read(std::io::BufReader::with_capacity(1 << 20, f), limits).map_err(|e| e.in_source(&name))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A header declaring far more data than the file or message holds.
    fn huge_header() -> Vec<u8> {
        let n: u64 = 1 << 40;
        let h = format!(r#"{{"w":{{"dtype":"F32","shape":[{n}],"data_offsets":[0,{}]}}}}"#, n * 4);
        let mut b = (h.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(h.as_bytes());
        b.resize(100, 0);
        b
    }

    #[test]
    fn declared_sizes_beyond_the_input_are_refused_before_allocating() {
        let e = from_bytes(&huge_header(), Limits::default()).unwrap_err().to_string();
        assert!(e.contains("data bytes"), "{e}");
        let path =
            std::env::temp_dir().join(format!("covla-huge-{}.safetensors", std::process::id()));
        std::fs::write(&path, huge_header()).unwrap();
        let e = load(&path).unwrap_err().to_string();
        assert!(e.contains("data bytes") && e.contains("covla-huge"), "{e}");
        let _ = std::fs::remove_file(&path);
    }

    fn sample() -> ParamSet {
        let mut p = ParamSet::new();
        p.insert("expert.w", vec![2, 3], Role::Full, Data::F32(vec![1., 2., 3., 4., 5., 6.]))
            .unwrap();
        p.insert(
            "m.lora_A.weight",
            vec![2, 3],
            Role::LoraA,
            Data::from_f64(DType::BF16, &[0.5, -1.0, 2.0, 0.25, 3.0, -4.0]),
        )
        .unwrap();
        p.insert("m.lora_gate", vec![2], Role::SoraGate, Data::F32(vec![1.0, 0.0])).unwrap();
        p.insert("vlm.embed", vec![3], Role::Frozen, Data::F64(vec![0.1, 0.2, 0.3])).unwrap();
        p
    }

    #[test]
    fn round_trip_is_exact_and_keeps_order_roles_metadata() {
        let p = sample();
        let mut meta = Metadata::new();
        meta.insert("round".into(), "7".into());
        let bytes = to_bytes(&p, &meta);
        assert_eq!(bytes.len() as u64, serialized_len(&p, &meta));
        let hlen = u64::from_le_bytes(bytes[..8].try_into().unwrap());
        assert_eq!(hlen % 8, 0);
        let (q, m) = from_bytes(&bytes, Limits::default()).unwrap();
        assert_eq!(q, p);
        assert_eq!(m.get("round").map(String::as_str), Some("7"));
        assert_eq!(q.names().collect::<Vec<_>>(), p.names().collect::<Vec<_>>());
        // Writing again gives the same bytes.
        assert_eq!(to_bytes(&q, &meta), bytes);
    }

    #[test]
    fn reference_implementation_reads_ours_and_we_read_its() {
        let p = sample();
        let bytes = to_bytes(&p, &Metadata::new());
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let w = st.tensor("expert.w").unwrap();
        assert_eq!(w.dtype(), safetensors::Dtype::F32);
        assert_eq!(w.shape(), &[2, 3]);
        assert_eq!(w.data(), p.get("expert.w").unwrap().data().to_le_bytes().as_slice());

        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = p
            .iter()
            .map(|(n, t)| {
                let d = match t.dtype() {
                    DType::F32 => safetensors::Dtype::F32,
                    DType::BF16 => safetensors::Dtype::BF16,
                    DType::F64 => safetensors::Dtype::F64,
                };
                let bytes: &[u8] = match t.data() {
                    Data::F32(v) => bytemuck::cast_slice(v),
                    Data::BF16(v) => bytemuck::cast_slice(v),
                    Data::F64(v) => bytemuck::cast_slice(v),
                };
                (
                    n.to_string(),
                    safetensors::tensor::TensorView::new(d, t.shape().to_vec(), bytes).unwrap(),
                )
            })
            .collect();
        let theirs = safetensors::serialize(views, None).unwrap();
        let (q, _) = from_bytes(&theirs, Limits::default()).unwrap();
        for (n, t) in p.iter() {
            let got = q.get(n).unwrap();
            assert_eq!(got.data(), t.data(), "{n}");
            assert_eq!(got.shape(), t.shape());
        }
        // Without covla metadata, roles come from names: the frozen tensor reads as full.
        assert_eq!(q.get("vlm.embed").unwrap().role(), Role::Full);
        assert_eq!(q.get("m.lora_gate").unwrap().role(), Role::SoraGate);
    }

    fn with_header(json: &str, data: &[u8]) -> Vec<u8> {
        let mut b = (json.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(json.as_bytes());
        b.extend_from_slice(data);
        b
    }

    #[test]
    fn hostile_inputs_are_clear_errors() {
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (vec![1, 2, 3], "shorter than the 8-byte"),
            (u64::MAX.to_le_bytes().to_vec(), "exceeds the limit"),
            (with_header("{", &[]), "not a JSON object"),
            (
                with_header(r#"{"a":{"dtype":"I64","shape":[1],"data_offsets":[0,8]}}"#, &[0; 8]),
                "not a parameter type",
            ),
            (
                with_header(r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,4]}}"#, &[0; 4]),
                "needs 8",
            ),
            (
                with_header(
                    r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[2,6]}}"#,
                    &[0; 8],
                ),
                "overlapping or gapped",
            ),
            (
                with_header(r#"{"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#, &[0; 5]),
                "truncated",
            ),
            (
                with_header(r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#, &[0; 6]),
                "trailing bytes",
            ),
            (
                with_header(
                    r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"a":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#,
                    &[0; 8],
                ),
                "duplicate key",
            ),
            (
                with_header(
                    r#"{"a":{"dtype":"F32","shape":[4611686018427387904,8],"data_offsets":[0,4]}}"#,
                    &[0; 4],
                ),
                "overflows",
            ),
            (
                with_header(
                    r#"{"__metadata__":{"covla.roles":"{\"a\":\"boss\"}"},"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
                    &[0; 4],
                ),
                "bad role",
            ),
        ];
        for (bytes, want) in cases {
            let err = from_bytes(&bytes, Limits::default()).unwrap_err().to_string();
            assert!(err.contains(want), "expected `{want}` in: {err}");
        }
        let p = sample();
        let bytes = to_bytes(&p, &Metadata::new());
        let err = from_bytes(&bytes, Limits { max_data: 10, ..Limits::default() })
            .unwrap_err()
            .to_string();
        assert!(err.contains("more than the 10 allowed"), "{err}");
    }

    #[test]
    fn save_is_atomic_and_load_names_the_file() {
        let dir = std::env::temp_dir().join(format!("covla-st-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("model.safetensors");
        let p = sample();
        save(&p, &Metadata::new(), &path).unwrap();
        let (q, _) = load(&path).unwrap();
        assert_eq!(q, p);
        let leftovers: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert_eq!(leftovers.len(), 1, "temporary file left behind");
        std::fs::write(&path, b"garbage!garbage!").unwrap();
        let err = load(&path).unwrap_err().to_string();
        assert!(err.contains("model.safetensors"), "{err}");
        let err = load(&dir.join("absent.safetensors")).unwrap_err().to_string();
        assert!(err.contains("absent.safetensors"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Bounded fuzzing of the reader, the one every safetensors input (checkpoints, adapters,
    /// federation messages) goes through: a valid file with bytes overwritten, inserted,
    /// deleted or cut off, and arbitrary bytes, must give `Ok` or an error, never a panic, and
    /// never allocate more than the input holds.
    mod fuzz {
        use super::*;
        use proptest::prelude::*;

        fn config() -> ProptestConfig {
            let cases =
                std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(512);
            ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() }
        }

        proptest! {
            #![proptest_config(config())]

            #[test]
            fn mutated_files(edits in proptest::collection::vec((0u8..4, 0.0..1.0f64, any::<u8>()), 1..10)) {
                let mut bytes = to_bytes(&sample(), &Metadata::new());
                for (op, at, b) in edits {
                    let i = ((at * bytes.len() as f64) as usize).min(bytes.len());
                    match op {
                        0 if i < bytes.len() => bytes[i] = b,
                        1 => bytes.insert(i, b),
                        2 if i < bytes.len() => { bytes.remove(i); }
                        3 => bytes.truncate(i),
                        _ => {}
                    }
                }
                if let Ok((set, _)) = from_bytes(&bytes, Limits::default()) {
                    let held: usize = set.iter().map(|(_, t)| t.data().len() * t.data().dtype().size()).sum();
                    prop_assert!(held <= bytes.len());
                }
            }

            #[test]
            fn arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
                let _ = from_bytes(&bytes, Limits::default());
            }
        }
    }
}
