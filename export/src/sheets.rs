//! Depth-conditioning sheets: K consecutive frames side by side, the ground-truth
//! row above the prediction row, every cell at the same scale (the frames share
//! one camera and depth range), on a canvas whose sides are multiples of 64 (what
//! Stable Diffusion's latent space needs), as an 8-bit grayscale PNG for ControlNet.

use crate::render::DepthImage;
use image::{GrayImage, Luma};
use serde::{Deserialize, Serialize};

/// Sheet sides are rounded up to a multiple of this.
pub const ALIGN: u32 = 64;

pub fn round_up(x: u32, to: u32) -> u32 {
    x.div_ceil(to) * to
}

/// Where one frame sits on a sheet.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// "gt" or "pred".
    pub row: String,
    pub column: usize,
    pub frame: usize,
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// A composed sheet and its layout.
pub struct Sheet {
    pub image: GrayImage,
    pub cells: Vec<Cell>,
}

/// 16-bit depth to 8-bit, keeping every hit above the background's 0.
pub fn to_8bit(v: u16) -> u8 {
    if v == 0 {
        0
    } else {
        (((v as u32) + 128) / 257).clamp(1, 255) as u8
    }
}

/// Compose `rows` (name, frames, images), each with the same number of images of
/// the same size, into one sheet; the grid is centred on the 64-aligned canvas.
pub fn compose(rows: &[(&str, &[usize], &[DepthImage])]) -> anyhow::Result<Sheet> {
    anyhow::ensure!(!rows.is_empty(), "a sheet needs at least one row");
    let k = rows[0].2.len();
    anyhow::ensure!(k > 0, "a sheet needs at least one frame per row");
    let (cw, ch) = (rows[0].2[0].width, rows[0].2[0].height);
    for (name, frames, imgs) in rows {
        anyhow::ensure!(
            imgs.len() == k && frames.len() == k,
            "row {name:?} has {} frames, the first row has {k}",
            imgs.len()
        );
        for (f, img) in frames.iter().zip(imgs.iter()) {
            anyhow::ensure!(
                (img.width, img.height) == (cw, ch),
                "row {name:?} frame {f}: image is {}×{}, the others are {cw}×{ch}",
                img.width,
                img.height
            );
        }
    }
    let grid_w = cw * k as u32;
    let grid_h = ch * rows.len() as u32;
    let (w, h) = (round_up(grid_w, ALIGN), round_up(grid_h, ALIGN));
    let (ox, oy) = ((w - grid_w) / 2, (h - grid_h) / 2);
    let mut image = GrayImage::new(w, h);
    let mut cells = Vec::new();
    for (r, (name, frames, imgs)) in rows.iter().enumerate() {
        for (c, (f, img)) in frames.iter().zip(imgs.iter()).enumerate() {
            let (x0, y0) = (ox + c as u32 * cw, oy + r as u32 * ch);
            for j in 0..ch {
                for i in 0..cw {
                    image.put_pixel(x0 + i, y0 + j, Luma([to_8bit(img.get(i, j))]));
                }
            }
            cells.push(Cell {
                row: name.to_string(),
                column: c,
                frame: *f,
                x: x0,
                y: y0,
                width: cw,
                height: ch,
            });
        }
    }
    Ok(Sheet { image, cells })
}

/// `img` resampled so that its longer side is `side` pixels. Each output pixel
/// averages the hits (non-zero depths) of its footprint when at least half of the
/// footprint is hit, and is background otherwise: silhouettes stay sharp and no
/// depth between the figure and the background is made up.
pub fn resample(img: &DepthImage, side: u32) -> DepthImage {
    let long = img.width.max(img.height).max(1);
    if long == side || img.width == 0 || img.height == 0 {
        return img.clone();
    }
    let scale = side as f64 / long as f64;
    let w = ((img.width as f64 * scale).round() as u32).max(1);
    let h = ((img.height as f64 * scale).round() as u32).max(1);
    let mut data = Vec::with_capacity((w * h) as usize);
    for j in 0..h {
        let y0 = (j as u64 * img.height as u64 / h as u64) as u32;
        let y1 = (((j + 1) as u64 * img.height as u64).div_ceil(h as u64) as u32).max(y0 + 1);
        for i in 0..w {
            let x0 = (i as u64 * img.width as u64 / w as u64) as u32;
            let x1 = (((i + 1) as u64 * img.width as u64).div_ceil(w as u64) as u32).max(x0 + 1);
            let (mut sum, mut hits, mut all) = (0u64, 0u64, 0u64);
            for y in y0..y1.min(img.height) {
                for x in x0..x1.min(img.width) {
                    let v = img.get(x, y);
                    all += 1;
                    if v != 0 {
                        sum += v as u64;
                        hits += 1;
                    }
                }
            }
            data.push(if hits * 2 >= all && hits > 0 {
                (sum / hits) as u16
            } else {
                0
            });
        }
    }
    DepthImage {
        width: w,
        height: h,
        data,
    }
}

/// The windows of `k` consecutive frames among `frames` (sorted): only complete
/// windows of consecutive indices.
pub fn windows(frames: &[usize], k: usize) -> Vec<Vec<usize>> {
    if k == 0 {
        return Vec::new();
    }
    frames
        .chunks(k)
        .filter(|w| w.len() == k && w.windows(2).all(|p| p[1] == p[0] + 1))
        .map(|w| w.to_vec())
        .collect()
}

/// For each whole gait cycle of `period` frames from `start` within `0..n`, the
/// `k` frames spread evenly over it: `start + c·period + round(j·period/k)`.
pub fn cycle_windows(start: usize, period: f64, k: usize, n: usize) -> Vec<Vec<usize>> {
    let mut out = Vec::new();
    if !period.is_finite() || period < 1.0 || k == 0 {
        return out;
    }
    let mut c = 0usize;
    while start as f64 + (c + 1) as f64 * period <= n as f64 {
        let base = start as f64 + c as f64 * period;
        let mut w: Vec<usize> = (0..k)
            .map(|j| (base + j as f64 * period / k as f64).round() as usize)
            .collect();
        w.dedup();
        if w.len() == k && w.iter().all(|&f| f < n) {
            out.push(w);
        }
        c += 1;
    }
    out
}

/// Skeleton colours of the overlay (the paper's Fig. 6(a)).
pub const GROUND_TRUTH_GREEN: [u8; 3] = [40, 200, 60];
pub const PREDICTION_RED: [u8; 3] = [230, 40, 40];

/// One skeleton to draw: 2-D joint positions (pixels), bones, colour.
pub struct Skeleton<'a> {
    pub joints: &'a [[f64; 2]],
    pub bones: &'a [(usize, usize)],
    pub colour: [u8; 3],
}

/// A cell of `width`×`height` with the skeletons drawn in order (later ones on
/// top) on a dark background.
pub fn draw_skeletons(width: u32, height: u32, skeletons: &[Skeleton]) -> image::RgbImage {
    let mut img = image::RgbImage::from_pixel(width, height, image::Rgb([24, 24, 24]));
    let r = (width.min(height) as f64 / 160.0).max(1.0);
    for sk in skeletons {
        let mut dot = |x: f64, y: f64, rad: f64| {
            let (x0, x1) = ((x - rad).floor() as i64, (x + rad).ceil() as i64);
            let (y0, y1) = ((y - rad).floor() as i64, (y + rad).ceil() as i64);
            for yy in y0.max(0)..=y1.min(height as i64 - 1) {
                for xx in x0.max(0)..=x1.min(width as i64 - 1) {
                    let (dx, dy) = (xx as f64 + 0.5 - x, yy as f64 + 0.5 - y);
                    if dx * dx + dy * dy <= rad * rad {
                        img.put_pixel(xx as u32, yy as u32, image::Rgb(sk.colour));
                    }
                }
            }
        };
        for &(a, b) in sk.bones {
            let (Some(pa), Some(pb)) = (sk.joints.get(a), sk.joints.get(b)) else {
                continue;
            };
            if !pa.iter().chain(pb).all(|v| v.is_finite()) {
                continue;
            }
            let len = ((pb[0] - pa[0]).powi(2) + (pb[1] - pa[1]).powi(2)).sqrt();
            // Bounded: a bone off the image costs at most a few image diagonals.
            let steps = (len / (0.5 * r)).ceil().min(4.0 * (width + height) as f64) as usize;
            for k in 0..=steps {
                let t = k as f64 / steps.max(1) as f64;
                dot(pa[0] + t * (pb[0] - pa[0]), pa[1] + t * (pb[1] - pa[1]), r);
            }
        }
        for p in sk.joints {
            if p.iter().all(|v| v.is_finite()) {
                dot(p[0], p[1], 1.6 * r);
            }
        }
    }
    img
}

/// PNG bytes of a colour image.
pub fn rgb_png(img: &image::RgbImage) -> anyhow::Result<Vec<u8>> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

/// Cells side by side in one image.
pub fn strip(cells: &[image::RgbImage]) -> image::RgbImage {
    let w: u32 = cells.iter().map(|c| c.width()).sum();
    let h = cells.iter().map(|c| c.height()).max().unwrap_or(0);
    let mut out = image::RgbImage::new(w.max(1), h.max(1));
    let mut x = 0;
    for c in cells {
        image::imageops::replace(&mut out, c, x as i64, 0);
        x += c.width();
    }
    out
}

impl Sheet {
    pub fn to_png(&self) -> anyhow::Result<Vec<u8>> {
        let mut out = std::io::Cursor::new(Vec::new());
        self.image.write_to(&mut out, image::ImageFormat::Png)?;
        Ok(out.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eight_bit_keeps_hits_visible() {
        assert_eq!(to_8bit(0), 0);
        assert_eq!(to_8bit(1), 1);
        assert_eq!(to_8bit(65535), 255);
        assert_eq!(to_8bit(32896), 128);
    }

    #[test]
    fn resampling_keeps_depths_and_silhouettes() {
        // A 4×4 image: left half hit at depth 1000, right half background.
        let data = (0..16).map(|k| if k % 4 < 2 { 1000 } else { 0 }).collect();
        let img = DepthImage {
            width: 4,
            height: 4,
            data,
        };
        let half = resample(&img, 2);
        assert_eq!((half.width, half.height), (2, 2));
        assert_eq!(half.data, [1000, 0, 1000, 0]);
        let double = resample(&img, 8);
        assert_eq!((double.width, double.height), (8, 8));
        assert_eq!(double.get(3, 5), 1000);
        assert_eq!(double.get(4, 5), 0);
        assert_eq!(resample(&img, 4).data, img.data);
    }

    #[test]
    fn windows_are_complete_and_consecutive() {
        let f: Vec<usize> = (0..10).collect();
        assert_eq!(windows(&f, 4), vec![vec![0, 1, 2, 3], vec![4, 5, 6, 7]]);
        assert!(windows(&[0, 1, 3, 4], 4).is_empty());
    }

    #[test]
    fn cycle_windows_spread_over_one_cycle() {
        let w = cycle_windows(5, 33.0, 4, 80);
        assert_eq!(w, vec![vec![5, 13, 22, 30], vec![38, 46, 55, 63]]);
        for win in &w {
            assert!(win[3] - win[0] < 33);
        }
        assert!(cycle_windows(5, 33.0, 4, 37).is_empty());
        assert!(cycle_windows(0, f64::NAN, 4, 100).is_empty());
    }

    #[test]
    fn overlay_draws_both_colours() {
        let gt = [[10.0, 10.0], [10.0, 50.0]];
        let pred = [[30.0, 10.0], [30.0, 50.0]];
        let bones = [(0, 1)];
        let img = draw_skeletons(
            64,
            64,
            &[
                Skeleton {
                    joints: &gt,
                    bones: &bones,
                    colour: GROUND_TRUTH_GREEN,
                },
                Skeleton {
                    joints: &pred,
                    bones: &bones,
                    colour: PREDICTION_RED,
                },
            ],
        );
        assert_eq!(img.get_pixel(10, 30).0, GROUND_TRUTH_GREEN);
        assert_eq!(img.get_pixel(30, 30).0, PREDICTION_RED);
        assert_eq!(img.get_pixel(50, 30).0, [24, 24, 24]);
    }
}
