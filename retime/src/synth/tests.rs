//! Tests of the generator: layout, determinism, gait ground truth and the written
//! dataset.

use super::clock::{Clock, BEFORE};
use super::gait::subject_style;
use super::pose::get;
use super::*;
use glam::DVec3;
use motion::dataset::SequenceId;
use motion::fk::{positions, FkOptions, Pose, RootPose};
use motion::format::{format_motion, parse_motion, Motion};
use motion::skeleton::{COLUMNS, LEFT_FOOT, OFFSETS_MM, RIGHT_FOOT};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{PI, TAU};
use std::path::Path;

fn short_opts(seed: u64) -> SynthOptions {
    SynthOptions {
        seed,
        subjects: vec![5, 9],
        min_frames: 1500,
        max_frames: 1700,
        ..SynthOptions::default()
    }
}

fn global(m: &Motion) -> Vec<Pose> {
    positions(
        m,
        FkOptions {
            every: 1,
            keep_root: true,
        },
    )
}

/// Right-foot height above the root and global speed (mm/frame, central difference).
fn foot_signals(pos: &[Pose]) -> (Vec<f64>, Vec<f64>) {
    let n = pos.len();
    let h: Vec<f64> = pos.iter().map(|p| p[RIGHT_FOOT].y - p[0].y).collect();
    let v: Vec<f64> = (0..n)
        .map(|t| {
            let (a, b) = (t.saturating_sub(1), (t + 1).min(n - 1));
            (pos[b][RIGHT_FOOT] - pos[a][RIGHT_FOOT]).length() / (b - a) as f64
        })
        .collect();
    (h, v)
}

/// A plain right-foot contact detector: the foot is in contact while it is in the
/// lowest fifth of its height range above the root and moves slower than 6 mm per
/// frame; a placement is the first frame of a contact lasting at least 5 frames.
fn detect(pos: &[Pose]) -> Vec<usize> {
    let (h, v) = foot_signals(pos);
    let mut sorted = h.clone();
    sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let lo = sorted[sorted.len() / 50];
    let hi = sorted[sorted.len() - 1 - sorted.len() / 50];
    let thr = lo + 0.2 * (hi - lo);
    let contact: Vec<bool> = (0..h.len()).map(|t| h[t] < thr && v[t] < 6.0).collect();
    let mut out = Vec::new();
    let mut t = 1;
    while t < contact.len() {
        if contact[t] && !contact[t - 1] {
            let len = contact[t..].iter().take_while(|&&c| c).count();
            if len >= 5 {
                out.push(t);
            }
            t += len;
        } else {
            t += 1;
        }
    }
    out
}

fn one(subject: u32, action: &str, sub: u32, seed: u64) -> SynthSequence {
    generate_sequence(&SequenceId::new(subject, action, sub), &short_opts(seed))
}

#[test]
fn same_seed_is_identical_and_other_seeds_differ() {
    let id = SequenceId::new(7, "walkingtogether", 2);
    let a = generate_sequence(&id, &short_opts(3));
    let b = generate_sequence(&id, &short_opts(3));
    assert_eq!(format_motion(&a.motion), format_motion(&b.motion));
    assert_eq!(a, b);
    let c = generate_sequence(&id, &short_opts(4));
    assert_ne!(format_motion(&a.motion), format_motion(&c.motion));
    // Other sequences of the same seed differ too.
    let d = generate_sequence(&SequenceId::new(7, "walkingtogether", 1), &short_opts(3));
    assert_ne!(format_motion(&a.motion), format_motion(&d.motion));
    // A sequence does not depend on which others are generated alongside it.
    let mut wide = short_opts(3);
    wide.subjects = vec![1, 7, 11];
    let all = generate(&wide);
    assert_eq!(all.iter().find(|q| q.id == id).unwrap(), &a);
}

#[test]
fn layout_frame_counts_and_columns_like_the_release() {
    let opts = SynthOptions::default();
    let all = generate(&opts);
    assert_eq!(all.len(), 28);
    let ids: Vec<String> = all.iter().map(|q| q.id.to_string()).collect();
    assert_eq!(ids[0], "S1/walking_1");
    assert_eq!(ids[3], "S1/walkingtogether_2");
    assert_eq!(ids[27], "S11/walkingtogether_2");
    let mut lengths = Vec::new();
    for q in &all {
        let n = q.motion.len();
        assert!((1500..=3500).contains(&n), "{}: {n} frames", q.id);
        lengths.push(n);
        assert!(
            (55.0..=86.0).contains(&q.period),
            "{}: period {}",
            q.id,
            q.period
        );
        assert_eq!(q.motion.frames[0][..6], [0.0; 6], "{}: frame 0 root", q.id);
        for f in &q.motion.frames {
            assert!(f.iter().all(|v| v.is_finite()));
            // Hinges (knees, toes, elbows) rotate about x only, end sites not at all.
            for j in [2, 4, 7, 9, 18, 26] {
                assert_eq!(
                    (f[4 + 3 * j], f[5 + 3 * j]),
                    (0.0, 0.0),
                    "{}: joint {j}",
                    q.id
                );
            }
            for j in [5, 10, 15, 20, 21, 22, 23, 28, 29, 30, 31] {
                assert_eq!(get(f, j), DVec3::ZERO, "{}: joint {j}", q.id);
            }
        }
    }
    lengths.sort();
    assert!(lengths[27] - lengths[0] > 300, "lengths vary: {lengths:?}");
}

#[test]
fn text_format_round_trips() {
    let q = one(5, "walking", 1, 0);
    let text = format_motion(&q.motion);
    let back = parse_motion(text.as_bytes(), Path::new("synth.txt")).unwrap();
    assert_eq!(back.len(), q.motion.len());
    for (a, b) in back.frames.iter().zip(&q.motion.frames) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= 5.1e-8);
        }
    }
    assert_eq!(format_motion(&back), text);
    let first = text.lines().next().unwrap();
    assert_eq!(first.split(',').count(), COLUMNS);
    assert!(first.starts_with("0.0000000,0.0000000,0.0000000,0.0000000,0.0000000,0.0000000,"));
}

/// Every true placement survives the trip through the anchor CSV, whose
/// last entry is dropped as an end marker when it equals the last frame.
#[test]
fn anchors_survive_the_csv_and_its_end_marker_rule() {
    for seed in 0..6 {
        let seqs = generate(&SynthOptions {
            seed,
            ..SynthOptions::default()
        });
        let csv = anchors_csv(&seqs);
        let table = crate::anchors::parse_csv(&csv, std::path::Path::new("anchors.csv")).unwrap();
        for q in &seqs {
            let row = table.get(&q.id).unwrap();
            let (kept, _) = crate::anchors::strip_end_marker(row, q.motion.frames.len());
            let placements: Vec<usize> = kept.anchors.iter().copied().filter(|&a| a > 0).collect();
            assert_eq!(placements, q.anchors, "seed {seed}, {}", q.id);
        }
    }
}

#[test]
fn cycle_lengths_vary_around_the_period() {
    for (s, a, sub) in [
        (1, "walking", 1),
        (6, "walkingtogether", 2),
        (11, "walking", 2),
    ] {
        let q = one(s, a, sub, 1);
        let n = q.motion.len();
        assert!(q.anchors.windows(2).all(|w| w[0] < w[1]), "{}", q.id);
        assert!(q.anchors[0] >= 1 && *q.anchors.last().unwrap() < n);
        // The anchors cover the sequence: no gap at either end longer than a cycle.
        assert!((q.anchors[0] as f64) < 1.2 * q.period);
        assert!(((n - q.anchors.last().unwrap()) as f64) < 1.2 * q.period);
        let cycles: Vec<f64> = q.anchors.windows(2).map(|w| (w[1] - w[0]) as f64).collect();
        let mean = cycles.iter().sum::<f64>() / cycles.len() as f64;
        let sd =
            (cycles.iter().map(|c| (c - mean).powi(2)).sum::<f64>() / cycles.len() as f64).sqrt();
        assert!(
            (mean - q.period).abs() < 0.05 * q.period,
            "{}: mean {mean} vs {}",
            q.id,
            q.period
        );
        assert!(
            sd > 0.025 * q.period,
            "{}: cycles barely vary (sd {sd})",
            q.id
        );
        for c in &cycles {
            assert!(
                (c - q.period).abs() <= 0.1 * q.period + 1.0,
                "{}: cycle {c} vs {}",
                q.id,
                q.period
            );
        }
    }
    // The largest allowed variation, on a subject outside the release's list.
    let mut wild = short_opts(1);
    wild.subjects = vec![3];
    wild.tempo_variation = 0.3;
    let q = generate_sequence(&SequenceId::new(3, "walking", 1), &wild);
    for w in q.anchors.windows(2) {
        assert!(((w[1] - w[0]) as f64 - q.period).abs() <= 0.3 * q.period + 1.0);
    }
    let (h, v) = foot_signals(&global(&q.motion));
    for &a in &q.anchors[1..q.anchors.len() - 1] {
        assert!(v[a - 1..=a + 1].iter().cloned().fold(f64::MAX, f64::min) < 3.0);
        assert!(h[a] < h[a - (0.2 * q.period) as usize]);
    }
    // Without tempo variation every cycle lasts the period (to rounding).
    let mut steady = short_opts(1);
    steady.tempo_variation = 0.0;
    let q = generate_sequence(&SequenceId::new(8, "walking", 1), &steady);
    for w in q.anchors.windows(2) {
        assert!(((w[1] - w[0]) as f64 - q.period).abs() <= 1.0);
    }
}

#[test]
fn right_foot_lands_at_the_anchors() {
    for (s, a, sub) in [
        (5, "walking", 1),
        (8, "walkingtogether", 1),
        (9, "walking", 2),
    ] {
        let q = one(s, a, sub, 2);
        let pos = global(&q.motion);
        let (h, v) = foot_signals(&pos);
        for w in q.anchors.windows(2) {
            let (a0, a1) = (w[0], w[1]);
            let len = (a1 - a0) as f64;
            let cycle = &h[a0..a1];
            let lo = cycle.iter().cloned().fold(f64::MAX, f64::min);
            let hi = cycle.iter().cloned().fold(f64::MIN, f64::max);
            assert!(
                hi - lo > 100.0,
                "{}: swing lifts the foot ({lo}..{hi})",
                q.id
            );
            // At the placement the foot is near its lowest and (nearly) stopped.
            assert!(
                h[a0] - lo < 0.2 * (hi - lo),
                "{} at {a0}: {} above lowest {lo}",
                q.id,
                h[a0]
            );
            let peak = v[a0..a1].iter().cloned().fold(0.0, f64::max);
            assert!(
                v[a0] < 0.15 * peak,
                "{} at {a0}: foot speed {} (swing peak {peak})",
                q.id,
                v[a0]
            );
            let settled = v[a0 - 1..=a0 + 1].iter().cloned().fold(f64::MAX, f64::min);
            assert!(settled < 3.0, "{} at {a0}: foot speed {settled}", q.id);
            // Mid-swing it is well up.
            let mid = a0 + (0.8 * len) as usize;
            assert!(h[mid] - lo > 0.5 * (hi - lo), "{} at {mid}", q.id);
            // Flat stance: the foot stays put on the ground.
            let (s0, s1) = (a0 + (0.1 * len) as usize, a0 + (0.38 * len) as usize);
            let drift = (pos[s1][RIGHT_FOOT] - pos[s0][RIGHT_FOOT]).length();
            assert!(drift < 4.0, "{}: stance foot slid {drift} mm", q.id);
            assert!(v[s0..s1].iter().all(|&x| x < 2.0), "{}", q.id);
        }
        // The ground stays level: stance heights agree across the sequence.
        let stance_y: Vec<f64> = q
            .anchors
            .iter()
            .map(|&a| pos[a + 10][RIGHT_FOOT].y)
            .collect();
        let spread = stance_y.iter().cloned().fold(f64::MIN, f64::max)
            - stance_y.iter().cloned().fold(f64::MAX, f64::min);
        assert!(
            spread < 5.0,
            "{}: ground height varies by {spread} mm",
            q.id
        );
    }
}

#[test]
fn a_contact_detector_finds_the_anchors() {
    for (s, a, sub) in [
        (1, "walking", 2),
        (7, "walkingtogether", 1),
        (11, "walkingtogether", 2),
    ] {
        let q = one(s, a, sub, 5);
        let found = detect(&global(&q.motion));
        // Every true placement is found within ±2 frames, nothing else is.
        let inner: Vec<usize> = q
            .anchors
            .iter()
            .cloned()
            .filter(|&a| a > 3 && a + 8 < q.motion.len())
            .collect();
        for a in &inner {
            assert!(
                found.iter().any(|f| f.abs_diff(*a) <= 2),
                "{}: anchor {a} not found in {found:?}",
                q.id
            );
        }
        for f in &found {
            assert!(
                q.anchors.iter().any(|a| a.abs_diff(*f) <= 2),
                "{}: spurious {f}",
                q.id
            );
        }
    }
}

#[test]
fn walks_forward_along_its_facing() {
    for (s, a, sub) in [(6, "walking", 1), (9, "walkingtogether", 2)] {
        let q = one(s, a, sub, 0);
        let n = q.motion.len();
        let traj = motion::fk::root_trajectory(&q.motion);
        let path: f64 = traj
            .windows(2)
            .map(|w| (w[1].translation - w[0].translation).length())
            .sum();
        let net = (traj[n - 1].translation - traj[0].translation).length();
        let cycles = n as f64 / q.period;
        // About one of the subject's strides per cycle (0.7–1.3 m).
        let stride = subject_style(0, s).stride;
        assert!((680.0..1300.0).contains(&stride));
        let per_cycle = path / cycles;
        assert!(
            per_cycle > 0.85 * stride && per_cycle < 1.15 * stride,
            "{}: {per_cycle} mm per cycle",
            q.id
        );
        assert!(net > 0.3 * path, "{}: net {net} of {path}", q.id);
        // Forward is the body's +z: the per-frame change is mostly along it.
        let fwd: f64 = q.motion.frames[1..].iter().map(|f| f[2]).sum::<f64>() / (n - 1) as f64;
        let side: f64 = q.motion.frames[1..].iter().map(|f| f[0]).sum::<f64>() / (n - 1) as f64;
        let up: f64 = q.motion.frames[1..].iter().map(|f| f[1]).sum::<f64>() / (n - 1) as f64;
        assert!(fwd > 10.0, "{}: forward {fwd} mm/frame", q.id);
        assert!(
            side.abs() < 0.1 * fwd && up.abs() < 0.05 * fwd,
            "{}: {side} {up}",
            q.id
        );
        // The root stays at walking height above the feet.
        let pos = global(&q.motion);
        let bob: Vec<f64> = pos
            .iter()
            .map(|p| p[0].y - p[RIGHT_FOOT].y.min(p[LEFT_FOOT].y))
            .collect();
        let lo = bob.iter().cloned().fold(f64::MAX, f64::min);
        let hi = bob.iter().cloned().fold(f64::MIN, f64::max);
        assert!(
            lo > 780.0 && hi < 900.0 && hi - lo > 10.0,
            "{}: root height {lo}..{hi}",
            q.id
        );
    }
}

#[test]
fn walkingtogether_turns_and_walking_goes_straighter() {
    let heading_change = |q: &SynthSequence| {
        let traj = motion::fk::root_trajectory(&q.motion);
        let fwd = |r: &RootPose| {
            let z = r.rotation.transpose() * DVec3::Z;
            z.x.atan2(z.z)
        };
        let mut total = 0.0;
        for w in traj.windows(2) {
            let d = fwd(&w[1]) - fwd(&w[0]);
            total += (d + PI).rem_euclid(TAU) - PI;
        }
        total.abs()
    };
    for sub in [1, 2] {
        let w = one(5, "walking", sub, 0);
        let t = one(5, "walkingtogether", sub, 0);
        let (hw, ht) = (heading_change(&w), heading_change(&t));
        let per_m = |q: &SynthSequence, h: f64| h / (q.motion.len() as f64 / q.period);
        assert!(per_m(&t, ht) > 0.04, "walkingtogether turns: {ht} rad");
        assert!(
            per_m(&w, hw) < per_m(&t, ht),
            "walking {hw} vs together {ht}"
        );
    }
}

#[test]
fn arms_swing_against_the_legs() {
    let q = one(8, "walking", 2, 0);
    let pos = positions(
        &q.motion,
        FkOptions {
            every: 1,
            keep_root: false,
        },
    );
    // In the root frame +z is forward.
    let legs: Vec<f64> = pos
        .iter()
        .map(|p| p[RIGHT_FOOT].z - p[LEFT_FOOT].z)
        .collect();
    let arms: Vec<f64> = pos.iter().map(|p| p[19].z - p[27].z).collect();
    let corr = correlation(&legs, &arms);
    assert!(
        corr > 0.6,
        "left wrist forward when the right foot is: r = {corr}"
    );
    let swing = arms.iter().cloned().fold(f64::MIN, f64::max)
        - arms.iter().cloned().fold(f64::MAX, f64::min);
    assert!(swing > 150.0, "wrists swing {swing} mm");
    // Upright: head above the root, feet below, hands beside the hips.
    for p in pos.iter().step_by(97) {
        assert!(p[15].y > 600.0 && p[RIGHT_FOOT].y < -700.0 && p[LEFT_FOOT].y < -700.0);
        assert!(p[19].x > 100.0 && p[27].x < -100.0 && p[19].y < 200.0 && p[19].y > -250.0);
    }
}

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

#[test]
fn subjects_have_their_own_style() {
    let a = one(1, "walking", 1, 0);
    let b = one(1, "walking", 2, 0);
    let c = one(9, "walking", 1, 0);
    // A subject's sequences share a nominal period (within a few percent).
    assert!((a.period - b.period).abs() <= 0.04 * a.period + 0.5);
    assert_ne!(subject_style(0, 1).stride, subject_style(0, 9).stride);
    assert_ne!(format_motion(&a.motion), format_motion(&c.motion));
}

#[test]
fn anchors_csv_has_the_authors_columns() {
    let seqs = generate(&short_opts(2));
    let csv = anchors_csv(&seqs);
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(
        lines[0],
        "Dataset,Period,OurDualWindowDCT,HisRepFixedDCT,Start Frame"
    );
    assert_eq!(lines.len(), seqs.len() + 1);
    assert!(csv.ends_with('\n'));
    for (line, q) in lines[1..].iter().zip(&seqs) {
        let cols: Vec<&str> = line.split(',').collect();
        assert_eq!(SequenceId::from_csv_name(cols[0]).as_ref(), Some(&q.id));
        assert_eq!(cols[1].parse::<f64>().unwrap(), q.period);
        assert_eq!(&cols[2..5], &["mp4", "mp4", "0"]);
        let anchors: Vec<usize> = cols[5..].iter().map(|c| c.parse().unwrap()).collect();
        assert_eq!(anchors, q.anchors);
    }
    assert!(lines[1].starts_with("walking1_s5.txt,"));
}

#[test]
fn dataset_is_written_whole_and_reproducibly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("synth");
    let mut opts = short_opts(6);
    opts.subjects = vec![5];
    opts.actions = vec!["walking".into()];
    let seqs = write_dataset(&out, &opts).unwrap();
    assert_eq!(seqs.len(), 2);
    let found = motion::dataset::discover(&out).unwrap();
    assert_eq!(found.len(), 2);
    for (q, (id, path)) in seqs.iter().zip(&found) {
        assert_eq!(&q.id, id);
        assert_eq!(
            std::fs::read_to_string(path).unwrap(),
            format_motion(&q.motion)
        );
    }
    assert_eq!(
        std::fs::read_to_string(out.join(ANCHORS_FILE)).unwrap(),
        anchors_csv(&seqs)
    );
    let first = std::fs::read(out.join("S5/walking_1.txt")).unwrap();
    // Rewriting replaces the folder with identical bytes and leaves nothing beside it.
    write_dataset(&out, &opts).unwrap();
    assert_eq!(std::fs::read(out.join("S5/walking_1.txt")).unwrap(), first);
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["synth".to_string()]);
    // Bad options: an error naming the field, and the old output is untouched.
    opts.max_frames = 10;
    let e = write_dataset(&out, &opts).unwrap_err().to_string();
    assert!(e.contains("max_frames"), "{e}");
    assert_eq!(std::fs::read(out.join("S5/walking_1.txt")).unwrap(), first);
}

#[test]
fn options_are_validated() {
    assert!(SynthOptions::default().validate().is_ok());
    let bad = [
        SynthOptions {
            subjects: vec![],
            ..SynthOptions::default()
        },
        SynthOptions {
            subjects: vec![5, 5],
            ..SynthOptions::default()
        },
        SynthOptions {
            actions: vec!["walking1".into()],
            ..SynthOptions::default()
        },
        SynthOptions {
            actions: vec!["Walk ing".into()],
            ..SynthOptions::default()
        },
        SynthOptions {
            min_frames: 100,
            ..SynthOptions::default()
        },
        SynthOptions {
            tempo_variation: 0.5,
            ..SynthOptions::default()
        },
        SynthOptions {
            tempo_variation: f64::NAN,
            ..SynthOptions::default()
        },
    ];
    for o in bad {
        assert!(o.validate().is_err(), "{o:?}");
    }
}

#[test]
fn forward_kinematics_keeps_bones_and_clock_is_monotone() {
    let q = one(6, "walkingtogether", 1, 9);
    let pos = global(&q.motion);
    for p in pos.iter().step_by(211) {
        for j in 1..32 {
            let parent = motion::skeleton::PARENTS[j].unwrap();
            let len = DVec3::from(OFFSETS_MM[j]).length();
            assert!(((p[j] - p[parent]).length() - len).abs() < 1e-6);
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let clock = Clock::new(&mut rng, 70.0, 0.1, 2000);
    let mut last = clock.phase(0.0);
    for t in 1..20000 {
        let p = clock.phase(t as f64 * 0.1);
        assert!(p > last);
        let rate = (p - last) / 0.1;
        assert!(
            rate > 1.0 / 70.0 / 1.25 && rate < 1.0 / 70.0 / 0.75,
            "rate {rate}"
        );
        last = p;
    }
    for (k, &s) in clock.strikes().iter().enumerate() {
        assert!((clock.phase(s) - (k as f64 - BEFORE as f64)).abs() < 1e-9);
    }
}

#[test]
fn contacts_and_clearance_hold_across_seeds() {
    let ids = [
        (1, "walking", 1),
        (6, "walkingtogether", 2),
        (8, "walking", 2),
        (11, "walkingtogether", 1),
    ];
    for seed in [11, 12] {
        for (i, (s, a, sub)) in ids.iter().enumerate() {
            if (i + seed as usize) % 2 == 1 {
                continue;
            }
            let q = one(*s, a, *sub, seed);
            let pos = global(&q.motion);
            let found = detect(&pos);
            for &a in q
                .anchors
                .iter()
                .filter(|&&a| a > 3 && a + 8 < q.motion.len())
            {
                assert!(
                    found.iter().any(|f| f.abs_diff(a) <= 2),
                    "seed {seed} {}: anchor {a}",
                    q.id
                );
            }
            // The ground is where the ball of the foot rests in flat stance; no
            // foot point goes below it.
            let ground: Vec<f64> = q
                .anchors
                .windows(2)
                .map(|w| pos[w[0] + (w[1] - w[0]) / 4][motion::skeleton::RIGHT_TOE].y)
                .collect();
            let g = ground.iter().sum::<f64>() / ground.len() as f64;
            for p in &pos {
                for j in [3, 4, 5, 8, 9, 10] {
                    assert!(
                        p[j].y > g - 3.0,
                        "seed {seed} {}: joint {j} {} below ground {g}",
                        q.id,
                        p[j].y
                    );
                }
            }
        }
    }
}

#[test]
fn zero_columns_match_the_release() {
    let Some(dir) = testkit::h36m_dir() else {
        return;
    };
    let real = motion::format::read_motion(&dir.join("S5/walking_1.txt")).unwrap();
    let synth = one(5, "walking", 1, 0);
    let zero = |m: &Motion, c: usize| m.frames[1..].iter().all(|f| f[c].abs() < 5e-8);
    for c in 0..COLUMNS {
        assert_eq!(zero(&real, c), zero(&synth.motion, c), "column {c}");
    }
    // Similar ranges of the main angles (hip flexion, knee flexion, toe bend).
    let range = |m: &Motion, c: usize| {
        let v: Vec<f64> = m.frames.iter().map(|f| f[c]).collect();
        (
            v.iter().cloned().fold(f64::MAX, f64::min),
            v.iter().cloned().fold(f64::MIN, f64::max),
        )
    };
    for c in [6, 9, 15, 21, 24, 30] {
        let (rl, rh) = range(&real, c);
        let (sl, sh) = range(&synth.motion, c);
        assert!(
            (sh - sl) > 0.5 * (rh - rl) && (sh - sl) < 2.0 * (rh - rl),
            "column {c}: {sl}..{sh} vs {rl}..{rh}"
        );
    }
}

#[test]
fn the_projects_csv_reader_and_detector_agree() {
    let seqs = generate(&short_opts(8));
    let table = crate::anchors::parse_csv(&anchors_csv(&seqs), Path::new(ANCHORS_FILE)).unwrap();
    assert_eq!(table.entries.len(), seqs.len());
    for q in &seqs {
        let e = table.get(&q.id).unwrap();
        assert_eq!((e.period, e.start, &e.anchors), (q.period, 0, &q.anchors));
        crate::anchors::validate(e, q.motion.len(), Path::new(ANCHORS_FILE), true).unwrap();
    }
    for q in seqs.iter().step_by(3) {
        let found = crate::anchors::detect(&q.motion, crate::anchors::DetectOptions::default());
        let inner: Vec<usize> = q
            .anchors
            .iter()
            .cloned()
            .filter(|&a| a > 3 && a + 8 < q.motion.len())
            .collect();
        assert_eq!(
            crate::anchors::matched(&inner, &found, 2),
            inner.len(),
            "{}: {found:?} vs {inner:?}",
            q.id
        );
    }
}

#[test]
#[ignore]
fn timing() {
    let t0 = std::time::Instant::now();
    let all = generate(&SynthOptions::default());
    println!(
        "generate default ({} seqs, {} frames): {:?}",
        all.len(),
        all.iter().map(|q| q.motion.len()).sum::<usize>(),
        t0.elapsed()
    );
    let dir = tempfile::tempdir().unwrap();
    let t0 = std::time::Instant::now();
    write_dataset(&dir.path().join("d"), &SynthOptions::default()).unwrap();
    println!("write_dataset default: {:?}", t0.elapsed());
}
