//! The built-in depth renderer: analytic ray casting of the body's solids through
//! the centre of every pixel, with the orthographic camera of the [`Scene`].
//!
//! Each solid is only tested against the pixels its projected bounds cover, so a
//! frame costs about (covered pixels × overlapping solids) intersections.

use crate::scene::Scene;
use anyhow::Context;
use glam::DVec3;
use image::{ImageBuffer, Luma};
use std::path::Path;

/// A 16-bit depth map (row-major, top row first; 0 = background).
#[derive(Clone, Debug, PartialEq)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u16>,
}

impl DepthImage {
    pub fn get(&self, i: u32, j: u32) -> u16 {
        self.data[(j * self.width + i) as usize]
    }

    /// Encode as a 16-bit grayscale PNG.
    pub fn to_png(&self) -> anyhow::Result<Vec<u8>> {
        let img: ImageBuffer<Luma<u16>, Vec<u16>> =
            ImageBuffer::from_raw(self.width, self.height, self.data.clone())
                .context("depth image size does not match its data")?;
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png)?;
        Ok(out.into_inner())
    }

    /// Write atomically as a 16-bit grayscale PNG.
    pub fn write_png(&self, path: &Path) -> anyhow::Result<()> {
        motion::atomic::write_file(path, &self.to_png()?)
            .with_context(|| format!("writing {}", path.display()))
    }

    /// Read a grayscale PNG (16-bit; 8-bit images are scaled to 16 bits).
    pub fn read_png(path: &Path) -> anyhow::Result<DepthImage> {
        let img = image::open(path)
            .with_context(|| format!("{}: cannot read the depth image", path.display()))?;
        let img = img.into_luma16();
        Ok(DepthImage {
            width: img.width(),
            height: img.height(),
            data: img.into_raw(),
        })
    }

    /// Pixels that see the body.
    pub fn coverage(&self) -> usize {
        self.data.iter().filter(|&&v| v > 0).count()
    }
}

/// Render one pose.
pub fn render_pose(scene: &Scene, pose: &[DVec3]) -> DepthImage {
    let (w, h) = (scene.camera.width_px, scene.camera.height_px);
    let mut zbuf = vec![f64::INFINITY; (w * h) as usize];
    let cam = &scene.camera;
    for prim in scene.primitives(pose) {
        let (r0, r1) = prim.extent_along(cam.right);
        let (u0, u1) = prim.extent_along(cam.up);
        let c_r = cam.position.dot(cam.right);
        let c_u = cam.position.dot(cam.up);
        // Pixel-centre ranges covering [r0, r1] × [u0, u1].
        let px = |x: f64| (x - c_r) / cam.width_mm * w as f64 + 0.5 * w as f64;
        let py = |y: f64| (0.5 * h as f64) - (y - c_u) / cam.height_mm * h as f64;
        let i0 = (px(r0) - 0.5).floor().max(0.0) as u32;
        let i1 = ((px(r1) - 0.5).ceil().max(-1.0) as i64).min(w as i64 - 1);
        let j0 = (py(u1) - 0.5).floor().max(0.0) as u32;
        let j1 = ((py(u0) - 0.5).ceil().max(-1.0) as i64).min(h as i64 - 1);
        if i1 < 0 || j1 < 0 {
            continue;
        }
        for j in j0..=j1 as u32 {
            for i in i0..=i1 as u32 {
                let (o, d) = scene.pixel_ray(i, j);
                if let Some(t) = prim.intersect(o, d) {
                    let z = &mut zbuf[(j * w + i) as usize];
                    if t < *z {
                        *z = t;
                    }
                }
            }
        }
    }
    DepthImage {
        width: w,
        height: h,
        data: zbuf
            .into_iter()
            .map(|z| if z.is_finite() { scene.encode(z) } else { 0 })
            .collect(),
    }
}

/// Silhouette intersection over union of two depth maps of the same size.
pub fn silhouette_iou(a: &DepthImage, b: &DepthImage) -> f64 {
    assert_eq!(
        (a.width, a.height),
        (b.width, b.height),
        "image sizes differ"
    );
    let (mut inter, mut union) = (0usize, 0usize);
    for (&x, &y) in a.data.iter().zip(&b.data) {
        inter += (x > 0 && y > 0) as usize;
        union += (x > 0 || y > 0) as usize;
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

/// Median absolute difference of the encoded depth, as a fraction of the full
/// range, over pixels where both maps see the body (`None` if none do).
pub fn median_depth_difference(a: &DepthImage, b: &DepthImage) -> Option<f64> {
    assert_eq!(
        (a.width, a.height),
        (b.width, b.height),
        "image sizes differ"
    );
    let mut diffs: Vec<u32> = a
        .data
        .iter()
        .zip(&b.data)
        .filter(|(&x, &y)| x > 0 && y > 0)
        .map(|(&x, &y)| (x as i32 - y as i32).unsigned_abs())
        .collect();
    if diffs.is_empty() {
        return None;
    }
    let mid = diffs.len() / 2;
    let (_, m, _) = diffs.select_nth_unstable(mid);
    Some(*m as f64 / 65535.0)
}

/// Whether `path` holds a whole `size`×`size` PNG (its header says so and it ends
/// with the image-end chunk): a frame a rerun may keep. Anything else there is
/// rendered again.
pub fn is_whole_frame(path: &std::path::Path, size: u32) -> bool {
    const IEND: [u8; 12] = [0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];
    let dims = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .ok()
        .and_then(|r| r.into_dimensions().ok());
    if dims != Some((size, size)) {
        return false;
    }
    use std::io::{Read, Seek, SeekFrom};
    let mut tail = [0u8; 12];
    std::fs::File::open(path)
        .and_then(|mut f| {
            f.seek(SeekFrom::End(-12))?;
            f.read_exact(&mut tail)
        })
        .is_ok()
        && tail == IEND
}
