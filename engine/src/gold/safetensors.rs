//! The safetensors format (an 8-byte little-endian header length, a JSON header mapping
//! tensor names to dtype, shape and byte range, then the raw data), read and written here
//! directly: F32, F16 and BF16 tensors, widened to f32 on reading.

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Error, Result};

/// A host tensor: shape and f32 values (row-major).
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Parses a safetensors file's bytes; `what` names the file in errors. Tensors whose name
/// starts with `module.` (a DistributedDataParallel state dict) are stored without it.
pub fn parse(
    bytes: &[u8],
    what: &str,
) -> Result<(BTreeMap<String, HostTensor>, BTreeMap<String, String>)> {
    let bad = |msg: String| Error::Invalid(format!("{what}: {msg}"));
    let head: [u8; 8] = bytes
        .get(..8)
        .and_then(|s| s.try_into().ok())
        .ok_or_else(|| bad("shorter than the 8-byte safetensors header length".into()))?;
    let n = u64::from_le_bytes(head);
    let end = 8u64
        .checked_add(n)
        .filter(|&e| e <= bytes.len() as u64)
        .ok_or_else(|| {
            bad(format!(
                "header length {n} runs past the end of the file ({} bytes)",
                bytes.len()
            ))
        })? as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..end])
        .map_err(|e| bad(format!("header is not JSON: {e}")))?;
    let obj = header
        .as_object()
        .ok_or_else(|| bad("header is not a JSON object".into()))?;
    let data = &bytes[end..];
    let mut out = BTreeMap::new();
    let mut meta = BTreeMap::new();
    for (name, v) in obj {
        if name == "__metadata__" {
            if let Some(m) = v.as_object() {
                for (k, val) in m {
                    meta.insert(k.clone(), val.as_str().unwrap_or_default().to_string());
                }
            }
            continue;
        }
        let field = |f: &str| {
            v.get(f)
                .ok_or_else(|| bad(format!("tensor `{name}` has no `{f}`")))
        };
        let dtype = field("dtype")?
            .as_str()
            .ok_or_else(|| bad(format!("tensor `{name}`: dtype is not a string")))?;
        let shape: Vec<usize> = field("shape")?
            .as_array()
            .ok_or_else(|| bad(format!("tensor `{name}`: shape is not an array")))?
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<_>>()
            .ok_or_else(|| {
                bad(format!(
                    "tensor `{name}`: shape has a non-integer dimension"
                ))
            })?;
        let offs: Vec<u64> = field("data_offsets")?
            .as_array()
            .map(|a| a.iter().filter_map(|d| d.as_u64()).collect())
            .unwrap_or_default();
        let elem = match dtype {
            "F32" => 4,
            "F16" | "BF16" => 2,
            other => {
                return Err(bad(format!(
                    "tensor `{name}` has dtype {other}; F32, F16 or BF16 expected"
                )))
            }
        };
        let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let (Some(count), [s, e]) = (count, offs.as_slice()) else {
            return Err(bad(format!("tensor `{name}`: bad shape or data_offsets")));
        };
        let (s, e) = (*s as usize, *e as usize);
        if s > e || e > data.len() || e - s != count * elem {
            return Err(bad(format!(
                "tensor `{name}`: data_offsets [{s}, {e}] do not hold {count} {dtype} values within {} data bytes",
                data.len()
            )));
        }
        let raw = &data[s..e];
        let values: Vec<f32> = match dtype {
            "F32" => raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            "F16" => raw
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            _ => raw
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        };
        let key = name.strip_prefix("module.").unwrap_or(name).to_string();
        out.insert(
            key,
            HostTensor {
                shape,
                data: values,
            },
        );
    }
    Ok((out, meta))
}

/// Reads a safetensors file.
pub fn read(path: &Path) -> Result<(BTreeMap<String, HostTensor>, BTreeMap<String, String>)> {
    let bytes = std::fs::read(path)
        .map_err(|e| Error::Invalid(format!("{}: cannot read: {e}", path.display())))?;
    parse(&bytes, &path.display().to_string())
}

/// Serialises f32 tensors (and string metadata) as safetensors bytes.
pub fn serialize(
    tensors: &BTreeMap<String, HostTensor>,
    meta: &BTreeMap<String, String>,
) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    if !meta.is_empty() {
        header.insert("__metadata__".into(), serde_json::json!(meta));
    }
    let mut off = 0usize;
    for (name, t) in tensors {
        let len = t.data.len() * 4;
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": "F32", "shape": t.shape, "data_offsets": [off, off + len]}),
        );
        off += len;
    }
    let mut h = serde_json::Value::Object(header).to_string().into_bytes();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + h.len() + off);
    out.extend_from_slice(&(h.len() as u64).to_le_bytes());
    out.extend_from_slice(&h);
    for t in tensors.values() {
        for v in &t.data {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}
