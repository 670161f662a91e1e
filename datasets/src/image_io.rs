//! Image decoding (PNG, JPEG), encoding (PNG) and resampling (box downscale, supersampled
//! bilinear remap used for resizing and undistortion, nearest-neighbour remap for labels).
//!
//! Continuous pixel coordinates follow SPEC §3.3: pixel (column j, row i) covers
//! [j, j + 1) × [i, i + 1) and has its centre at (j + 0.5, i + 0.5).

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use crate::error::{Error, Result};

/// An 8-bit image with 1 to 4 interleaved channels, rows top to bottom.
#[derive(Clone, Debug, PartialEq)]
pub struct Image8 {
    pub width: u32,
    pub height: u32,
    pub channels: u8,
    pub data: Vec<u8>,
}

impl Image8 {
    /// RGB8 bytes (grey is replicated, alpha dropped).
    pub fn to_rgb(&self) -> Vec<u8> {
        let c = self.channels as usize;
        let mut out = Vec::with_capacity(self.data.len() / c * 3);
        for px in self.data.chunks_exact(c) {
            match c {
                1 | 2 => out.extend_from_slice(&[px[0], px[0], px[0]]),
                _ => out.extend_from_slice(&px[..3]),
            }
        }
        out
    }

    /// The alpha channel, if the image has one.
    pub fn alpha(&self) -> Option<Vec<u8>> {
        let c = self.channels as usize;
        if c == 2 || c == 4 {
            Some(self.data.chunks_exact(c).map(|p| p[c - 1]).collect())
        } else {
            None
        }
    }
}

fn is_jpeg(path: &Path, head: &[u8]) -> bool {
    head.starts_with(&[0xFF, 0xD8])
        || path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("jpeg"))
}

/// Reads a PNG or JPEG file (chosen by its first bytes) into 8-bit channels; 16-bit PNGs are
/// reduced to 8 bits and palettes expanded.
pub fn read_image(path: &Path) -> Result<Image8> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, "read image", e))?;
    if is_jpeg(path, &bytes) && !bytes.starts_with(b"\x89PNG") {
        let mut dec = jpeg_decoder::Decoder::new(std::io::Cursor::new(&bytes));
        let data = dec
            .decode()
            .map_err(|e| Error::image(path, format!("JPEG: {e}")))?;
        let info = dec
            .info()
            .ok_or_else(|| Error::image(path, "JPEG: no frame header"))?;
        let channels = match info.pixel_format {
            jpeg_decoder::PixelFormat::L8 => 1,
            jpeg_decoder::PixelFormat::RGB24 => 3,
            other => {
                return Err(Error::image(
                    path,
                    format!("JPEG pixel format {other:?}: expected 8-bit grey or RGB"),
                ))
            }
        };
        return Ok(Image8 {
            width: info.width as u32,
            height: info.height as u32,
            channels,
            data,
        });
    }
    let mut dec = png::Decoder::new(std::io::Cursor::new(&bytes));
    dec.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = dec
        .read_info()
        .map_err(|e| Error::image(path, format!("PNG: {e}")))?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| Error::image(path, format!("PNG: {e}")))?;
    buf.truncate(info.buffer_size());
    let channels = info.color_type.samples() as u8;
    Ok(Image8 {
        width: info.width,
        height: info.height,
        channels,
        data: buf,
    })
}

/// Reads a single-channel label PNG (8- or 16-bit grey; of an RGB(A) label image only the first
/// channel is used). Returns (width, height, values).
pub fn read_label_png(path: &Path) -> Result<(u32, u32, Vec<u16>)> {
    let file = File::open(path).map_err(|e| Error::io(path, "open label image", e))?;
    let mut dec = png::Decoder::new(BufReader::new(file));
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec
        .read_info()
        .map_err(|e| Error::image(path, format!("PNG: {e}")))?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| Error::image(path, format!("PNG: {e}")))?;
    let c = info.color_type.samples();
    let n = info.width as usize * info.height as usize;
    let values = match info.bit_depth {
        png::BitDepth::Sixteen => (0..n)
            .map(|i| u16::from_be_bytes([buf[2 * c * i], buf[2 * c * i + 1]]))
            .collect(),
        _ => (0..n).map(|i| buf[c * i] as u16).collect(),
    };
    Ok((info.width, info.height, values))
}

/// Writes an 8-bit PNG with 1, 3 or 4 channels.
pub fn write_png(path: &Path, width: u32, height: u32, channels: u8, data: &[u8]) -> Result<()> {
    let file = File::create(path).map_err(|e| Error::io(path, "create", e))?;
    write_png_to(
        std::io::BufWriter::new(file),
        path,
        width,
        height,
        channels,
        data,
    )
}

/// Writes an 8-bit PNG to any writer; `label` names it in errors.
pub fn write_png_to<W: std::io::Write>(
    w: W,
    label: &Path,
    width: u32,
    height: u32,
    channels: u8,
    data: &[u8],
) -> Result<()> {
    let color = match channels {
        1 => png::ColorType::Grayscale,
        2 => png::ColorType::GrayscaleAlpha,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        c => return Err(Error::image(label, format!("cannot write {c} channels"))),
    };
    let mut enc = png::Encoder::new(w, width, height);
    enc.set_color(color);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc
        .write_header()
        .map_err(|e| Error::image(label, format!("PNG: {e}")))?;
    writer
        .write_image_data(data)
        .map_err(|e| Error::image(label, format!("PNG: {e}")))?;
    writer
        .finish()
        .map_err(|e| Error::image(label, format!("PNG: {e}")))
}

/// Writes a 16-bit grey PNG (for label fixtures).
pub fn write_png_u16(path: &Path, width: u32, height: u32, data: &[u16]) -> Result<()> {
    let file = File::create(path).map_err(|e| Error::io(path, "create", e))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Sixteen);
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_be_bytes()).collect();
    let mut writer = enc
        .write_header()
        .map_err(|e| Error::image(path, format!("PNG: {e}")))?;
    writer
        .write_image_data(&bytes)
        .map_err(|e| Error::image(path, format!("PNG: {e}")))?;
    writer
        .finish()
        .map_err(|e| Error::image(path, format!("PNG: {e}")))
}

/// Averages `f`×`f` blocks (remainder rows / columns at the right and bottom are dropped, so
/// continuous coordinates scale exactly by 1/f).
pub fn box_downscale(img: &Image8, f: u32) -> Image8 {
    if f <= 1 {
        return img.clone();
    }
    let c = img.channels as usize;
    let (w, h) = ((img.width / f).max(1), (img.height / f).max(1));
    let (fw, fh) = (f.min(img.width) as usize, f.min(img.height) as usize);
    let mut out = vec![0u8; w as usize * h as usize * c];
    let mut acc = vec![0u32; w as usize * c];
    let sw = img.width as usize;
    for oy in 0..h as usize {
        acc.iter_mut().for_each(|a| *a = 0);
        for dy in 0..fh {
            let row = &img.data[(oy * fh + dy) * sw * c..][..sw * c];
            for ox in 0..w as usize {
                for dx in 0..fw {
                    let px = &row[(ox * fw + dx) * c..][..c];
                    for k in 0..c {
                        acc[ox * c + k] += px[k] as u32;
                    }
                }
            }
        }
        let n = (fw * fh) as u32;
        for (o, a) in out[oy * w as usize * c..][..w as usize * c]
            .iter_mut()
            .zip(&acc)
        {
            *o = ((a + n / 2) / n) as u8;
        }
    }
    Image8 {
        width: w,
        height: h,
        channels: img.channels,
        data: out,
    }
}

/// Bilinear sample at continuous coordinates (x, y); `None` outside the image (more than half a
/// pixel beyond the border).
fn bilinear(img: &Image8, x: f64, y: f64, out: &mut [f64]) -> bool {
    let (w, h) = (img.width as f64, img.height as f64);
    if !(x >= 0.0 && y >= 0.0 && x <= w && y <= h) {
        return false;
    }
    let c = img.channels as usize;
    let px = (x - 0.5).clamp(0.0, w - 1.0);
    let py = (y - 0.5).clamp(0.0, h - 1.0);
    let (x0, y0) = (px.floor() as usize, py.floor() as usize);
    let (x1, y1) = (
        (x0 + 1).min(img.width as usize - 1),
        (y0 + 1).min(img.height as usize - 1),
    );
    let (fx, fy) = (px - x0 as f64, py - y0 as f64);
    let sw = img.width as usize;
    for k in 0..c {
        let p = |xx: usize, yy: usize| img.data[(yy * sw + xx) * c + k] as f64;
        let top = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
        let bot = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
        out[k] = top * (1.0 - fy) + bot * fy;
    }
    true
}

/// Resamples `src` into an `out_w`×`out_h` image: output pixel (j, i) averages `n`×`n`
/// bilinear samples at source positions `map(x, y)` of the sub-pixel positions (x, y) in
/// output continuous coordinates. Samples mapping outside the source count as 0.
pub fn remap(
    src: &Image8,
    out_w: u32,
    out_h: u32,
    n: u32,
    map: impl Fn(f64, f64) -> (f64, f64),
) -> Image8 {
    let c = src.channels as usize;
    let n = n.max(1);
    let mut out = vec![0u8; out_w as usize * out_h as usize * c];
    let mut s = [0.0f64; 4];
    for i in 0..out_h as usize {
        for j in 0..out_w as usize {
            let mut acc = [0.0f64; 4];
            for sy in 0..n {
                for sx in 0..n {
                    let x = j as f64 + (sx as f64 + 0.5) / n as f64;
                    let y = i as f64 + (sy as f64 + 0.5) / n as f64;
                    let (u, v) = map(x, y);
                    if bilinear(src, u, v, &mut s[..c]) {
                        for k in 0..c {
                            acc[k] += s[k];
                        }
                    }
                }
            }
            let inv = 1.0 / (n * n) as f64;
            for k in 0..c {
                out[(i * out_w as usize + j) * c + k] =
                    (acc[k] * inv).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    Image8 {
        width: out_w,
        height: out_h,
        channels: src.channels,
        data: out,
    }
}

/// Nearest-neighbour resampling of a label image: output pixel centre (j + 0.5, i + 0.5) takes
/// the label under `map(centre)`; 0 outside the source.
pub fn remap_labels(
    src: &[u16],
    sw: u32,
    sh: u32,
    out_w: u32,
    out_h: u32,
    map: impl Fn(f64, f64) -> (f64, f64),
) -> Vec<u16> {
    let mut out = vec![0u16; out_w as usize * out_h as usize];
    for i in 0..out_h as usize {
        for j in 0..out_w as usize {
            let (u, v) = map(j as f64 + 0.5, i as f64 + 0.5);
            if u >= 0.0 && v >= 0.0 && u < sw as f64 && v < sh as f64 {
                out[i * out_w as usize + j] = src[v as usize * sw as usize + u as usize];
            }
        }
    }
    out
}

/// OpenCV radial-tangential distortion (k1, k2, p1, p2) of normalised coordinates.
pub fn distort(x: f64, y: f64, k: [f64; 4]) -> (f64, f64) {
    let [k1, k2, p1, p2] = k;
    let r2 = x * x + y * y;
    let radial = 1.0 + k1 * r2 + k2 * r2 * r2;
    (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )
}

/// Pinhole intrinsics in continuous pixel coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Output size for a `max_size` limit on the longer side (never upscales).
pub fn fit_size(w: u32, h: u32, max_size: Option<u32>) -> (u32, u32) {
    match max_size {
        Some(m) if w.max(h) > m && m > 0 => {
            let s = m as f64 / w.max(h) as f64;
            (
                ((w as f64 * s).round() as u32).max(1),
                ((h as f64 * s).round() as u32).max(1),
            )
        }
        _ => (w, h),
    }
}

/// Undistorts (when `dist` is non-zero) and resizes `src` to `out_w`×`out_h`. Returns the image
/// and the pinhole intrinsics of the result. The output keeps the source's principal point
/// and focal length (scaled); pixels whose rays fall outside the source are black.
pub fn undistort_resize(
    src: &Image8,
    k: Intrinsics,
    dist: [f64; 4],
    out_w: u32,
    out_h: u32,
) -> (Image8, Intrinsics) {
    let sx = out_w as f64 / src.width as f64;
    let sy = out_h as f64 / src.height as f64;
    let out_k = Intrinsics {
        fx: k.fx * sx,
        fy: k.fy * sy,
        cx: k.cx * sx,
        cy: k.cy * sy,
    };
    // Pre-filter by an integer box factor, then supersample the remaining (< 2×) reduction.
    let ratio = (1.0 / sx).max(1.0 / sy);
    let f = (ratio.floor() as u32).max(1);
    let level = box_downscale(src, f);
    // box_downscale drops remainders, so source coordinate u is level coordinate u / f.
    let l = 1.0 / f as f64;
    let n = ((ratio / f as f64).ceil() as u32)
        .clamp(1, 4)
        .max(if dist == [0.0; 4] { 1 } else { 2 });
    let no_dist = dist == [0.0; 4];
    let img = remap(&level, out_w, out_h, n, |x, y| {
        let (u, v) = if no_dist {
            (x / sx, y / sy)
        } else {
            let xn = (x - out_k.cx) / out_k.fx;
            let yn = (y - out_k.cy) / out_k.fy;
            let (xd, yd) = distort(xn, yn, dist);
            (k.fx * xd + k.cx, k.fy * yd + k.cy)
        };
        (u * l, v * l)
    });
    (img, out_k)
}

/// Reads a single-channel TIFF of depth values (f32, f64, u16 or u32 samples) as f32.
/// Returns (width, height, values).
pub fn read_depth_tiff(path: &Path) -> Result<(u32, u32, Vec<f32>)> {
    use tiff::decoder::{Decoder, DecodingResult};
    let file = File::open(path).map_err(|e| Error::io(path, "open depth image", e))?;
    let mut dec =
        Decoder::new(BufReader::new(file)).map_err(|e| Error::image(path, format!("TIFF: {e}")))?;
    let (w, h) = dec
        .dimensions()
        .map_err(|e| Error::image(path, format!("TIFF: {e}")))?;
    let n = w as usize * h as usize;
    let values: Vec<f32> = match dec
        .read_image()
        .map_err(|e| Error::image(path, format!("TIFF: {e}")))?
    {
        DecodingResult::F32(v) => v,
        DecodingResult::F64(v) => v.into_iter().map(|x| x as f32).collect(),
        DecodingResult::U16(v) => v.into_iter().map(|x| x as f32).collect(),
        DecodingResult::U32(v) => v.into_iter().map(|x| x as f32).collect(),
        _ => {
            return Err(Error::image(
                path,
                "TIFF: expected f32, f64, u16 or u32 samples",
            ))
        }
    };
    if values.len() != n {
        return Err(Error::image(
            path,
            format!(
                "TIFF: expected one channel ({n} samples for {w}x{h}), found {} samples",
                values.len()
            ),
        ));
    }
    Ok((w, h, values))
}

/// Writes a single-channel f32 TIFF (for depth fixtures).
pub fn write_depth_tiff(path: &Path, width: u32, height: u32, data: &[f32]) -> Result<()> {
    use tiff::encoder::{colortype::Gray32Float, TiffEncoder};
    let file = File::create(path).map_err(|e| Error::io(path, "create", e))?;
    let mut enc = TiffEncoder::new(std::io::BufWriter::new(file))
        .map_err(|e| Error::image(path, format!("TIFF: {e}")))?;
    enc.write_image::<Gray32Float>(width, height, data)
        .map_err(|e| Error::image(path, format!("TIFF: {e}")))
}

/// Nearest-neighbour resampling of a float image (depth must not be blended across edges).
pub fn remap_nearest_f32(src: &[f32], sw: u32, sh: u32, out_w: u32, out_h: u32) -> Vec<f32> {
    let (fx, fy) = (sw as f64 / out_w as f64, sh as f64 / out_h as f64);
    let mut out = vec![0f32; out_w as usize * out_h as usize];
    for i in 0..out_h as usize {
        let v = (((i as f64 + 0.5) * fy) as usize).min(sh as usize - 1);
        for j in 0..out_w as usize {
            let u = (((j as f64 + 0.5) * fx) as usize).min(sw as usize - 1);
            out[i * out_w as usize + j] = src[v * sw as usize + u];
        }
    }
    out
}
