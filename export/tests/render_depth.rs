//! The built-in renderer's depth convention and the stability of the sequence's
//! camera and depth range.

mod render_support;

use export::body::BodySpec;
use export::render::{render_pose, DepthImage};
use export::scene::Scene;
use export::skeletal::from_motion;
use motion::fk::Pose;

fn poses() -> Vec<Pose> {
    from_motion(&render_support::swing_motion(100), 2, false).positions()
}

#[test]
fn nearer_is_brighter_and_linear_in_depth() {
    let poses = poses();
    let scene = Scene::frame(&BodySpec::h36m_default(), &[&poses], 96).unwrap();
    let pose = poses[5];
    // The same pose 50 mm farther from the camera (still inside the depth range).
    let shift = scene.camera.view * 50.0;
    let mut farther = pose;
    for p in farther.iter_mut() {
        *p += shift;
    }
    let a = render_pose(&scene, &pose);
    let b = render_pose(&scene, &farther);
    assert!(
        a.coverage() > 300,
        "the body covers {} pixels",
        a.coverage()
    );
    // Orthographic: the silhouette does not change with distance.
    assert_eq!(a.coverage(), b.coverage());
    let expected = 50.0 / (scene.far - scene.near) * 65535.0;
    let mut checked = 0;
    for (&x, &y) in a.data.iter().zip(&b.data) {
        assert_eq!(x == 0, y == 0);
        if x > 0 {
            let d = x as f64 - y as f64;
            assert!(
                (d - expected).abs() <= 1.0,
                "brightness drop {d}, expected {expected:.1}"
            );
            checked += 1;
        }
    }
    assert!(checked > 300);
}

#[test]
fn decoded_depth_lies_on_the_nearest_surface() {
    let poses = poses();
    let scene = Scene::frame(&BodySpec::h36m_default(), &[&poses], 64).unwrap();
    let img = render_pose(&scene, &poses[11]);
    let prims = scene.primitives(&poses[11]);
    for j in 0..64 {
        for i in 0..64 {
            let (o, d) = scene.pixel_ray(i, j);
            let nearest = prims
                .iter()
                .filter_map(|p| p.intersect(o, d))
                .fold(f64::INFINITY, f64::min);
            match scene.decode(img.get(i, j)) {
                None => assert!(
                    nearest.is_infinite(),
                    "pixel ({i},{j}) is background but the ray hits"
                ),
                Some(z) => {
                    let tol = (scene.far - scene.near) / 65535.0;
                    assert!(
                        (z - nearest).abs() <= tol,
                        "pixel ({i},{j}): {z} vs {nearest}"
                    );
                }
            }
        }
    }
}

#[test]
fn one_camera_and_depth_range_fit_every_frame() {
    let poses = poses();
    let size = 48;
    let scene = Scene::frame(&BodySpec::h36m_default(), &[&poses], size).unwrap();
    let mut lo = u16::MAX;
    let mut hi = 0u16;
    for pose in &poses {
        let img = render_pose(&scene, pose);
        for j in 0..size {
            for i in 0..size {
                let v = img.get(i, j);
                if i == 0 || j == 0 || i == size - 1 || j == size - 1 {
                    assert_eq!(v, 0, "the body touches the image border at ({i},{j})");
                }
                if v > 0 {
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
        }
    }
    // Never clamped at either end of the range, and the range is used, not wasted.
    assert!(lo > 1 && hi < 65535, "values {lo}..{hi}");
    assert!(
        hi - lo > 30000,
        "values {lo}..{hi} use too little of the range"
    );
    // The scene is a function of the sequence alone: framing it again gives the same.
    let again = Scene::frame(&BodySpec::h36m_default(), &[&poses], size).unwrap();
    assert_eq!(scene, again);
}

#[test]
fn walker_faces_image_right_with_head_up() {
    let poses = poses();
    let scene = Scene::frame(&BodySpec::h36m_default(), &[&poses], 64).unwrap();
    let j = |n: &str| motion::skeleton::joint_index(n).unwrap();
    let p = &poses[0];
    let (_, head_y) = scene.project(p[j("HeadSite")]);
    let (_, foot_y) = scene.project(p[j("LeftFoot")]);
    assert!(head_y < foot_y, "head below the feet");
    let (toe_x, _) = scene.project(p[j("LeftToeSite")]);
    let (heel_x, _) = scene.project(p[j("LeftFoot")]);
    assert!(toe_x > heel_x, "the toes point to image left");
    // The right side of the body is nearer the camera.
    assert!(scene.depth_of(p[j("RightUpLeg")]) < scene.depth_of(p[j("LeftUpLeg")]));
}

#[test]
fn png_round_trip_and_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let img = DepthImage {
        width: 3,
        height: 2,
        data: vec![0, 1, 2, 65535, 40000, 7],
    };
    let path = dir.path().join("f.png");
    img.write_png(&path).unwrap();
    assert_eq!(DepthImage::read_png(&path).unwrap(), img);
    std::fs::write(&path, b"not a png").unwrap();
    let e = DepthImage::read_png(&path).unwrap_err();
    assert!(format!("{e:#}").contains("f.png"), "{e:#}");
    let empty: Vec<Pose> = Vec::new();
    let e = Scene::frame(&BodySpec::h36m_default(), &[&empty], 64).unwrap_err();
    assert!(e.to_string().contains("no frames"), "{e}");
}
