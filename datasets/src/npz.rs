//! NumPy `.npz` archives whose members are stored uncompressed (`np.savez`), such as the
//! gsplat test scene: enough to read reference data, with errors naming the file.

/// One array of an `.npz`: name without `.npy`, dtype descr (e.g. `<f4`), shape, raw bytes.
pub type NpyArray = (String, String, Vec<usize>, Vec<u8>);

/// Arrays of a NumPy `.npz` whose members are stored uncompressed (`np.savez`), as the
/// gsplat test scene is.
pub fn read_npz(path: &std::path::Path) -> Result<Vec<NpyArray>, String> {
    let data = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let u16_at = |o: usize| {
        data.get(o..o + 2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]) as usize)
    };
    let u32_at = |o: usize| {
        data.get(o..o + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    };
    let mut out = vec![];
    let mut o = 0;
    while u32_at(o) == Some(0x0403_4b50) {
        let bad = || format!("{}: truncated zip member at byte {o}", path.display());
        let method = u16_at(o + 8).ok_or_else(bad)?;
        let size = u32_at(o + 18).ok_or_else(bad)?;
        let name_len = u16_at(o + 26).ok_or_else(bad)?;
        let extra_len = u16_at(o + 28).ok_or_else(bad)?;
        let name = String::from_utf8_lossy(data.get(o + 30..o + 30 + name_len).ok_or_else(bad)?)
            .into_owned();
        let start = o + 30 + name_len + extra_len;
        if method != 0 {
            return Err(format!(
                "{}: member {name} is compressed (method {method}); only stored members are read",
                path.display()
            ));
        }
        let body = data.get(start..start + size).ok_or_else(bad)?;
        out.push(parse_npy(&name, body)?);
        o = start + size;
    }
    Ok(out)
}

fn parse_npy(name: &str, b: &[u8]) -> Result<NpyArray, String> {
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err(format!("{name}: not a .npy array"));
    }
    let (hlen, hstart) = if b[6] == 1 {
        (u16::from_le_bytes([b[8], b[9]]) as usize, 10)
    } else {
        (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
    };
    let header = std::str::from_utf8(
        b.get(hstart..hstart + hlen)
            .ok_or(format!("{name}: truncated header"))?,
    )
    .map_err(|e| format!("{name}: {e}"))?;
    let field = |key: &str| -> Option<String> {
        let i = header.find(&format!("'{key}':"))? + key.len() + 3;
        Some(header[i..].trim_start().to_string())
    };
    let descr = field("descr")
        .and_then(|s| s.split('\'').nth(1).map(str::to_string))
        .ok_or(format!("{name}: no descr"))?;
    if field("fortran_order").is_some_and(|s| s.starts_with("True")) {
        return Err(format!("{name}: Fortran order is not supported"));
    }
    let shape_s = field("shape").ok_or(format!("{name}: no shape"))?;
    let inner =
        &shape_s[shape_s.find('(').ok_or("shape")? + 1..shape_s.find(')').ok_or("shape")?];
    let shape: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| format!("{name}: bad shape {inner}")))
        .collect::<Result<_, _>>()?;
    let n = name.trim_end_matches(".npy").to_string();
    Ok((n, descr, shape, b[hstart + hlen..].to_vec()))
}
