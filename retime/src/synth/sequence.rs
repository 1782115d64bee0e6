//! Sequence generation: the per-sequence plan and the frames built from it.

use super::clock::Clock;
use super::feet::{leg_ik, FootPlanner, FootState, Side};
use super::gait::{subject_style, Style, JITTER_POS, JITTER_ROT, REACH};
use super::options::{SynthOptions, SynthSequence};
use super::path::{left_of, WalkPath};
use super::pose::{frame_y, get, pitch, roll, set, small_rotation, smooth, stored, yaw, Wobble};
use super::seed::{fnv1a, mix, SEQUENCE_STREAM};
use glam::{DMat3, DVec3};
use motion::dataset::SequenceId;
use motion::fk::{root_delta, RootPose};
use motion::format::{Frame, Motion};
use motion::skeleton::{COLUMNS, OFFSETS_MM};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::f64::consts::{PI, TAU};

/// Everything drawn for one sequence besides the subject's style.
pub(super) struct SequencePlan {
    pub(super) frames: usize,
    pub(super) period: f64,
    pub(super) stride: f64,
    pub(super) arm_scale: f64,
    pub(super) head_yaw: f64,
    pub(super) heading: (f64, f64, f64, f64, f64),
    pub(super) clock: Clock,
}

pub(super) fn plan(
    id: &SequenceId,
    opts: &SynthOptions,
    style: &Style,
    rng: &mut ChaCha8Rng,
) -> SequencePlan {
    let together = id.action.contains("together");
    let frames = rng.gen_range(opts.min_frames..=opts.max_frames);
    let slow = if together { 1.04 } else { 1.0 };
    // The authors' periods are whole or half frames; keep ours so too.
    let period = (2.0 * style.period * slow * rng.gen_range(0.97..1.03)).round() / 2.0;
    let stride = style.stride * rng.gen_range(0.97..1.03) * if together { 0.95 } else { 1.0 };
    let heading0 = rng.gen_range(-PI..PI);
    let (curvature, meander) = if together {
        let radius = rng.gen_range(8000.0..20000.0);
        let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        (sign / radius, rng.gen_range(0.03..0.08))
    } else {
        (0.0, rng.gen_range(0.04..0.12))
    };
    let wavelength = rng.gen_range(6000.0..15000.0);
    let meander_phase = rng.gen_range(0.0..TAU);
    let arm_scale = if together { 0.85 } else { 1.0 } * rng.gen_range(0.92..1.08);
    let head_yaw = if together {
        let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        sign * rng.gen_range(0.08..0.2)
    } else {
        rng.gen_range(-0.04..0.04)
    };
    let clock = Clock::new(rng, period, opts.tempo_variation, frames);
    SequencePlan {
        frames,
        period,
        stride,
        arm_scale,
        head_yaw,
        heading: (heading0, curvature, meander, wavelength, meander_phase),
        clock,
    }
}

/// Generate one sequence. Deterministic in (`opts.seed`, `id`); the subject's style
/// depends on (`opts.seed`, `id.subject`) only.
///
/// Panics if `opts` are invalid (see [`SynthOptions::validate`]).
pub fn generate_sequence(id: &SequenceId, opts: &SynthOptions) -> SynthSequence {
    if let Err(e) = opts.validate() {
        panic!("invalid synthetic-data options: {e}");
    }
    let style = subject_style(opts.seed, id.subject);
    let mut rng = ChaCha8Rng::seed_from_u64(mix(&[
        opts.seed,
        SEQUENCE_STREAM,
        id.subject as u64,
        fnv1a(&id.action),
        id.subaction as u64,
    ]));
    let plan = plan(id, opts, &style, &mut rng);
    let n = plan.frames;
    let phases: Vec<f64> = (0..n).map(|t| plan.clock.phase(t as f64)).collect();

    let (heading0, curvature, meander, wavelength, meander_phase) = plan.heading;
    let path = WalkPath {
        s0: 0.0,
        ds: 1.0,
        points: Vec::new(),
        heading0,
        curvature,
        meander,
        wavelength,
        meander_phase,
    }
    .build(
        plan.stride * (phases[0] - 3.0),
        plan.stride * (phases[n - 1] + 3.0),
    );
    let feet = [
        FootPlanner::new(&path, &style, plan.stride, plan.period, Side::Right),
        FootPlanner::new(&path, &style, plan.stride, plan.period, Side::Left),
    ];

    // Noise sources (drawn in a fixed order).
    let noise = Noise::draw(&mut rng);

    // Pass 1: pelvis in the ground plane, feet, and the pelvis height (the pelvis
    // noise is drawn last, after the other noise sources).
    let wob_pelvis = Wobble::new(&mut rng, 0.01);
    let (pass1, limit, keys) = ground_pass(&phases, &path, &feet, &style, plan.stride, &wob_pelvis);
    let height = pelvis_height(keys, &limit);

    // Pass 2: joint rotations.
    let (mut frames, roots) = pose_pass(&pass1, &phases, &height, &style, &plan, &noise, &mut rng);
    root_columns(&mut frames, &roots);

    let anchors = placements(&plan.clock, n);
    SynthSequence {
        id: id.clone(),
        motion: Motion { frames },
        period: plan.period,
        anchors,
    }
}

/// The smooth noise sources of a sequence's trunk, arms and arm-swing amplitude.
struct Noise {
    lumbar: Wobble,
    chest: Wobble,
    neck: Wobble,
    head: Wobble,
    clav: [Wobble; 2],
    arm: [Wobble; 2],
    hand: [Wobble; 2],
    amp: Wobble,
}

impl Noise {
    /// Draw the sources in a fixed order.
    fn draw(rng: &mut ChaCha8Rng) -> Noise {
        let lumbar = Wobble::new(rng, 0.015);
        let chest = Wobble::new(rng, 0.015);
        let neck = Wobble::new(rng, 0.02);
        let head = Wobble::new(rng, 0.05);
        let clav = [Wobble::new(rng, 0.02), Wobble::new(rng, 0.02)];
        let arm = [Wobble::new(rng, 0.03), Wobble::new(rng, 0.03)];
        let hand = [Wobble::new(rng, 0.06), Wobble::new(rng, 0.06)];
        let amp = Wobble::new(rng, 0.08);
        Noise {
            lumbar,
            chest,
            neck,
            head,
            clav,
            arm,
            hand,
            amp,
        }
    }
}

/// A frame of pass 1: the pelvis in the ground plane and both feet.
struct Pose1 {
    g0: DMat3,
    heading: f64,
    root_xz: DVec3,
    feet: [FootState; 2],
}

/// Pass 1: pelvis in the ground plane, feet, and the pelvis height. The height
/// passes through key values set by the supporting leg's planned knee flexion
/// (nearly straight at its heel strike, flexed under the load, straighter at
/// mid-stance), is interpolated smoothly between them and limited by what every
/// leg can reach; the vertical bob emerges from that.
///
/// Returns the frames, the highest pelvis each frame's legs can reach, and the
/// height keys `(frame, height)`.
fn ground_pass(
    phases: &[f64],
    path: &WalkPath,
    feet: &[FootPlanner; 2],
    style: &Style,
    stride: f64,
    wob_pelvis: &Wobble,
) -> (Vec<Pose1>, Vec<f64>, Vec<(f64, f64)>) {
    let n = phases.len();
    let legs = |side: Side| {
        let [_, k, a, _] = side.joints();
        (OFFSETS_MM[k][1].abs(), OFFSETS_MM[a][1].abs())
    };
    let mut pass1 = Vec::with_capacity(n);
    let mut limit = Vec::with_capacity(n);
    let mut keys: Vec<(f64, f64)> = Vec::new();
    // Pelvic obliquity (the swing side drops) and tilt, plus a little noise. They are
    // taken relative to frame 0, whose root frame is the integrated trajectory's
    // frame: so that frame stays level and the ground stays at one height in it.
    let pelvis = |ph: f64, t: f64| {
        roll(-style.pelvis_roll * (TAU * (ph - 0.05)).sin())
            * pitch(style.pelvis_tilt * (2.0 * TAU * (ph - 0.1)).cos())
            * small_rotation(wob_pelvis.at(t))
    };
    let pelvis0_inv = pelvis(phases[0], 0.0).transpose();
    for (t, &ph) in phases.iter().enumerate() {
        let tf = t as f64;
        let s = stride * (ph + style.surge * (2.0 * TAU * (ph - 0.06)).sin() / (2.0 * TAU));
        let h = path.heading(s);
        let lateral = -style.sway * (TAU * (ph - 0.05)).sin();
        let root_xz = path.point(s) + left_of(h) * lateral;
        let g0 = yaw(h + style.pelvis_twist * (TAU * ph).cos()) * pelvis(ph, tf) * pelvis0_inv;
        let fs = [feet[0].state(ph), feet[1].state(ph - 0.5)];
        let mut lim = f64::INFINITY;
        for (side, f) in [Side::Right, Side::Left].into_iter().zip(fs.iter()) {
            let hip = g0 * DVec3::from(OFFSETS_MM[side.joints()[0]]);
            let horiz2 = (f.ankle - root_xz - hip).with_y(0.0).length_squared();
            let (l1, l2) = legs(side);
            let r = REACH * (l1 + l2);
            lim = lim.min(f.ankle.y - hip.y + (r * r - horiz2).max(0.0).sqrt());
            // A key where this foot's phase crosses a key phase.
            if t > 0 {
                let (fp, prev) = (ph - side.offset(), phases[t - 1] - side.offset());
                for (key_phase, knee) in [
                    (0.0, style.knee_strike),
                    (0.12, style.knee_loading),
                    (0.30, style.knee_mid),
                ] {
                    if (prev - key_phase).floor() < (fp - key_phase).floor() {
                        let d2 = l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * knee.cos();
                        keys.push((tf, f.ankle.y - hip.y + (d2 - horiz2).max(0.0).sqrt()));
                    }
                }
            }
        }
        limit.push(lim);
        pass1.push(Pose1 {
            g0,
            heading: h,
            root_xz,
            feet: fs,
        });
    }
    (pass1, limit, keys)
}

/// The pelvis height through the keys, eased between them and kept within reach.
fn pelvis_height(mut keys: Vec<(f64, f64)>, limit: &[f64]) -> Vec<f64> {
    let n = limit.len();
    keys.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut height: Vec<f64> = (0..n)
        .map(|t| {
            let t = t as f64;
            let k = keys.partition_point(|k| k.0 <= t);
            if k == 0 {
                keys[0].1
            } else if k == keys.len() {
                keys[k - 1].1
            } else {
                let (a, b) = (keys[k - 1], keys[k]);
                let u = (t - a.0) / (b.0 - a.0);
                a.1 + (b.1 - a.1) * (0.5 - 0.5 * (PI * u).cos())
            }
        })
        .zip(limit)
        .map(|(y, l)| y.min(*l))
        .collect();
    // Smooth the reach limit's kinks, staying within reach.
    for _ in 0..2 {
        height = smooth(&height, 2.0);
        for (y, l) in height.iter_mut().zip(limit) {
            *y = y.min(*l);
        }
    }
    height
}

/// Pass 2: the joint rotations of every frame, and each frame's root pose (with a
/// little position jitter).
fn pose_pass(
    pass1: &[Pose1],
    phases: &[f64],
    height: &[f64],
    style: &Style,
    plan: &SequencePlan,
    noise: &Noise,
    rng: &mut ChaCha8Rng,
) -> (Vec<Frame>, Vec<RootPose>) {
    let n = pass1.len();
    let mut frames = Vec::with_capacity(n);
    let mut roots = Vec::with_capacity(n);
    for (t, (p, &ph)) in pass1.iter().zip(phases).enumerate() {
        let tf = t as f64;
        let cyc = TAU * ph;
        let mut f: Frame = [0.0; COLUMNS];
        let jitter = DVec3::new(
            rng.gen_range(-JITTER_POS..JITTER_POS),
            rng.gen_range(-JITTER_POS..JITTER_POS),
            rng.gen_range(-JITTER_POS..JITTER_POS),
        );
        let root = p.root_xz + DVec3::Y * height[t];
        let g0 = p.g0;
        roots.push(RootPose {
            rotation: g0.transpose(),
            translation: root + jitter,
        });

        // Legs.
        for (side, foot) in [Side::Right, Side::Left].into_iter().zip(p.feet.iter()) {
            let [hj, kj, aj, tj] = side.joints();
            let hip = root + g0 * DVec3::from(OFFSETS_MM[hj]);
            let fwd = DVec3::new(foot.yaw.sin(), 0.0, foot.yaw.cos());
            let (g_thigh, knee) = leg_ik(
                hip,
                foot.ankle,
                fwd,
                OFFSETS_MM[kj][1].abs(),
                OFFSETS_MM[aj][1].abs(),
            );
            let g_shank = g_thigh * pitch(knee);
            let g_foot = yaw(foot.yaw) * pitch(style.foot_pitch - foot.pitch);
            set(&mut f, hj, stored(&g0, &g_thigh));
            set(&mut f, kj, DVec3::new(-knee, 0.0, 0.0));
            set(&mut f, aj, stored(&g_shank, &g_foot));
            // The toes stay level: they bend back as much as the foot pitches down.
            set(
                &mut f,
                tj,
                DVec3::new(style.foot_pitch - foot.pitch, 0.0, 0.0),
            );
        }

        // Trunk: the chest counter-rotates against the pelvis.
        let h = p.heading;
        let twist = cyc.cos();
        let g_lumbar = yaw(h + 0.3 * (style.pelvis_twist - style.chest_twist) * twist)
            * pitch(style.lean + 0.01 * (2.0 * cyc).cos())
            * roll(0.5 * style.trunk_roll * cyc.sin())
            * small_rotation(noise.lumbar.at(tf));
        let g_chest = yaw(h - style.chest_twist * twist)
            * pitch(style.lean + style.chest_lean)
            * roll(style.trunk_roll * cyc.sin())
            * small_rotation(noise.chest.at(tf));
        let g_neck = yaw(h + 0.5 * plan.head_yaw - 0.5 * style.chest_twist * twist)
            * pitch(style.neck_pitch)
            * small_rotation(noise.neck.at(tf));
        let g_head = yaw(h + plan.head_yaw)
            * pitch(style.head_pitch + 0.01 * (2.0 * cyc).cos())
            * small_rotation(noise.head.at(tf));
        set(&mut f, 11, stored(&g0, &g_lumbar));
        set(&mut f, 12, stored(&g_lumbar, &g_chest));
        set(&mut f, 13, stored(&g_chest, &g_neck));
        set(&mut f, 14, stored(&g_neck, &g_head));

        // Arms swing against the legs: the right arm is back when the right foot is
        // forward (at its heel strike).
        let chest_fwd = g_chest * DVec3::Z;
        let amp = style.arm_swing * plan.arm_scale * (1.0 + noise.amp.at(tf).x);
        for (i, (side, [sj, aj, ej, hj])) in [
            (Side::Left, [16, 17, 18, 19]),
            (Side::Right, [24, 25, 26, 27]),
        ]
        .into_iter()
        .enumerate()
        {
            let sgn = side.sign();
            let swing_unit = sgn * (cyc - TAU * style.arm_lag).cos();
            let swing = style.arm_forward + amp * swing_unit;
            let clav_local =
                DVec3::new(sgn, -style.clavicle_drop, -0.08 + 0.05 * swing_unit).normalize();
            let g_clav =
                frame_y(g_chest * clav_local, chest_fwd) * small_rotation(noise.clav[i].at(tf));
            let arm_dir =
                g_chest * (roll(sgn * style.arm_abduction) * pitch(-swing) * DVec3::NEG_Y);
            let g_arm = frame_y(arm_dir, chest_fwd) * small_rotation(noise.arm[i].at(tf));
            let elbow = style.elbow_flex + style.elbow_swing * swing_unit;
            set(&mut f, sj, stored(&g_chest, &g_clav));
            set(&mut f, aj, stored(&g_clav, &g_arm));
            set(&mut f, ej, DVec3::new(-elbow, 0.0, 0.0));
            let hand = DVec3::new(style.hand.x, sgn * style.hand.y, sgn * style.hand.z)
                + noise.hand[i].at(tf);
            set(&mut f, hj, hand);
        }

        // A little measurement jitter on every rotating joint (hinges stay hinges).
        for j in [1, 3, 6, 8, 11, 12, 13, 14, 16, 17, 19, 24, 25, 27] {
            let v = get(&f, j)
                + DVec3::new(
                    rng.gen_range(-JITTER_ROT..JITTER_ROT),
                    rng.gen_range(-JITTER_ROT..JITTER_ROT),
                    rng.gen_range(-JITTER_ROT..JITTER_ROT),
                );
            set(&mut f, j, v);
        }
        for j in [2, 4, 7, 9, 18, 26] {
            f[3 + 3 * j] += rng.gen_range(-JITTER_ROT..JITTER_ROT);
        }
        frames.push(f);
    }
    (frames, roots)
}

/// Root columns: per-frame changes in the previous root frame; frame 0 is zero.
fn root_columns(frames: &mut [Frame], roots: &[RootPose]) {
    let n = frames.len();
    for t in 1..n {
        let (d, r) = root_delta(&roots[t - 1], &roots[t]);
        frames[t][..3].copy_from_slice(&d.to_array());
        frames[t][3..6].copy_from_slice(&r.to_array());
    }
}

/// The right-foot placements: the clock's heel strikes that are frames of the
/// sequence.
fn placements(clock: &Clock, n: usize) -> Vec<usize> {
    clock
        .strikes()
        .iter()
        .map(|&s| s.round())
        // Not the last frame: in the anchor CSV a last entry equal to the last
        // frame is the sequence's end marker, so such a placement would be lost.
        .filter(|&s| s >= 1.0 && s < (n - 1) as f64)
        .map(|s| s as usize)
        .collect()
}

/// Generate every sequence the options name (in [`SynthOptions::ids`] order), in
/// parallel; the result does not depend on the number of threads.
///
/// Panics if `opts` are invalid (see [`SynthOptions::validate`]).
pub fn generate(opts: &SynthOptions) -> Vec<SynthSequence> {
    if let Err(e) = opts.validate() {
        panic!("invalid synthetic-data options: {e}");
    }
    opts.ids()
        .par_iter()
        .map(|id| generate_sequence(id, opts))
        .collect()
}
