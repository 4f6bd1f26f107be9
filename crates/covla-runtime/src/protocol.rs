//! The round messages as they travel, in memory or over gRPC: a strategy's [`Broadcast`] or
//! [`Upload`] as safetensors bytes with covla metadata. Simulation encodes and decodes them
//! exactly as a deployment does, so both run the same protocol code and byte counts are real.

use std::collections::BTreeMap;

use covla_fed::{Broadcast, Upload};
use covla_params::st::{self, Limits, Metadata};
use covla_params::{DType, ParamSet, ParamSpec};

use crate::{Result, RuntimeError};

/// Version of the payload layout (metadata keys below); checked on decode.
pub const PAYLOAD_VERSION: &str = "2";

const K_VERSION: &str = "covla.payload";
const K_KIND: &str = "covla.kind";
const K_ROUND: &str = "covla.round";
const K_LOSS_SCALE: &str = "covla.loss_scale";
const K_SAMPLES: &str = "covla.num_samples";

/// One round's work for one client.
#[derive(Debug, Clone)]
pub struct TaskMsg {
    /// Round.
    pub round: u64,
    /// Local steps.
    pub steps: usize,
    /// The client it is for (a deployed client learns its federation index from it).
    pub client: usize,
    /// The encoded broadcast; when the strategy sends everyone the same message, every
    /// client's task shares these bytes.
    pub payload: bytes::Bytes,
    /// The element type the upload travels in (the run's `federation.upload_dtype`; a
    /// deployed client takes it from its own configuration).
    pub upload_dtype: UploadDtype,
}

/// The element type uploads travel in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UploadDtype {
    /// The exchanged state's own.
    #[default]
    Native,
    /// bfloat16, rounded to nearest even: half of an f32 upload's bytes, at a relative
    /// rounding error of at most 2^-9 per value.
    Bf16,
}

impl UploadDtype {
    /// Whether uploads travel as the exchanged state's own types.
    pub fn is_native(&self) -> bool {
        *self == UploadDtype::Native
    }

    /// `params` as they travel (borrowed as they are when native).
    pub fn to_wire(self, params: &ParamSet) -> std::borrow::Cow<'_, ParamSet> {
        match self {
            UploadDtype::Native => std::borrow::Cow::Borrowed(params),
            UploadDtype::Bf16 => std::borrow::Cow::Owned(params.cast(DType::BF16)),
        }
    }

    /// The layout an upload of `spec` has on the wire.
    fn wire_spec(self, spec: &ParamSpec) -> ParamSpec {
        match self {
            UploadDtype::Native => spec.clone(),
            UploadDtype::Bf16 => ParamSpec {
                tensors: spec
                    .tensors
                    .iter()
                    .map(|t| covla_params::TensorSpec { dtype: DType::BF16, ..t.clone() })
                    .collect(),
            },
        }
    }
}

/// A client's answer.
#[derive(Debug, Clone)]
pub struct ResultMsg {
    /// Round it answers.
    pub round: u64,
    /// The encoded upload.
    pub payload: Vec<u8>,
    /// Scalars reported beside the upload (losses, residual terms, timings).
    pub metrics: BTreeMap<String, f64>,
}

/// Encodes a broadcast. It names no client, so one encoding serves every client of a shared
/// broadcast ([`covla_fed::ServerStrategy::broadcast_is_shared`]).
pub fn encode_broadcast(b: &Broadcast) -> Vec<u8> {
    let meta = Metadata::from([
        (K_VERSION.into(), PAYLOAD_VERSION.into()),
        (K_KIND.into(), "broadcast".into()),
        (K_ROUND.into(), b.round.to_string()),
        (K_LOSS_SCALE.into(), format!("{:e}", b.loss_scale)),
    ]);
    st::to_bytes(&b.params, &meta)
}

fn field<'a>(meta: &'a Metadata, key: &str, what: &str) -> Result<&'a str> {
    meta.get(key)
        .map(String::as_str)
        .ok_or_else(|| RuntimeError::Protocol(format!("{what} lacks metadata `{key}`")))
}

fn check_header(meta: &Metadata, kind: &str) -> Result<()> {
    let v = field(meta, K_VERSION, kind)?;
    if v != PAYLOAD_VERSION {
        return Err(RuntimeError::Protocol(format!(
            "{kind} has payload version {v}, this covla speaks {PAYLOAD_VERSION}"
        )));
    }
    let k = field(meta, K_KIND, kind)?;
    if k != kind {
        return Err(RuntimeError::Protocol(format!("expected a {kind}, got a {k}")));
    }
    Ok(())
}

fn parse<T: std::str::FromStr>(meta: &Metadata, key: &str, what: &str) -> Result<T> {
    let s = field(meta, key, what)?;
    s.parse().map_err(|_| RuntimeError::Protocol(format!("{what}: `{key}` = `{s}` is not valid")))
}

/// Decodes a broadcast (bytes from the server).
pub fn decode_broadcast(bytes: &[u8], limits: Limits) -> Result<Broadcast> {
    let (params, meta) = st::from_bytes(bytes, limits)?;
    check_header(&meta, "broadcast")?;
    let loss_scale: f64 = parse(&meta, K_LOSS_SCALE, "broadcast")?;
    if !loss_scale.is_finite() || loss_scale <= 0.0 {
        return Err(RuntimeError::Protocol(format!("broadcast loss scale {loss_scale}")));
    }
    Ok(Broadcast { round: parse(&meta, K_ROUND, "broadcast")?, params, loss_scale })
}

/// Encodes an upload (its metrics travel beside it, in [`ResultMsg::metrics`]).
pub fn encode_upload(u: &Upload) -> Vec<u8> {
    encode_upload_as(u, UploadDtype::Native)
}

/// Encodes an upload with its values in `dtype`.
pub fn encode_upload_as(u: &Upload, dtype: UploadDtype) -> Vec<u8> {
    let meta = Metadata::from([
        (K_VERSION.into(), PAYLOAD_VERSION.into()),
        (K_KIND.into(), "upload".into()),
        (K_ROUND.into(), u.round.to_string()),
        (K_SAMPLES.into(), u.num_samples.to_string()),
    ]);
    st::to_bytes(&dtype.to_wire(&u.params), &meta)
}

/// Decodes an untrusted upload: at most `spec`'s size, its exact layout, put in `spec`'s order.
/// Finiteness, round and client checks are the strategy's (`check_uploads`), before any state
/// changes.
pub fn decode_upload(
    bytes: &[u8],
    metrics: BTreeMap<String, f64>,
    spec: &ParamSpec,
    context: &str,
) -> Result<Upload> {
    decode_upload_as(bytes, metrics, spec, UploadDtype::Native, context)
}

/// [`decode_upload`] of an upload whose values travel in `dtype`, returned in `spec`'s own
/// types.
pub fn decode_upload_as(
    bytes: &[u8],
    metrics: BTreeMap<String, f64>,
    spec: &ParamSpec,
    dtype: UploadDtype,
    context: &str,
) -> Result<Upload> {
    if !dtype.is_native() {
        let mut up =
            decode_upload_as(bytes, metrics, &dtype.wire_spec(spec), UploadDtype::Native, context)?;
        let mut params = ParamSet::new();
        for (t, (name, wire)) in spec.tensors.iter().zip(up.params.iter()) {
            let data = wire.data().cast(t.dtype);
            params.push(name, covla_params::Tensor::new(name, t.shape.clone(), t.role, data)?)?;
        }
        up.params = params;
        return Ok(up);
    }
    // A header larger than the names need, or more data than the layout, is refused before
    // anything is allocated for it.
    let limits = Limits {
        max_header: 64 * 1024 + 256 * spec.tensors.len() as u64,
        max_data: spec.nbytes() as u64,
    };
    let (params, meta): (ParamSet, Metadata) = st::from_bytes(bytes, limits)
        .map_err(|e| RuntimeError::Protocol(format!("{context}: {e}")))?;
    check_header(&meta, "upload").map_err(|e| RuntimeError::Protocol(format!("{context}: {e}")))?;
    let params = params.into_order(spec, context)?;
    Ok(Upload {
        round: parse(&meta, K_ROUND, context)?,
        params,
        num_samples: parse(&meta, K_SAMPLES, context)?,
        metrics,
    })
}

/// Bounded fuzzing of both messages as a hostile peer would send them: valid encodings with
/// bytes overwritten, inserted, deleted or cut off, and arbitrary bytes. Decoding must return
/// `Ok` or an error, never panic or allocate what a header merely declares.
#[cfg(test)]
mod fuzz {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use covla_params::{Data, Role};
    use proptest::prelude::*;

    fn params() -> ParamSet {
        let mut p = ParamSet::new();
        p.insert(
            "a.weight",
            vec![4, 3],
            Role::Full,
            Data::from_f64(covla_params::DType::F32, &[0.5; 12]),
        )
        .unwrap();
        p.insert(
            "b.lora_A.weight",
            vec![2, 3],
            Role::LoraA,
            Data::from_f64(covla_params::DType::F32, &[1.0; 6]),
        )
        .unwrap();
        p
    }

    fn mutate(mut bytes: Vec<u8>, edits: &[(u8, f64, u8)]) -> Vec<u8> {
        for &(op, at, b) in edits {
            let i = ((at * bytes.len() as f64) as usize).min(bytes.len());
            match op % 4 {
                0 if i < bytes.len() => bytes[i] = b,
                1 => bytes.insert(i, b),
                2 if i < bytes.len() => {
                    bytes.remove(i);
                }
                3 => bytes.truncate(i),
                _ => {}
            }
        }
        bytes
    }

    fn config() -> ProptestConfig {
        let cases =
            std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(256);
        ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() }
    }

    proptest! {
        #![proptest_config(config())]

        #[test]
        fn mutated_broadcasts(edits in proptest::collection::vec((any::<u8>(), 0.0..1.0f64, any::<u8>()), 1..8)) {
            let b = Broadcast { round: 3, params: params(), loss_scale: 1.0 };
            let bytes = mutate(encode_broadcast(&b), &edits);
            let _ = decode_broadcast(&bytes, Limits { max_header: 1 << 16, max_data: 1 << 20 });
        }

        #[test]
        fn mutated_uploads(edits in proptest::collection::vec((any::<u8>(), 0.0..1.0f64, any::<u8>()), 1..8)) {
            let u = Upload { round: 3, params: params(), num_samples: 10, metrics: BTreeMap::new() };
            let bytes = mutate(encode_upload(&u), &edits);
            let spec = params().spec();
            if let Ok(got) = decode_upload(&bytes, BTreeMap::new(), &spec, "fuzz") {
                // Whatever decodes has exactly the expected layout.
                prop_assert_eq!(got.params.spec(), spec);
            }
        }

        #[test]
        fn arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            let _ = decode_broadcast(&bytes, Limits { max_header: 1 << 16, max_data: 1 << 20 });
            let _ = decode_upload(&bytes, BTreeMap::new(), &params().spec(), "fuzz");
        }
    }
}

#[cfg(test)]
mod upload_dtype {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use covla_params::{Data, Role};

    #[test]
    fn bf16_uploads_travel_in_half_the_bytes_and_arrive_rounded_in_the_model_dtype() {
        let v = vec![1.0f32, 1.0 + 2f32.powi(-9), std::f32::consts::PI, -2.5e-3];
        let mut p = ParamSet::new();
        p.insert("w", vec![4], Role::Full, Data::F32(v.clone())).unwrap();
        let big = vec![0.25f32; 4096];
        p.insert("big", vec![4096], Role::Full, Data::F32(big)).unwrap();
        let up = Upload { round: 2, params: p.clone(), num_samples: 5, metrics: BTreeMap::new() };
        let native = encode_upload(&up);
        let wire = encode_upload_as(&up, UploadDtype::Bf16);
        assert!(wire.len() * 10 < native.len() * 6, "{} vs {}", wire.len(), native.len());
        let spec = p.spec();
        let got = decode_upload_as(&wire, BTreeMap::new(), &spec, UploadDtype::Bf16, "t").unwrap();
        assert_eq!(got.params.spec(), spec, "arrives in the model's own dtype and order");
        assert_eq!((got.round, got.num_samples), (2, 5));
        let w = got.params.get("w").unwrap().to_f64_vec();
        // Rounded to 8 significant bits, ties to even: 1 + 2^-9 is a tie and goes to 1.
        assert_eq!(w, vec![1.0, 1.0, 3.140625, -0.002_502_441_406_25]);
        for (a, b) in w.iter().zip(&v) {
            assert!((a - f64::from(*b)).abs() <= f64::from(b.abs()) * 2f64.powi(-9));
        }
        // A native upload where bf16 is expected (or the reverse) is refused, not reinterpreted.
        let e = decode_upload_as(&native, BTreeMap::new(), &spec, UploadDtype::Bf16, "client 3")
            .unwrap_err();
        assert!(e.to_string().contains("client 3"), "{e}");
        assert!(decode_upload_as(&wire, BTreeMap::new(), &spec, UploadDtype::Native, "t").is_err());
    }
}
