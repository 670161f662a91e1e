//! Shared helpers of the sago command-line tools: point-cloud files, `.npy` arrays, the
//! identity palette, atomic writes.

pub mod backbone;
pub mod batch;
pub mod cameras;
pub mod fit;
pub mod fps;
pub mod gold;
pub mod gold_train;
pub mod linalg;
pub mod npy;
pub mod open_codes;
pub mod ply;
pub mod report;

use std::io::Write;
use std::path::Path;

/// Writes `data` to `path` through a temporary file in the same folder and a rename, so a
/// crash never leaves a half-written file under the final name.
pub fn write_atomic(path: &Path, data: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(data)?;
    f.sync_all()?;
    drop(f);
    std::fs::rename(&tmp, path)
}

/// The cache folder (the demo scene, fetched backbones): `$SAGO_CACHE`, else
/// `~/.cache/sago`, else `.sago-cache` in the working folder.
pub fn cache_dir() -> std::path::PathBuf {
    use std::path::PathBuf;
    std::env::var_os("SAGO_CACHE")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/sago")))
        .unwrap_or_else(|| PathBuf::from(".sago-cache"))
}

/// An RGB8 image [H][W][3] as [3, H, W] floats in [0, 1], the layout the nn ops read.
pub fn rgb_to_chw(rgb: &[u8]) -> Vec<f32> {
    let p = rgb.len() / 3;
    let mut out = vec![0.0f32; 3 * p];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * p + i] = px[c] as f32 / 255.0;
        }
    }
    out
}

/// [`rgb_to_chw`] of an image that must be `width`×`height`.
pub fn rgb_to_chw_sized(rgb: &[u8], width: u32, height: u32) -> Result<Vec<f32>, String> {
    let n = 3 * (width * height) as usize;
    if rgb.len() != n {
        return Err(format!(
            "image has {} bytes, {width}x{height} RGB needs {n}",
            rgb.len()
        ));
    }
    Ok(rgb_to_chw(rgb))
}

/// The fixed colour of identity code `code`: the same code has the same colour in every
/// scene and every tool. Hues step by the golden angle so that neighbouring codes differ;
/// background is black.
pub fn palette(code: u32) -> [u8; 3] {
    if code == u32::MAX {
        return [0, 0, 0];
    }
    let h = (code as f64 * 0.618_033_988_749_895).fract() * 6.0;
    let (s, v) = if code.is_multiple_of(2) {
        (0.75, 0.95)
    } else {
        (0.6, 0.75)
    };
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r, g, b].map(|u| ((u + m) * 255.0).round() as u8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn palette_is_fixed_and_distinct() {
        assert_eq!(palette(u32::MAX), [0, 0, 0]);
        let colours: Vec<[u8; 3]> = (0..64).map(palette).collect();
        for i in 0..colours.len() {
            for j in 0..i {
                assert_ne!(colours[i], colours[j], "codes {i} and {j} share a colour");
            }
        }
        assert_eq!(palette(5), palette(5));
    }
}
