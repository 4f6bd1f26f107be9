//! safetensors files byte-identical to what PyTorch's `safetensors.torch.save_file` writes.
//!
//! `covla_params::st` orders the fields of each header entry alphabetically; the reference
//! writer emits `dtype, shape, data_offsets` and lays tensors out by dtype (widest first), then
//! name. LeRobot and PEFT files are written here so that an import/export round trip is exact.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use covla_params::ParamSet;

use crate::smolvla::policy::sort_like_safetensors;
use crate::{PolicyError, Result};

fn quote(s: &str) -> String {
    serde_json::Value::String(s.to_string()).to_string()
}

/// The whole file: header (reference field order and padding) followed by the tensor bytes.
pub fn to_bytes(set: &ParamSet, metadata: &BTreeMap<String, String>) -> Vec<u8> {
    let set = sort_like_safetensors(set);
    let mut json = String::from("{");
    let mut first = true;
    if !metadata.is_empty() {
        json.push_str("\"__metadata__\":{");
        let items: Vec<String> =
            metadata.iter().map(|(k, v)| format!("{}:{}", quote(k), quote(v))).collect();
        json.push_str(&items.join(","));
        json.push('}');
        first = false;
    }
    let mut offset = 0usize;
    for (name, t) in set.iter() {
        let end = offset + t.numel() * t.dtype().size();
        let shape: Vec<String> = t.shape().iter().map(|d| d.to_string()).collect();
        if !first {
            json.push(',');
        }
        first = false;
        json.push_str(&format!(
            "{}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{offset},{end}]}}",
            quote(name),
            t.dtype().as_str(),
            shape.join(",")
        ));
        offset = end;
    }
    json.push('}');
    let mut header = json.into_bytes();
    while header.len() % 8 != 0 {
        header.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + header.len() + offset);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    for (_, t) in set.iter() {
        out.extend_from_slice(&t.data().to_le_bytes());
    }
    out
}

/// Writes `path` atomically (temporary file beside it, then rename).
pub fn save(set: &ParamSet, metadata: &BTreeMap<String, String>, path: &Path) -> Result<()> {
    let bytes = to_bytes(set, metadata);
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let res = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(PolicyError::io(path, e));
    }
    Ok(())
}
