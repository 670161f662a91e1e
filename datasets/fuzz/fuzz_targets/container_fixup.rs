//! Bytes whose checksums are repaired before reading, so that the fuzzer reaches the manifest
//! and section validation instead of stopping at a CRC: the manifest is parsed as JSON, every
//! section's crc32 is set to the CRC of the bytes it points at, and the header is rewritten.
#![no_main]
use libfuzzer_sys::fuzz_target;
use sago_datasets::{ReadOptions, SceneFile};

#[path = "common.rs"]
mod common;

fn fixup(data: &[u8]) -> Option<Vec<u8>> {
    if data.len() < 64 {
        return None;
    }
    let m_off = u64::from_le_bytes(data[16..24].try_into().ok()?) as usize;
    if m_off < 64 || m_off > data.len() {
        return None;
    }
    let mut v: serde_json::Value = serde_json::from_slice(&data[m_off..]).ok()?;
    if let Some(secs) = v.get_mut("sections").and_then(|s| s.as_array_mut()) {
        for s in secs {
            let (Some(o), Some(l)) = (s["offset"].as_u64(), s["length"].as_u64()) else { continue };
            let end = o.checked_add(l)? as usize;
            if end <= m_off {
                s["crc32"] = crc32fast::hash(&data[o as usize..end]).into();
            }
        }
    }
    let json = serde_json::to_vec(&v).ok()?;
    let mut out = data[..m_off].to_vec();
    out.extend_from_slice(&json);
    out[24..32].copy_from_slice(&(json.len() as u64).to_le_bytes());
    out[32..36].copy_from_slice(&crc32fast::hash(&json).to_le_bytes());
    let crc = crc32fast::hash(&out[..60]);
    out[60..64].copy_from_slice(&crc.to_le_bytes());
    Some(out)
}

fuzz_target!(|data: &[u8]| {
    let Some(fixed) = fixup(data) else { return };
    if let Ok(f) = SceneFile::from_bytes("fuzz.sago", &fixed, ReadOptions::default()) {
        common::exercise(&f);
    }
});
