//! Cameras for rendering: from a NeRF / instant-ngp `transforms.json` (OpenGL
//! camera-to-world, converted to OpenCV world-to-camera) or a `.sago` scene container.

use std::path::Path;

use sago_engine::raster::Camera;

/// Scales a camera so its longer side is at most `max_size` pixels.
pub fn scaled(cam: Camera, max_size: Option<u32>) -> Camera {
    let Some(m) = max_size else { return cam };
    let long = cam.width.max(cam.height);
    if long <= m || m == 0 {
        return cam;
    }
    let s = m as f32 / long as f32;
    let (w, h) = (
        ((cam.width as f32 * s).round() as u32).max(1),
        ((cam.height as f32 * s).round() as u32).max(1),
    );
    Camera {
        width: w,
        height: h,
        fx: cam.fx * w as f32 / cam.width as f32,
        fy: cam.fy * h as f32 / cam.height as f32,
        cx: cam.cx * w as f32 / cam.width as f32,
        cy: cam.cy * h as f32 / cam.height as f32,
        ..cam
    }
}

/// The cameras of an open scene container, with its image size and near plane 0.01.
pub fn scene_cameras(scene: &sago_datasets::SceneFile) -> Vec<Camera> {
    let (w, h) = (scene.width(), scene.height());
    scene
        .cameras()
        .into_iter()
        .map(|c| Camera {
            width: w,
            height: h,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            viewmat: c.world_to_camera,
            near: 0.01,
        })
        .collect()
}

/// Cameras in file order, from a transforms.json or a .sago container.
pub fn load_cameras(path: &Path) -> Result<Vec<Camera>, String> {
    if path.extension().is_some_and(|e| e == "sago") {
        let scene = sago_datasets::SceneFile::open(path).map_err(|e| e.to_string())?;
        return Ok(scene_cameras(&scene));
    }
    let (file, frames) =
        sago_datasets::import::nerf::load_transforms(path).map_err(|e| e.to_string())?;
    let mut out = vec![];
    for f in &frames {
        let (w, h) = match f.size {
            (Some(w), Some(h)) if w >= 1.0 && h >= 1.0 => (w as u32, h as u32),
            _ => {
                let img = f.image.as_ref().ok_or_else(|| {
                    format!(
                        "{}: frame `{}` gives no w/h and its image is missing, so its size is unknown",
                        file.display(),
                        f.file_path
                    )
                })?;
                let im = sago_datasets::image_io::read_image(img).map_err(|e| e.to_string())?;
                (im.width, im.height)
            }
        };
        let k = f.intrinsics(&file, w, h).map_err(|e| e.to_string())?;
        out.push(Camera {
            width: w,
            height: h,
            fx: k.fx as f32,
            fy: k.fy as f32,
            cx: k.cx as f32,
            cy: k.cy as f32,
            viewmat: f.world_to_camera(),
            near: 0.01,
        });
    }
    if out.is_empty() {
        return Err(format!("{}: no frames", file.display()));
    }
    Ok(out)
}
