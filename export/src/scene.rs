//! The scene shared by both depth renderers: body, camera and depth range.
//!
//! The camera is **orthographic** and by default looks at the walker from the right
//! side (the walker faces image right), with the world's up axis as image up; other
//! [`View`]s turn it about the up axis. It frames every frame of every clip of a
//! sequence (ground truth and prediction together) with one fixed box, the subject
//! centred and its larger side filling [`FILL`] of the image, and the depth range
//! (near, far) is fixed for the whole sequence, so nothing moves or flickers from
//! frame to frame except the body ([`Scene::frame_spans`]: for a walk that turns,
//! one such camera per gait cycle, each along its own heading, at one scale and
//! depth range). Orthographic projection keeps the
//! scale of the figure independent of its distance and makes the built-in renderer
//! and Blender agree pixel for pixel.
//!
//! Depth convention (ControlNet): with `z` the distance from the camera plane along
//! the view axis, the pixel value is `(far − z) / (far − near)`, near = bright,
//! stored as 16-bit grayscale; pixels that see no body are 0 (hits are at least 1).

use crate::body::{BodySpec, Primitive};
use glam::DVec3;
use motion::fk::Pose;
use motion::skeleton::joint_index;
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

/// A camera's image right, image up and viewing direction.
pub type Axes = (DVec3, DVec3, DVec3);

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
    /// The joint names poses are listed in (absent: the Human3.6M skeleton's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joints: Option<Vec<String>>,
}

/// Where the camera stands around the subject.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum View {
    /// Side-on to the walking direction, on the walker's right (walker faces image right).
    Side,
    Front,
    Back,
    /// Between front and the walker's right.
    ThreeQuarter,
    /// Degrees about the up axis from the front, towards the walker's right (90 = side).
    Azimuth(f64),
}

impl View {
    /// `side`, `front`, `back`, `three-quarter` or `azimuth=DEG`.
    pub fn parse(s: &str) -> anyhow::Result<View> {
        Ok(match s.trim() {
            "side" => View::Side,
            "front" => View::Front,
            "back" => View::Back,
            "three-quarter" | "three_quarter" | "3/4" => View::ThreeQuarter,
            other => {
                let deg = other
                    .strip_prefix("azimuth=")
                    .and_then(|d| d.trim().parse::<f64>().ok())
                    .filter(|d| d.is_finite() && d.abs() <= 3600.0)
                    .ok_or_else(|| {
                        anyhow::anyhow!(
                            "--view {s:?}: expected side, front, back, three-quarter or azimuth=DEG (|DEG| ≤ 3600)"
                        )
                    })?;
                View::Azimuth(deg)
            }
        })
    }

    pub(crate) fn azimuth_deg(self) -> f64 {
        match self {
            View::Front => 0.0,
            View::ThreeQuarter => 45.0,
            View::Side => 90.0,
            View::Back => 180.0,
            View::Azimuth(d) => d,
        }
    }

    /// Image right, up and viewing direction for a subject standing along `up`
    /// and facing (or walking) `forward` (horizontal).
    pub fn axes(self, up: DVec3, forward: DVec3) -> (DVec3, DVec3, DVec3) {
        let up = up.normalize();
        let fwd = (forward - up * forward.dot(up))
            .try_normalize()
            .unwrap_or_else(|| up.any_orthonormal_vector());
        let char_right = fwd.cross(up);
        let a = self.azimuth_deg().to_radians();
        let towards_camera = fwd * a.cos() + char_right * a.sin();
        let view = -towards_camera;
        (view.cross(up), up, view)
    }
}

/// Depth-range margin beyond the body's nearest and farthest points (fraction of the range).
const DEPTH_MARGIN: f64 = 0.06;
/// Fraction of the image side the motion's box fills along its larger side.
pub const FILL: f64 = 0.85;
/// Largest image side (pixels) a scene may have.
pub const MAX_SIZE: u32 = 8192;
/// Distance of the camera plane in front of the nearest possible surface (mm).
const CAMERA_CLEARANCE: f64 = 500.0;

impl Scene {
    /// Frame all `clips` (each a list of Human3.6M poses, mm) with a square
    /// `size`×`size` image, seen from the walker's right side.
    pub fn frame(body: &BodySpec, clips: &[&[Pose]], size: u32) -> anyhow::Result<Scene> {
        body.validate()?;
        let poses: Vec<&Pose> = clips.iter().flat_map(|c| c.iter()).collect();
        anyhow::ensure!(!poses.is_empty(), "the sequence has no frames to render");
        let axes = side_view_axes(&poses);
        Scene::frame_axes(body, None, clips, size, axes)
    }

    /// Frame all `clips` of a rig whose joints are `joints` (None: Human3.6M) with
    /// the camera axes `(right, up, view)`: one box over every frame of every clip.
    pub fn frame_axes<P: AsRef<[DVec3]>>(
        body: &BodySpec,
        joints: Option<Vec<String>>,
        clips: &[&[P]],
        size: u32,
        (right, up, view): (DVec3, DVec3, DVec3),
    ) -> anyhow::Result<Scene> {
        match &joints {
            Some(n) => body.validate_names(n)?,
            None => body.validate()?,
        }
        anyhow::ensure!(
            (8..=MAX_SIZE).contains(&size),
            "image size {size}: must be between 8 and {MAX_SIZE} pixels"
        );
        let mut scene = Scene {
            camera: Camera {
                projection: "orthographic".into(),
                position: DVec3::ZERO,
                right,
                up,
                view,
                width_mm: 1.0,
                height_mm: 1.0,
                width_px: size,
                height_px: size,
            },
            near: 0.0,
            far: 1.0,
            body: body.clone(),
            depth_encoding: "value = (far - z) / (far - near), z = distance from the camera \
                             plane along the view axis; 16-bit grayscale; background 0, hits >= 1"
                .into(),
            joints,
        };
        let mut lo = DVec3::splat(f64::INFINITY);
        let mut hi = DVec3::splat(f64::NEG_INFINITY);
        let mut any = false;
        for clip in clips {
            for pose in clip.iter() {
                any = true;
                for prim in scene.primitives(pose.as_ref()) {
                    for (k, axis) in [right, up, view].into_iter().enumerate() {
                        let (a, b) = prim.extent_along(axis);
                        lo[k] = lo[k].min(a);
                        hi[k] = hi[k].max(b);
                    }
                }
            }
        }
        anyhow::ensure!(any, "the sequence has no frames to render");
        anyhow::ensure!(
            lo.is_finite() && hi.is_finite(),
            "the poses contain non-finite joint positions"
        );
        let side = (hi.x - lo.x).max(hi.y - lo.y).max(1e-6) / FILL;
        let centre_r = 0.5 * (lo.x + hi.x);
        let centre_u = 0.5 * (lo.y + hi.y);
        let plane = lo.z - CAMERA_CLEARANCE;
        let range = (hi.z - lo.z).max(1.0);
        scene.near = lo.z - DEPTH_MARGIN * range - plane;
        scene.far = hi.z + DEPTH_MARGIN * range - plane;
        scene.camera.position = right * centre_r + up * centre_u + view * plane;
        scene.camera.width_mm = side;
        scene.camera.height_mm = side;
        Ok(scene)
    }

    /// One camera per span of frames, given its camera axes: each frames every
    /// pose of the clip, as [`Scene::frame_axes`] does, seen along its span's axes,
    /// and all share one scale and one depth range (the largest), so that cells of
    /// different spans compare: only the viewing direction differs. (The whole clip
    /// in each box, not the span's poses alone: a span that crouches or reaches
    /// out would otherwise shift the figure in its cells.)
    pub fn frame_spans<P: AsRef<[DVec3]>>(
        body: &BodySpec,
        joints: Option<Vec<String>>,
        clips: &[&[P]],
        size: u32,
        spans: &[Axes],
    ) -> anyhow::Result<Vec<Scene>> {
        anyhow::ensure!(!spans.is_empty(), "the sequence has no frames to render");
        let mut scenes = Vec::with_capacity(spans.len());
        for axes in spans {
            scenes.push(Scene::frame_axes(body, joints.clone(), clips, size, *axes)?);
        }
        let side = scenes.iter().map(|s| s.camera.width_mm).fold(0.0, f64::max);
        let near = scenes.iter().map(|s| s.near).fold(f64::INFINITY, f64::min);
        let far = scenes
            .iter()
            .map(|s| s.far)
            .fold(f64::NEG_INFINITY, f64::max);
        for s in &mut scenes {
            s.camera.width_mm = side;
            s.camera.height_mm = side;
            s.near = near;
            s.far = far;
        }
        Ok(scenes)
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

    /// The solids of one pose (joints in the order of [`Scene::joints`]).
    pub fn primitives(&self, pose: &[DVec3]) -> Vec<Primitive> {
        match &self.joints {
            Some(names) => self.body.primitives_named(names, pose),
            None => {
                let p: &Pose = pose.try_into().expect("a Human3.6M pose has 32 joints");
                self.body.primitives(p)
            }
        }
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

/// The coordinate axis (signed) nearest to `v`.
pub(crate) fn snap_to_axis(v: DVec3) -> DVec3 {
    let a = v.abs();
    if a.x >= a.y && a.x >= a.z {
        DVec3::X * v.x.signum()
    } else if a.y >= a.z {
        DVec3::Y * v.y.signum()
    } else {
        DVec3::Z * v.z.signum()
    }
}
