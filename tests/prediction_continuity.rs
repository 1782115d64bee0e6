//! A prediction BVH that a skinned mesh can follow: between consecutive frames where
//! a joint, its parent and its children move less than 5 mm, the joint's rotation
//! turns by at most 90°, and every Euler channel is unwrapped (no step above 180°).
//! On Human3.6M S5/walking_1 with a small model (trained on the synthetic data in
//! the test, so that it runs in seconds).

use export::bvh::Bvh;
use glam::DMat3;

mod support;
use support::neft_ok;

fn angle_deg(a: DMat3, b: DMat3) -> f64 {
    let d = a.transpose() * b;
    let c = ((d.x_axis.x + d.y_axis.y + d.z_axis.z - 1.0) / 2.0).clamp(-1.0, 1.0);
    c.acos().to_degrees()
}

#[test]
fn prediction_rotations_do_not_flip_where_positions_barely_move() {
    let Some(h36m) = testkit::h36m_dir() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    support::train_small(&runs, "m");
    let out = tmp.path().join("export");
    neft_ok(&[
        "export",
        "--data",
        h36m.to_str().unwrap(),
        "--sequence",
        "S5/walking_1",
        "--checkpoint",
        runs.join("m/train").to_str().unwrap(),
        "--format",
        "bvh",
        "--out",
        out.to_str().unwrap(),
    ]);
    let bvh = Bvh::read(&out.join("S5/walking_1/pred.bvh")).unwrap();
    let n = bvh.joints.len();
    let children: Vec<Vec<usize>> = (0..n)
        .map(|j| {
            (0..n)
                .filter(|&k| bvh.joints[k].parent == Some(j))
                .collect()
        })
        .collect();
    let world: Vec<Vec<_>> = (0..bvh.frames.len()).map(|f| bvh.world(f)).collect();
    let local = |f: usize, j: usize| match bvh.joints[j].parent {
        Some(p) => world[f][p].0.transpose() * world[f][j].0,
        None => world[f][j].0,
    };
    let (mut checked, mut worst) = (0usize, 0.0f64);
    for j in (0..n).filter(|&j| !bvh.joints[j].channels.is_empty() && !children[j].is_empty()) {
        let near: Vec<usize> = std::iter::once(j)
            .chain(bvh.joints[j].parent)
            .chain(children[j].iter().copied())
            .collect();
        for f in 1..bvh.frames.len() {
            let moved = near
                .iter()
                .map(|&k| (world[f][k].1 - world[f - 1][k].1).length())
                .fold(0.0, f64::max);
            if moved >= 5.0 {
                continue;
            }
            checked += 1;
            let turn = angle_deg(local(f - 1, j), local(f, j));
            worst = worst.max(turn);
            assert!(
                turn <= 90.0,
                "{} turns {turn:.1}° between frames {} and {f} while it and its neighbours move {moved:.2} mm",
                bvh.joints[j].name,
                f - 1
            );
        }
    }
    // The check covers most of the file, not a handful of frames.
    assert!(checked > 10_000, "only {checked} joint/frame pairs checked");
    eprintln!("{checked} joint/frame pairs moving < 5 mm: largest turn {worst:.1}°");
    // Unwrapped Euler angles: no rotation channel steps by more than 180°.
    for (f, w) in bvh.frames.windows(2).enumerate() {
        for (k, (a, b)) in w[0].iter().zip(&w[1]).enumerate().skip(3) {
            assert!(
                (b - a).abs() <= 180.0,
                "channel {k} steps from {a} to {b} at frame {}",
                f + 1
            );
        }
    }
}
