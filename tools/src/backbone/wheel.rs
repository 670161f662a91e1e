//! One member of a zip archive (a Python wheel): the end-of-central-directory record, the
//! central directory, the member's local header, then its stored or deflated bytes,
//! checked against the directory's size and CRC-32. Zip64 archives are refused.

use std::io::Read;

/// The bytes of `member` in the zip archive `zip`; `what` names the archive in errors.
pub fn extract(zip: &[u8], member: &str, what: &str) -> Result<Vec<u8>, String> {
    let bad = |msg: String| format!("{what}: {msg}");
    let u16_at = |o: usize| -> Result<usize, String> {
        zip.get(o..o + 2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]) as usize)
            .ok_or_else(|| bad(format!("truncated at byte {o}")))
    };
    let u32_at = |o: usize| -> Result<u32, String> {
        zip.get(o..o + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .ok_or_else(|| bad(format!("truncated at byte {o}")))
    };
    // The record is 22 bytes plus a comment of at most 64 KiB.
    let lo = zip.len().saturating_sub(22 + 65_535);
    let eocd = (lo..zip.len().saturating_sub(21))
        .rev()
        .find(|&o| zip[o..o + 4] == [0x50, 0x4b, 0x05, 0x06])
        .ok_or_else(|| bad("not a zip archive (no end-of-central-directory record)".into()))?;
    let entries = u16_at(eocd + 10)?;
    let dir_offset = u32_at(eocd + 16)?;
    if dir_offset == u32::MAX || entries == 0xffff {
        return Err(bad("zip64 archives are not supported".into()));
    }
    let mut o = dir_offset as usize;
    for _ in 0..entries {
        if u32_at(o)? != 0x0201_4b50 {
            return Err(bad(format!(
                "central directory entry at byte {o} is corrupt"
            )));
        }
        let method = u16_at(o + 10)?;
        let crc = u32_at(o + 16)?;
        let (csize, usize_) = (u32_at(o + 20)? as usize, u32_at(o + 24)? as usize);
        let (nlen, elen, clen) = (u16_at(o + 28)?, u16_at(o + 30)?, u16_at(o + 32)?);
        let local = u32_at(o + 42)? as usize;
        let name = zip
            .get(o + 46..o + 46 + nlen)
            .ok_or_else(|| bad("central directory truncated".into()))?;
        o += 46 + nlen + elen + clen;
        if name != member.as_bytes() {
            continue;
        }
        if u32_at(local)? != 0x0403_4b50 {
            return Err(bad(format!("local header of {member} is corrupt")));
        }
        let start = local + 30 + u16_at(local + 26)? + u16_at(local + 28)?;
        let raw = zip
            .get(start..start + csize)
            .ok_or_else(|| bad(format!("{member}: data truncated")))?;
        let data = match method {
            0 => raw.to_vec(),
            8 => {
                let mut out = Vec::with_capacity(usize_);
                flate2::read::DeflateDecoder::new(raw)
                    .read_to_end(&mut out)
                    .map_err(|e| bad(format!("{member}: cannot inflate: {e}")))?;
                out
            }
            m => {
                return Err(bad(format!(
                    "{member}: compression method {m} (stored or deflate expected)"
                )))
            }
        };
        let mut c = flate2::Crc::new();
        c.update(&data);
        if data.len() != usize_ || c.sum() != crc {
            return Err(bad(format!(
                "{member}: {} bytes with CRC {:08x}, the directory says {usize_} bytes, CRC {crc:08x}",
                data.len(),
                c.sum()
            )));
        }
        return Ok(data);
    }
    Err(bad(format!("has no member {member}")))
}
