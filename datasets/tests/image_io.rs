//! Decoding, encoding and resampling helpers.

mod common;

use common::temp_dir;
use sago_datasets::image_io::*;

fn ramp(w: u32, h: u32, c: u8) -> Image8 {
    let data = (0..w * h * c as u32).map(|i| (i % 251) as u8).collect();
    Image8 {
        width: w,
        height: h,
        channels: c,
        data,
    }
}

#[test]
fn png_round_trips_and_labels() {
    let dir = temp_dir("image_io_png");
    for c in [1u8, 3, 4] {
        let img = ramp(7, 5, c);
        let p = dir.join(format!("c{c}.png"));
        write_png(&p, 7, 5, c, &img.data).unwrap();
        assert_eq!(read_image(&p).unwrap(), img);
    }
    let labels: Vec<u16> = (0..35).map(|i| i * 1000).collect();
    write_png_u16(&dir.join("l16.png"), 7, 5, &labels).unwrap();
    assert_eq!(
        read_label_png(&dir.join("l16.png")).unwrap(),
        (7, 5, labels)
    );
    let l8 = ramp(7, 5, 1);
    write_png(&dir.join("l8.png"), 7, 5, 1, &l8.data).unwrap();
    let (_, _, v) = read_label_png(&dir.join("l8.png")).unwrap();
    assert_eq!(v, l8.data.iter().map(|&x| x as u16).collect::<Vec<_>>());
    std::fs::write(dir.join("bad.jpg"), [0xFF, 0xD8, 0xFF, 0x00]).unwrap();
    let msg = read_image(&dir.join("bad.jpg")).unwrap_err().to_string();
    assert!(msg.contains("bad.jpg") && msg.contains("JPEG"), "{msg}");
}

#[test]
fn box_downscale_averages_blocks() {
    let img = Image8 {
        width: 5,
        height: 4,
        channels: 1,
        data: (0..20).map(|i| i as u8 * 10).collect(),
    };
    let d = box_downscale(&img, 2);
    assert_eq!((d.width, d.height), (2, 2));
    // Block (0,0): 0, 10, 50, 60 → 30; the fifth column is dropped.
    assert_eq!(d.data, [30, 50, 130, 150]);
}

#[test]
fn remap_identity_and_fit_size() {
    let img = ramp(9, 6, 3);
    let same = remap(&img, 9, 6, 1, |x, y| (x, y));
    assert_eq!(same, img);
    let (k, d) = (
        Intrinsics {
            fx: 5.0,
            fy: 5.0,
            cx: 4.5,
            cy: 3.0,
        },
        [0.0; 4],
    );
    let (out, k2) = undistort_resize(&img, k, d, 9, 6);
    assert_eq!((out, k2), (img.clone(), k));
    assert_eq!(fit_size(1080, 1920, Some(64)), (36, 64));
    assert_eq!(fit_size(100, 50, Some(200)), (100, 50));
    assert_eq!(fit_size(100, 50, None), (100, 50));
    // Distortion of the principal point is the identity.
    assert_eq!(distort(0.0, 0.0, [0.3, 0.1, 0.01, 0.02]), (0.0, 0.0));
}

#[test]
fn depth_tiff_round_trip() {
    let dir = temp_dir("image_io_tiff");
    let d: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
    write_depth_tiff(&dir.join("d.tiff"), 4, 3, &d).unwrap();
    assert_eq!(read_depth_tiff(&dir.join("d.tiff")).unwrap(), (4, 3, d));
    assert_eq!(remap_nearest_f32(&[1.0, 2.0, 3.0, 4.0], 2, 2, 1, 1), [4.0]);
}
