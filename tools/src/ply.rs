//! 3DGS point clouds in the INRIA `.ply` layout: `x y z [nx ny nz] f_dc_0..2
//! f_rest_0..(3·((deg+1)²−1)−1) opacity scale_0..2 rot_0..3 [f_id_0..D−1]`, every property
//! a float, binary little-endian or ASCII. `f_rest` is channel-major (all red coefficients,
//! then green, then blue), as the original trainer writes it. Scales are log-scales,
//! opacity a logit, rotations (w, x, y, z).

use std::path::Path;

use sago_engine::raster::{GaussiansHost, MAX_CHANNELS};

#[derive(Debug, thiserror::Error)]
pub enum PlyError {
    #[error("{path}: {msg}")]
    Bad { path: String, msg: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

fn bad(path: &Path, msg: impl Into<String>) -> PlyError {
    PlyError::Bad {
        path: path.display().to_string(),
        msg: msg.into(),
    }
}

#[derive(PartialEq)]
enum Format {
    Ascii,
    BinaryLe,
}

/// Reads a 3DGS `.ply`.
pub fn read_ply(path: &Path) -> Result<GaussiansHost, PlyError> {
    let data = std::fs::read(path).map_err(|e| PlyError::Io {
        path: path.display().to_string(),
        source: e,
    })?;
    parse_ply(path, &data)
}

pub fn parse_ply(path: &Path, data: &[u8]) -> Result<GaussiansHost, PlyError> {
    let end = find_header_end(data).ok_or_else(|| {
        bad(
            path,
            "no `end_header` line: not a PLY file or a truncated header",
        )
    })?;
    let header =
        std::str::from_utf8(&data[..end.0]).map_err(|_| bad(path, "header is not ASCII text"))?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err(bad(path, "first line must be `ply`"));
    }
    let mut format = None;
    let mut count: Option<usize> = None;
    let mut props: Vec<String> = vec![];
    let mut in_vertex = false;
    for line in lines {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["format", "ascii", _] => format = Some(Format::Ascii),
            ["format", "binary_little_endian", _] => format = Some(Format::BinaryLe),
            ["format", f, ..] => {
                return Err(bad(
                    path,
                    format!("format `{f}` is not supported (ascii or binary_little_endian)"),
                ))
            }
            ["element", "vertex", n] => {
                count = Some(
                    n.parse()
                        .map_err(|_| bad(path, format!("vertex count `{n}` is not a number")))?,
                );
                in_vertex = true;
            }
            ["element", name, _] => {
                if in_vertex {
                    // Elements after the vertices would follow them in the body; ignore them.
                    in_vertex = false;
                }
                let _ = name;
            }
            ["property", ty, name] if in_vertex => {
                if *ty != "float" && *ty != "float32" {
                    return Err(bad(
                        path,
                        format!("property `{name}` is `{ty}`; 3DGS properties must be float"),
                    ));
                }
                props.push(name.to_string());
            }
            ["property", "list", ..] if in_vertex => {
                return Err(bad(path, "list properties on vertices are not supported"))
            }
            _ => {}
        }
    }
    let format = format.ok_or_else(|| bad(path, "no `format` line"))?;
    let n = count.ok_or_else(|| bad(path, "no `element vertex N` line"))?;
    let idx = |name: &str| props.iter().position(|p| p == name);
    let need =
        |name: &str| idx(name).ok_or_else(|| bad(path, format!("missing property `{name}`")));
    let xyz = [need("x")?, need("y")?, need("z")?];
    let dc = [need("f_dc_0")?, need("f_dc_1")?, need("f_dc_2")?];
    let opacity = need("opacity")?;
    let scale = [need("scale_0")?, need("scale_1")?, need("scale_2")?];
    let rot = [
        need("rot_0")?,
        need("rot_1")?,
        need("rot_2")?,
        need("rot_3")?,
    ];
    let n_rest = (0..)
        .take_while(|k| idx(&format!("f_rest_{k}")).is_some())
        .count();
    let sh_degree = match n_rest {
        0 => 0,
        9 => 1,
        24 => 2,
        45 => 3,
        other => {
            return Err(bad(
                path,
                format!("{other} f_rest properties; expected 0, 9, 24 or 45 (SH degree 0..3)"),
            ));
        }
    };
    let rest: Vec<usize> = (0..n_rest)
        .map(|k| idx(&format!("f_rest_{k}")).unwrap())
        .collect();
    let channels = (0..)
        .take_while(|k| idx(&format!("f_id_{k}")).is_some())
        .count();
    if channels > MAX_CHANNELS {
        return Err(bad(
            path,
            format!("{channels} f_id properties; at most {MAX_CHANNELS}"),
        ));
    }
    let ids: Vec<usize> = (0..channels)
        .map(|k| idx(&format!("f_id_{k}")).unwrap())
        .collect();

    let np = props.len();
    let body = &data[end.1..];
    let mut values = vec![
        0f32;
        n.checked_mul(np)
            .ok_or_else(|| bad(path, "vertex count overflows"))?
    ];
    match format {
        Format::BinaryLe => {
            let need_bytes = values.len() * 4;
            if body.len() < need_bytes {
                return Err(bad(path, format!("truncated: {n} vertices of {np} floats need {need_bytes} bytes, the file has {}", body.len())));
            }
            for (v, c) in values.iter_mut().zip(body.chunks_exact(4)) {
                *v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            }
        }
        Format::Ascii => {
            let text =
                std::str::from_utf8(body).map_err(|_| bad(path, "ASCII body is not text"))?;
            let mut it = text.split_whitespace();
            for (i, v) in values.iter_mut().enumerate() {
                let tok = it.next().ok_or_else(|| {
                    bad(
                        path,
                        format!("truncated: vertex {} of {n} is missing values", i / np),
                    )
                })?;
                *v = tok.parse().map_err(|_| {
                    bad(path, format!("vertex {}: `{tok}` is not a number", i / np))
                })?;
            }
        }
    }
    let k = ((sh_degree + 1) * (sh_degree + 1)) as usize;
    let mut g = GaussiansHost {
        sh_degree,
        channels,
        ..Default::default()
    };
    for v in values.chunks_exact(np) {
        g.means.push(xyz.map(|i| v[i]));
        g.log_scales.push(scale.map(|i| v[i]));
        g.quats.push(rot.map(|i| v[i]));
        g.opacity_logits.push(v[opacity]);
        for c in 0..3 {
            g.sh.push(v[dc[c]]);
        }
        for j in 1..k {
            for c in 0..3 {
                g.sh.push(v[rest[c * (k - 1) + (j - 1)]]);
            }
        }
        g.features.extend(ids.iter().map(|&i| v[i]));
    }
    g.validate().map_err(|e| bad(path, e.to_string()))?;
    Ok(g)
}

/// (end of the header text, start of the body).
fn find_header_end(data: &[u8]) -> Option<(usize, usize)> {
    let key = b"end_header";
    let limit = data.len().min(1 << 20);
    let pos = data[..limit].windows(key.len()).position(|w| w == key)?;
    let mut body = pos + key.len();
    if data.get(body) == Some(&b'\r') {
        body += 1;
    }
    if data.get(body) == Some(&b'\n') {
        body += 1;
    }
    Some((pos, body))
}

/// Writes `g` as a binary little-endian INRIA `.ply` (normals zero), atomically.
pub fn write_ply(path: &Path, g: &GaussiansHost) -> Result<(), PlyError> {
    g.validate().map_err(|e| bad(path, e.to_string()))?;
    let k = g.sh_coeffs();
    let mut names: Vec<String> = [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
    ]
    .map(String::from)
    .to_vec();
    names.extend((0..3 * (k - 1)).map(|i| format!("f_rest_{i}")));
    names.push("opacity".into());
    names.extend((0..3).map(|i| format!("scale_{i}")));
    names.extend((0..4).map(|i| format!("rot_{i}")));
    names.extend((0..g.channels).map(|i| format!("f_id_{i}")));
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\n",
        g.len()
    )
    .into_bytes();
    for n in &names {
        out.extend_from_slice(format!("property float {n}\n").as_bytes());
    }
    out.extend_from_slice(b"end_header\n");
    for i in 0..g.len() {
        let sh = &g.sh[i * k * 3..(i + 1) * k * 3];
        let mut row: Vec<f32> = g.means[i].to_vec();
        row.extend([0.0; 3]);
        row.extend(&sh[..3]);
        for c in 0..3 {
            for j in 1..k {
                row.push(sh[3 * j + c]);
            }
        }
        row.push(g.opacity_logits[i]);
        row.extend(g.log_scales[i]);
        row.extend(g.quats[i]);
        row.extend(&g.features[i * g.channels..(i + 1) * g.channels]);
        for v in row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    crate::write_atomic(path, &out).map_err(|e| PlyError::Io {
        path: path.display().to_string(),
        source: e,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(deg: u32, d: usize) -> GaussiansHost {
        let n = 3;
        let k = ((deg + 1) * (deg + 1)) as usize;
        GaussiansHost {
            means: (0..n).map(|i| [i as f32, 1.0, 2.0]).collect(),
            log_scales: vec![[-1.0, -2.0, -3.0]; n],
            quats: vec![[1.0, 0.0, 0.0, 0.0]; n],
            opacity_logits: vec![0.5; n],
            sh_degree: deg,
            sh: (0..n * k * 3).map(|i| i as f32 * 0.01).collect(),
            channels: d,
            features: (0..n * d).map(|i| i as f32).collect(),
        }
    }

    #[test]
    fn round_trip_and_channel_major_rest() {
        let dir = std::env::temp_dir().join(format!("sago-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (deg, d) in [(0, 0), (1, 3), (3, 5)] {
            let g = sample(deg, d);
            let p = dir.join(format!("g{deg}.ply"));
            write_ply(&p, &g).unwrap();
            let back = read_ply(&p).unwrap();
            assert_eq!(back.sh, g.sh);
            assert_eq!(back.features, g.features);
            assert_eq!(back.means, g.means);
            assert_eq!(back.sh_degree, deg);
        }
        // f_rest_0 is the red coefficient of band 1, f_rest_(K-1) the green one.
        let g = sample(1, 0);
        let p = dir.join("layout.ply");
        write_ply(&p, &g).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let (_, body) = find_header_end(&bytes).unwrap();
        let f = |i: usize| {
            f32::from_le_bytes(bytes[body + 4 * i..body + 4 * i + 4].try_into().unwrap())
        };
        assert_eq!(f(9), g.sh[3]); // f_rest_0 = band 1 red
        assert_eq!(f(12), g.sh[4]); // f_rest_3 = band 1 green
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn bad_files_are_named() {
        let p = Path::new("bad.ply");
        let e = parse_ply(
            p,
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("missing property `y`"), "{e}");
        let e = parse_ply(p, b"not a ply").unwrap_err();
        assert!(e.to_string().contains("end_header"), "{e}");
        let mut header = String::from("ply\nformat binary_little_endian 1.0\nelement vertex 2\n");
        for n in [
            "x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
            "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
        ] {
            header += &format!("property float {n}\n");
        }
        header += "end_header\n";
        let mut data = header.clone().into_bytes();
        data.extend([0u8; 14 * 4]);
        let e = parse_ply(p, &data).unwrap_err();
        assert!(e.to_string().contains("truncated"), "{e}");
        data.extend([0u8; 14 * 4]);
        let g = parse_ply(p, &data).unwrap();
        assert_eq!(g.len(), 2);
        let e = parse_ply(p, header.replace("float rot_3", "uchar rot_3").as_bytes()).unwrap_err();
        assert!(e.to_string().contains("must be float"), "{e}");
    }
}
