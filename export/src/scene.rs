//! The scene shared by both depth renderers: body, camera and depth range.
//!
//! The camera is **orthographic** and looks at the walker from the right side (the
//! walker faces image right), with the world's up axis as image up. It frames every
//! frame of every clip of a sequence (ground truth and prediction together), and the
//! depth range (near, far) is fixed for the whole sequence, so nothing moves or
//! flickers from frame to frame except the body. Orthographic projection keeps the
//! scale of the figure independent of its distance and makes the built-in renderer
//! and Blender agree pixel for pixel.
//!
//! Depth convention (ControlNet): with `z` the distance from the camera plane along
//! the view axis, the pixel value is `(far − z) / (far − near)`, near = bright,
//! stored as 16-bit grayscale; pixels that see no body are 0 (hits are at least 1).

use crate::body::{BodySpec, Primitive};
use glam::DVec3;
use retime::fk::Pose;
use retime::skeleton::joint_index;
use serde::{Deserialize, Serialize};

/// Orthographic camera. `position` is the centre of the image on the camera plane.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub projection: String,
    pub position: DVec3,
    /// Image right, image up and viewing direction (unit vectors, right-handed:
    /// `right = view × up`).
    pub right: DVec3,
    pub up: DVec3,
    pub view: DVec3,
    /// Size of the viewed rectangle (mm).
    pub width_mm: f64,
    pub height_mm: f64,
    /// Image size in pixels.
    pub width_px: u32,
    pub height_px: u32,
}

/// Everything both renderers need.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub camera: Camera,
    /// Depth range (mm from the camera plane) mapped to bright (near) … dark (far).
    pub near: f64,
    pub far: f64,
    pub body: BodySpec,
    /// A plain statement of the encoding, for readers of the JSON.
    pub depth_encoding: String,
}

/// Depth-range margin beyond the body's nearest and farthest points (fraction of the range).
const DEPTH_MARGIN: f64 = 0.06;
/// Frame margin around the motion's silhouette (fraction of its larger side, each side).
const FRAME_MARGIN: f64 = 0.06;
/// Distance of the camera plane in front of the nearest possible surface (mm).
const CAMERA_CLEARANCE: f64 = 500.0;

impl Scene {
    /// Frame all `clips` (each a list of poses, mm) with a square `size`×`size` image.
    pub fn frame(body: &BodySpec, clips: &[&[Pose]], size: u32) -> anyhow::Result<Scene> {
        body.validate()?;
        anyhow::ensure!(
            size >= 8,
            "image size {size} is too small (at least 8 pixels)"
        );
        let poses: Vec<&Pose> = clips.iter().flat_map(|c| c.iter()).collect();
        anyhow::ensure!(!poses.is_empty(), "the sequence has no frames to render");
        let (right, up, view) = side_view_axes(&poses);

        let mut lo = DVec3::splat(f64::INFINITY);
        let mut hi = DVec3::splat(f64::NEG_INFINITY);
        for pose in &poses {
            for prim in body.primitives(pose) {
                for (k, axis) in [right, up, view].into_iter().enumerate() {
                    let (a, b) = prim.extent_along(axis);
                    lo[k] = lo[k].min(a);
                    hi[k] = hi[k].max(b);
                }
            }
        }
        anyhow::ensure!(
            lo.is_finite() && hi.is_finite(),
            "the poses contain non-finite joint positions"
        );
        let side = (hi.x - lo.x).max(hi.y - lo.y) * (1.0 + 2.0 * FRAME_MARGIN);
        let centre_r = 0.5 * (lo.x + hi.x);
        let centre_u = 0.5 * (lo.y + hi.y);
        let plane = lo.z - CAMERA_CLEARANCE;
        let range = (hi.z - lo.z).max(1.0);
        let near = lo.z - DEPTH_MARGIN * range - plane;
        let far = hi.z + DEPTH_MARGIN * range - plane;
        Ok(Scene {
            camera: Camera {
                projection: "orthographic".into(),
                position: right * centre_r + up * centre_u + view * plane,
                right,
                up,
                view,
                width_mm: side,
                height_mm: side,
                width_px: size,
                height_px: size,
            },
            near,
            far,
            body: body.clone(),
            depth_encoding: "value = (far - z) / (far - near), z = distance from the camera \
                             plane along the view axis; 16-bit grayscale; background 0, hits >= 1"
                .into(),
        })
    }

    /// The 16-bit value of a surface at depth `z` (near = bright; never 0, which is background).
    pub fn encode(&self, z: f64) -> u16 {
        let v = ((self.far - z) / (self.far - self.near)).clamp(0.0, 1.0);
        ((v * 65535.0).round() as u16).max(1)
    }

    /// Depth (mm from the camera plane) of a 16-bit value; `None` for background.
    pub fn decode(&self, value: u16) -> Option<f64> {
        (value > 0).then(|| self.far - value as f64 / 65535.0 * (self.far - self.near))
    }

    /// The ray (origin on the camera plane, direction) through the centre of pixel (i, j),
    /// j counted from the top row.
    pub fn pixel_ray(&self, i: u32, j: u32) -> (DVec3, DVec3) {
        let c = &self.camera;
        let x = ((i as f64 + 0.5) / c.width_px as f64 - 0.5) * c.width_mm;
        let y = (0.5 - (j as f64 + 0.5) / c.height_px as f64) * c.height_mm;
        (c.position + c.right * x + c.up * y, c.view)
    }

    /// The continuous pixel coordinates (i, j) of a world point.
    pub fn project(&self, p: DVec3) -> (f64, f64) {
        let c = &self.camera;
        let d = p - c.position;
        let i = (d.dot(c.right) / c.width_mm + 0.5) * c.width_px as f64;
        let j = (0.5 - d.dot(c.up) / c.height_mm) * c.height_px as f64;
        (i, j)
    }

    /// Depth of a point (mm from the camera plane).
    pub fn depth_of(&self, p: DVec3) -> f64 {
        (p - self.camera.position).dot(self.camera.view)
    }

    /// The solids of one pose.
    pub fn primitives(&self, pose: &Pose) -> Vec<Primitive> {
        self.body.primitives(pose)
    }
}

/// Image right, up and viewing direction for a side view of the walker.
///
/// Up is the world axis closest to the mean pelvis-to-head direction (y for the
/// Human3.6M data, whatever the file's convention otherwise); the walker's left is
/// the mean right-hip-to-left-hip direction, flattened; the camera stands on the
/// walker's right and looks towards their left, so the walker faces image right.
pub fn side_view_axes(poses: &[&Pose]) -> (DVec3, DVec3, DVec3) {
    let j = |n: &str| joint_index(n).expect("skeleton joint");
    let (hips, head, lhip, rhip) = (j("Hips"), j("HeadSite"), j("LeftUpLeg"), j("RightUpLeg"));
    let mut up_sum = DVec3::ZERO;
    let mut left_sum = DVec3::ZERO;
    for p in poses {
        up_sum += (p[head] - p[hips]).normalize_or_zero();
        left_sum += (p[lhip] - p[rhip]).normalize_or_zero();
    }
    let up = snap_to_axis(up_sum);
    let mut left = left_sum - up * left_sum.dot(up);
    if left.length_squared() < 1e-12 {
        left = up.any_orthonormal_vector();
    }
    let view = left.normalize();
    let right = view.cross(up);
    (right, up, view)
}

fn snap_to_axis(v: DVec3) -> DVec3 {
    let a = v.abs();
    if a.x >= a.y && a.x >= a.z {
        DVec3::X * v.x.signum()
    } else if a.y >= a.z {
        DVec3::Y * v.y.signum()
    } else {
        DVec3::Z * v.z.signum()
    }
}
