//! BVH (Biovision hierarchy) of the H3.6M skeleton: writer, strict parser and the
//! file's own forward kinematics.
//!
//! What we write: the 32-joint hierarchy with the skeleton's names and offsets (mm,
//! Y up, the data's own axes); the leaf joints (`…Site`) become End Sites of their
//! parents. The root has 6 channels `Xposition Yposition Zposition Zrotation
//! Xrotation Yrotation`, every other joint 3 rotation channels `Zrotation Xrotation
//! Yrotation` (degrees). BVH composes channels in the order listed, column vectors:
//! a joint's local rotation is `Rz(z) · Rx(x) · Ry(y)`, its world transform
//! `W = W_parent · T(offset) · R`, the position channels replacing the root's offset
//! (Blender's reading; our root offset is zero, so both readings agree). Frame Time is
//! the data's rate (0.04 s at 25 Hz).
//!
//! The parser reads any channel order and any hierarchy; [`Bvh::h36m_joints`] then
//! checks that the hierarchy is the H3.6M one. Errors name the file, the line and the
//! offending token.

use crate::skeletal::{SkeletalFrame, SkeletalMotion};
use glam::{DMat3, DQuat, DVec3};
use retime::fk::Pose;
use retime::skeleton::{children, JOINT_NAMES, NUM_JOINTS, OFFSETS_MM};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The rotation order we write (channel order; the matrix is `Rz · Rx · Ry`).
pub const ROTATION_ORDER: [Channel; 3] =
    [Channel::Zrotation, Channel::Xrotation, Channel::Yrotation];

/// One BVH channel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    Xposition,
    Yposition,
    Zposition,
    Xrotation,
    Yrotation,
    Zrotation,
}

impl Channel {
    fn parse(s: &str) -> Option<Channel> {
        Some(match s {
            "Xposition" => Channel::Xposition,
            "Yposition" => Channel::Yposition,
            "Zposition" => Channel::Zposition,
            "Xrotation" => Channel::Xrotation,
            "Yrotation" => Channel::Yrotation,
            "Zrotation" => Channel::Zrotation,
            _ => return None,
        })
    }
    pub fn name(self) -> &'static str {
        match self {
            Channel::Xposition => "Xposition",
            Channel::Yposition => "Yposition",
            Channel::Zposition => "Zposition",
            Channel::Xrotation => "Xrotation",
            Channel::Yrotation => "Yrotation",
            Channel::Zrotation => "Zrotation",
        }
    }
}

/// A problem with a BVH file, located by line and token.
#[derive(Debug, thiserror::Error)]
pub enum BvhError {
    #[error("{}: cannot read: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}:{line}: {message}, found {token:?}", path.display())]
    Syntax {
        path: PathBuf,
        line: usize,
        token: String,
        message: String,
    },
    #[error("{}:{line}: file ends early: expected {expected}", path.display())]
    Truncated {
        path: PathBuf,
        line: usize,
        expected: String,
    },
    #[error("{}:{line}: frame {frame}: expected {expected} channel values, found {found}", path.display())]
    ChannelCount {
        path: PathBuf,
        line: usize,
        frame: usize,
        expected: usize,
        found: usize,
    },
    #[error("{}:{line}: header says Frames: {declared}, but {found} frame lines follow", path.display())]
    FrameCount {
        path: PathBuf,
        line: usize,
        declared: usize,
        found: usize,
    },
    #[error("{}:{line}: hierarchy does not match the H3.6M skeleton: {message}", path.display())]
    Hierarchy {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// A joint (or End Site) of a parsed BVH, in file order.
#[derive(Clone, Debug, PartialEq)]
pub struct BvhJoint {
    /// The joint's name; End Sites are named `"<parent> End Site"`.
    pub name: String,
    pub parent: Option<usize>,
    pub offset: DVec3,
    pub channels: Vec<Channel>,
    pub end_site: bool,
    /// Index of the joint's first channel in a frame line.
    pub first_channel: usize,
    /// 1-based line of the `ROOT` / `JOINT` / `End Site` keyword.
    pub line: usize,
}

/// A parsed BVH file.
#[derive(Clone, Debug, PartialEq)]
pub struct Bvh {
    /// Where it was read from (names the file in errors).
    pub path: PathBuf,
    pub joints: Vec<BvhJoint>,
    pub frame_time: f64,
    /// Channel values, one vector per frame.
    pub frames: Vec<Vec<f64>>,
}

// ---------------------------------------------------------------------------
// Writing

/// The matrix of Euler angles (radians) applied in channel order, column vectors.
pub fn euler_matrix(order: &[Channel; 3], angles: [f64; 3]) -> DMat3 {
    let mut m = DMat3::IDENTITY;
    for (c, a) in order.iter().zip(angles) {
        m *= axis_rotation(*c, a);
    }
    m
}

fn axis_rotation(c: Channel, a: f64) -> DMat3 {
    match c {
        Channel::Xrotation => DMat3::from_rotation_x(a),
        Channel::Yrotation => DMat3::from_rotation_y(a),
        Channel::Zrotation => DMat3::from_rotation_z(a),
        _ => DMat3::IDENTITY,
    }
}

/// `m = Rz(z) · Rx(x) · Ry(y)`: the angles `[z, x, y]` (radians), with `x` in
/// `[−π/2, π/2]`. At gimbal lock (`x = ±π/2`) `y` is set to 0.
pub fn zxy_from_matrix(m: DMat3) -> [f64; 3] {
    // Entries as m[row][col]; glam stores columns.
    let e = |r: usize, c: usize| m.col(c)[r];
    // Rz·Rx·Ry = [[cz·cy − sz·sx·sy, −sz·cx, cz·sy + sz·sx·cy],
    //             [sz·cy + cz·sx·sy,  cz·cx, sz·sy − cz·sx·cy],
    //             [−cx·sy,            sx,    cx·cy]]
    let cx = (e(0, 1) * e(0, 1) + e(1, 1) * e(1, 1)).sqrt();
    let x = e(2, 1).atan2(cx);
    if cx > 1e-12 {
        let z = (-e(0, 1)).atan2(e(1, 1));
        let y = (-e(2, 0)).atan2(e(2, 2));
        [z, x, y]
    } else {
        // cx = 0: only z ± y is defined; with y = 0, m[0][0] = cz and m[1][0] = sz.
        [e(1, 0).atan2(e(0, 0)), x, 0.0]
    }
}

fn wrap_near(a: f64, reference: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    a + ((reference - a) / tau).round() * tau
}

/// Euler angles `[z, x, y]` of `m` closest to `prev` (the equivalent solution
/// `(z + π, π − x, y + π)` and whole turns are considered), so that curves are
/// continuous from frame to frame.
pub fn zxy_near(m: DMat3, prev: [f64; 3]) -> [f64; 3] {
    let pi = std::f64::consts::PI;
    let a = zxy_from_matrix(m);
    let b = [a[0] + pi, pi - a[1], a[2] + pi];
    let fit = |s: [f64; 3]| {
        let w = [
            wrap_near(s[0], prev[0]),
            wrap_near(s[1], prev[1]),
            wrap_near(s[2], prev[2]),
        ];
        let d = (0..3).map(|k| (w[k] - prev[k]).powi(2)).sum::<f64>();
        (w, d)
    };
    let (wa, da) = fit(a);
    let (wb, db) = fit(b);
    if db < da {
        wb
    } else {
        wa
    }
}

/// The joints we write with channels (every joint with a child), in file order.
pub fn channel_joints() -> Vec<usize> {
    (0..NUM_JOINTS)
        .filter(|&j| !children(j).is_empty())
        .collect()
}

/// Number of channel values per frame in the files we write (6 + 3 per other joint).
pub fn h36m_channel_count() -> usize {
    3 + 3 * channel_joints().len()
}

/// The length unit of a written BVH. Files are in mm by default (the data's unit,
/// and what CI's `neft check-bvh` compares); importers that assume metres or
/// centimetres (Blender at its default scale) want `m` or `cm`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Units {
    #[default]
    Mm,
    Cm,
    M,
}

impl Units {
    /// File units per millimetre.
    pub fn per_mm(self) -> f64 {
        match self {
            Units::Mm => 1.0,
            Units::Cm => 0.1,
            Units::M => 0.001,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Units::Mm => "mm",
            Units::Cm => "cm",
            Units::M => "m",
        }
    }
}

impl std::str::FromStr for Units {
    type Err = String;
    fn from_str(s: &str) -> Result<Units, String> {
        match s.to_ascii_lowercase().as_str() {
            "mm" => Ok(Units::Mm),
            "cm" => Ok(Units::Cm),
            "m" => Ok(Units::M),
            _ => Err(format!("unknown unit {s:?} (expected mm, cm or m)")),
        }
    }
}

impl std::fmt::Display for Units {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The rest pose a BVH's hierarchy describes (its pose with every rotation zero).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Rest {
    /// The H3.6M skeleton's own: arms straight up.
    #[default]
    H36m,
    /// A T-pose: arms straight out to the sides, what retargeting tools expect.
    /// The motion is the same in world space; only offsets and rotations change.
    TPose,
}

impl std::str::FromStr for Rest {
    type Err = String;
    fn from_str(s: &str) -> Result<Rest, String> {
        match s.to_ascii_lowercase().as_str() {
            "h36m" => Ok(Rest::H36m),
            "tpose" => Ok(Rest::TPose),
            _ => Err(format!("unknown rest pose {s:?} (expected h36m or tpose)")),
        }
    }
}

impl std::fmt::Display for Rest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Rest::H36m => "h36m",
            Rest::TPose => "tpose",
        })
    }
}

/// How a BVH is written.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WriteOptions {
    pub units: Units,
    pub rest: Rest,
}

/// Per joint, the rotation `B[j]` from the written rest frame to the skeleton's:
/// the written offset of a child `c` is `B[j]⁻¹ · offset[c]` and the written local
/// rotation `B[parent]⁻¹ · R · B[j]`, so every world position is unchanged.
fn rest_frames(rest: Rest) -> [DQuat; NUM_JOINTS] {
    let mut b = [DQuat::IDENTITY; NUM_JOINTS];
    if rest == Rest::TPose {
        // The arms hang from the shoulders along +Y (up) in the skeleton's rest;
        // rotated about the forward axis they point along +X (left) and −X (right).
        let arm = |name: &str| JOINT_NAMES.iter().position(|n| *n == name);
        for (root, angle) in [
            ("LeftShoulder", std::f64::consts::FRAC_PI_2),
            ("RightShoulder", -std::f64::consts::FRAC_PI_2),
        ] {
            let Some(r) = arm(root) else { continue };
            let q = DQuat::from_rotation_z(angle);
            let mut stack = vec![r];
            while let Some(j) = stack.pop() {
                b[j] = q;
                stack.extend(children(j));
            }
        }
    }
    b
}

fn parent_of(j: usize) -> Option<usize> {
    retime::skeleton::PARENTS[j]
}

/// The BVH text of `motion` (see the module documentation for the conventions).
pub fn to_bvh_string(motion: &SkeletalMotion) -> String {
    to_bvh_string_with(motion, &WriteOptions::default())
}

/// The BVH text of `motion` with `opts`: lengths (offsets and the root's
/// positions) in `opts.units`; the rotations do not depend on the unit.
pub fn to_bvh_string_with(motion: &SkeletalMotion, opts: &WriteOptions) -> String {
    let scale = opts.units.per_mm();
    // Six decimals of a metre are a micrometre: keep the file's precision in mm.
    let digits = match opts.units {
        Units::Mm => 6,
        Units::Cm => 7,
        Units::M => 9,
    };
    let b = rest_frames(opts.rest);
    let mut s = String::with_capacity(2000 + motion.len() * 80 * 12);
    s.push_str("HIERARCHY\n");
    write_joint(&mut s, 0, 0, scale, digits, &b);
    s.push_str("MOTION\n");
    let _ = writeln!(s, "Frames: {}", motion.len());
    let _ = writeln!(s, "Frame Time: {:.6}", motion.frame_time);
    let joints = channel_joints();
    let mut prev = vec![[0.0f64; 3]; NUM_JOINTS];
    for f in &motion.frames {
        let t = f.root_translation * scale;
        let _ = write!(s, "{:.digits$} {:.digits$} {:.digits$}", t.x, t.y, t.z);
        for &j in &joints {
            let bp = parent_of(j).map_or(DQuat::IDENTITY, |p| b[p]);
            let r = bp.inverse() * f.rotations[j] * b[j];
            let e = zxy_near(DMat3::from_quat(r), prev[j]);
            prev[j] = e;
            for a in e {
                let _ = write!(s, " {:.6}", a.to_degrees());
            }
        }
        s.push('\n');
    }
    s
}

/// Offset of joint `j` as written: in its parent's written rest frame, in file units.
fn written_offset(j: usize, scale: f64, b: &[DQuat; NUM_JOINTS]) -> DVec3 {
    let bp = parent_of(j).map_or(DQuat::IDENTITY, |p| b[p]);
    bp.inverse() * DVec3::from_array(OFFSETS_MM[j]) * scale
}

fn write_joint(
    s: &mut String,
    j: usize,
    depth: usize,
    scale: f64,
    digits: usize,
    b: &[DQuat; NUM_JOINTS],
) {
    let ind = "  ".repeat(depth);
    // Tiny rounding residue of the rest rotation would print as -0.000000.
    let o = written_offset(j, scale, b)
        .to_array()
        .map(|x| if x.abs() < 1e-9 { 0.0 } else { x });
    if j == 0 {
        let _ = writeln!(s, "ROOT {}", JOINT_NAMES[j]);
    } else {
        let _ = writeln!(s, "{ind}JOINT {}", JOINT_NAMES[j]);
    }
    let _ = writeln!(s, "{ind}{{");
    let _ = writeln!(
        s,
        "{ind}  OFFSET {:.digits$} {:.digits$} {:.digits$}",
        o[0], o[1], o[2]
    );
    let rot = ROTATION_ORDER.map(Channel::name).join(" ");
    if j == 0 {
        let _ = writeln!(s, "{ind}  CHANNELS 6 Xposition Yposition Zposition {rot}");
    } else {
        let _ = writeln!(s, "{ind}  CHANNELS 3 {rot}");
    }
    for c in children(j) {
        if children(c).is_empty() {
            let o =
                written_offset(c, scale, b)
                    .to_array()
                    .map(|x| if x.abs() < 1e-9 { 0.0 } else { x });
            let _ = writeln!(s, "{ind}  End Site");
            let _ = writeln!(s, "{ind}  {{");
            let _ = writeln!(
                s,
                "{ind}    OFFSET {:.digits$} {:.digits$} {:.digits$}",
                o[0], o[1], o[2]
            );
            let _ = writeln!(s, "{ind}  }}");
        } else {
            write_joint(s, c, depth + 1, scale, digits, b);
        }
    }
    let _ = writeln!(s, "{ind}}}");
}

/// Write `motion` to `path` with `opts`, atomically.
pub fn write_bvh_with(
    path: &Path,
    motion: &SkeletalMotion,
    opts: &WriteOptions,
) -> std::io::Result<()> {
    retime::atomic::write_file(path, to_bvh_string_with(motion, opts).as_bytes())
}

/// Write `motion` to `path` atomically (temporary file + rename).
pub fn write_bvh(path: &Path, motion: &SkeletalMotion) -> std::io::Result<()> {
    retime::atomic::write_file(path, to_bvh_string(motion).as_bytes())
}

// ---------------------------------------------------------------------------
// Parsing

struct Tokens<'a> {
    path: &'a Path,
    /// (line, token) for the hierarchy and the motion header.
    toks: Vec<(usize, &'a str)>,
    pos: usize,
    last_line: usize,
}

impl<'a> Tokens<'a> {
    fn next(&mut self, expected: &str) -> Result<(usize, &'a str), BvhError> {
        match self.toks.get(self.pos) {
            Some(&t) => {
                self.pos += 1;
                Ok(t)
            }
            None => Err(BvhError::Truncated {
                path: self.path.into(),
                line: self.last_line,
                expected: expected.into(),
            }),
        }
    }
    fn peek(&self) -> Option<(usize, &'a str)> {
        self.toks.get(self.pos).copied()
    }
    fn expect(&mut self, word: &str) -> Result<usize, BvhError> {
        let (line, t) = self.next(&format!("{word:?}"))?;
        if t != word {
            return Err(self.syntax(line, t, format!("expected {word:?}")));
        }
        Ok(line)
    }
    fn number(&mut self, what: &str) -> Result<f64, BvhError> {
        let (line, t) = self.next(what)?;
        parse_number(t).ok_or_else(|| self.syntax(line, t, format!("{what}: malformed number")))
    }
    fn syntax(&self, line: usize, token: &str, message: String) -> BvhError {
        BvhError::Syntax {
            path: self.path.into(),
            line,
            token: token.into(),
            message,
        }
    }
}

fn parse_number(t: &str) -> Option<f64> {
    t.parse::<f64>().ok().filter(|v| v.is_finite())
}

impl Bvh {
    /// Read and parse a BVH file.
    pub fn read(path: &Path) -> Result<Bvh, BvhError> {
        let bytes = std::fs::read(path).map_err(|source| BvhError::Io {
            path: path.into(),
            source,
        })?;
        let text = String::from_utf8(bytes).map_err(|e| {
            let line = e.as_bytes()[..e.utf8_error().valid_up_to()]
                .iter()
                .filter(|&&b| b == b'\n')
                .count()
                + 1;
            BvhError::Syntax {
                path: path.into(),
                line,
                token: String::new(),
                message: "not valid UTF-8".into(),
            }
        })?;
        Bvh::parse(&text, path)
    }

    /// Parse BVH text; `path` only names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Bvh, BvhError> {
        let lines: Vec<&str> = text.lines().collect();
        // The hierarchy and the motion header are token streams; frames are lines.
        let mut toks = Vec::new();
        let mut frames_start = lines.len();
        'outer: for (i, l) in lines.iter().enumerate() {
            for t in l.split_whitespace() {
                toks.push((i + 1, t));
            }
            // The header ends with the line holding "Frame Time: <t>".
            let w: Vec<&str> = l.split_whitespace().collect();
            if w.len() >= 2 && w[0] == "Frame" && w[1] == "Time:" {
                frames_start = i + 1;
                break 'outer;
            }
        }
        let mut tk = Tokens {
            path,
            last_line: lines.len().max(1),
            toks,
            pos: 0,
        };
        tk.expect("HIERARCHY")?;
        let mut joints = Vec::new();
        let (line, t) = tk.next("\"ROOT\"")?;
        if t != "ROOT" {
            return Err(tk.syntax(line, t, "expected \"ROOT\"".into()));
        }
        let mut n_channels = 0;
        parse_joint(&mut tk, &mut joints, None, line, false, &mut n_channels)?;
        let (line, t) = tk.next("\"MOTION\"")?;
        if t != "MOTION" {
            let msg = if t == "ROOT" {
                "a second ROOT is not supported; expected \"MOTION\""
            } else {
                "expected \"MOTION\""
            };
            return Err(tk.syntax(line, t, msg.into()));
        }
        let frames_line = tk.expect("Frames:")?;
        let (l, t) = tk.next("the frame count")?;
        let declared: usize = t.parse().map_err(|_| {
            tk.syntax(
                l,
                t,
                "Frames: malformed count (expected a whole number)".into(),
            )
        })?;
        tk.expect("Frame")?;
        tk.expect("Time:")?;
        let (l, t) = tk.next("the frame time")?;
        let frame_time = parse_number(t).filter(|v| *v > 0.0).ok_or_else(|| {
            tk.syntax(l, t, "Frame Time: malformed (expected seconds > 0)".into())
        })?;
        if let Some((l2, t2)) = tk.peek() {
            return Err(tk.syntax(l2, t2, "unexpected token after Frame Time".into()));
        }
        // Frame lines: only trailing blank lines may be empty.
        let mut last = frames_start;
        for (i, l) in lines.iter().enumerate().skip(frames_start) {
            if !l.trim().is_empty() {
                last = i + 1;
            }
        }
        let mut frames = Vec::with_capacity(declared);
        for (i, l) in lines.iter().enumerate().take(last).skip(frames_start) {
            let line = i + 1;
            let vals: Vec<&str> = l.split_whitespace().collect();
            if vals.len() != n_channels {
                return Err(BvhError::ChannelCount {
                    path: path.into(),
                    line,
                    frame: frames.len(),
                    expected: n_channels,
                    found: vals.len(),
                });
            }
            let mut row = Vec::with_capacity(n_channels);
            for (k, v) in vals.iter().enumerate() {
                let x = parse_number(v).ok_or_else(|| BvhError::Syntax {
                    path: path.into(),
                    line,
                    token: (*v).into(),
                    message: format!(
                        "frame {}: value {} ({}): malformed number",
                        frames.len(),
                        k + 1,
                        channel_label(&joints, k)
                    ),
                })?;
                row.push(x);
            }
            frames.push(row);
        }
        if frames.len() != declared {
            return Err(BvhError::FrameCount {
                path: path.into(),
                line: frames_line,
                declared,
                found: frames.len(),
            });
        }
        Ok(Bvh {
            path: path.into(),
            joints,
            frame_time,
            frames,
        })
    }

    /// Channel values per frame.
    pub fn num_channels(&self) -> usize {
        self.joints.iter().map(|j| j.channels.len()).sum()
    }

    /// Frames per second (1 / Frame Time).
    pub fn rate_hz(&self) -> f64 {
        1.0 / self.frame_time
    }

    /// World rotation and position (file units) of every joint and End Site at `frame`.
    pub fn world(&self, frame: usize) -> Vec<(DMat3, DVec3)> {
        let vals = &self.frames[frame];
        let mut out: Vec<(DMat3, DVec3)> = Vec::with_capacity(self.joints.len());
        for j in &self.joints {
            let mut t = j.offset;
            let mut has_pos = [false; 3];
            let mut r = DMat3::IDENTITY;
            for (k, c) in j.channels.iter().enumerate() {
                let v = vals[j.first_channel + k];
                match c {
                    Channel::Xposition | Channel::Yposition | Channel::Zposition => {
                        let a = match c {
                            Channel::Xposition => 0,
                            Channel::Yposition => 1,
                            _ => 2,
                        };
                        if !has_pos[a] {
                            t[a] = 0.0;
                            has_pos[a] = true;
                        }
                        t[a] += v;
                    }
                    _ => r *= axis_rotation(*c, v.to_radians()),
                }
            }
            let w = match j.parent {
                None => (r, t),
                Some(p) => {
                    let (pr, pp) = out[p];
                    (pr * r, pp + pr * t)
                }
            };
            out.push(w);
        }
        out
    }

    /// World positions of every joint and End Site at `frame` (file units).
    pub fn positions(&self, frame: usize) -> Vec<DVec3> {
        self.world(frame).into_iter().map(|(_, p)| p).collect()
    }

    /// For each H3.6M joint, the index of the file's joint (or End Site) that is
    /// it. Fails unless the file's hierarchy is the H3.6M one: the same joints with
    /// the same parents (leaves may be End Sites or named joints), nothing extra.
    pub fn h36m_joints(&self) -> Result<[usize; NUM_JOINTS], BvhError> {
        let err = |line: usize, message: String| BvhError::Hierarchy {
            path: self.path.clone(),
            line,
            message,
        };
        let mut map = [usize::MAX; NUM_JOINTS];
        let mut used = vec![false; self.joints.len()];
        for j in 0..NUM_JOINTS {
            let name = JOINT_NAMES[j];
            let parent = retime::skeleton::PARENTS[j].map(|p| map[p]);
            let found = self
                .joints
                .iter()
                .position(|b| !b.end_site && b.name == name)
                .or_else(|| {
                    // A leaf may be the (only) End Site of its parent.
                    if !children(j).is_empty() {
                        return None;
                    }
                    self.joints
                        .iter()
                        .enumerate()
                        .position(|(i, b)| b.end_site && b.parent == parent && !used[i])
                });
            let Some(i) = found else {
                let line = parent.map(|p| self.joints[p].line).unwrap_or(1);
                return Err(err(
                    line,
                    format!("joint {name:?} (H3.6M joint {j}) is missing"),
                ));
            };
            if self.joints[i].parent != parent {
                let has = self.joints[i]
                    .parent
                    .map(|p| self.joints[p].name.as_str())
                    .unwrap_or("none");
                let want = retime::skeleton::PARENTS[j]
                    .map(|p| JOINT_NAMES[p])
                    .unwrap_or("none");
                return Err(err(
                    self.joints[i].line,
                    format!("joint {name:?} has parent {has:?}, the H3.6M skeleton has {want:?}"),
                ));
            }
            used[i] = true;
            map[j] = i;
        }
        if let Some(i) = used.iter().position(|u| !u) {
            let b = &self.joints[i];
            return Err(err(
                b.line,
                format!("extra joint {:?} not in the H3.6M skeleton", b.name),
            ));
        }
        Ok(map)
    }

    /// The H3.6M joint positions (file units) of every frame, after the file's own
    /// forward kinematics. Fails when the hierarchy is not the H3.6M one.
    pub fn h36m_positions(&self) -> Result<Vec<Pose>, BvhError> {
        let map = self.h36m_joints()?;
        Ok((0..self.frames.len())
            .map(|f| {
                let w = self.positions(f);
                let mut pose = [DVec3::ZERO; NUM_JOINTS];
                for j in 0..NUM_JOINTS {
                    pose[j] = w[map[j]];
                }
                pose
            })
            .collect())
    }

    /// Convert back to skeletal animation on the H3.6M skeleton (local rotations of
    /// the joints with channels; the file's offsets are not kept).
    pub fn to_skeletal(&self) -> Result<SkeletalMotion, BvhError> {
        let map = self.h36m_joints()?;
        let frames = (0..self.frames.len())
            .map(|f| {
                let vals = &self.frames[f];
                let mut out = SkeletalFrame::REST;
                for (j, &m) in map.iter().enumerate().take(NUM_JOINTS) {
                    let b = &self.joints[m];
                    let mut r = DMat3::IDENTITY;
                    let mut t = DVec3::ZERO;
                    for (k, c) in b.channels.iter().enumerate() {
                        let v = vals[b.first_channel + k];
                        match c {
                            Channel::Xposition => t.x += v,
                            Channel::Yposition => t.y += v,
                            Channel::Zposition => t.z += v,
                            _ => r *= axis_rotation(*c, v.to_radians()),
                        }
                    }
                    out.rotations[j] = DQuat::from_mat3(&r).normalize();
                    if j == 0 {
                        out.root_translation = t;
                    }
                }
                out
            })
            .collect();
        Ok(SkeletalMotion {
            frame_time: self.frame_time,
            frames,
        })
    }
}

fn channel_label(joints: &[BvhJoint], k: usize) -> String {
    for j in joints {
        if k >= j.first_channel && k < j.first_channel + j.channels.len() {
            return format!("{} {}", j.name, j.channels[k - j.first_channel].name());
        }
    }
    "?".into()
}

fn parse_joint(
    tk: &mut Tokens,
    joints: &mut Vec<BvhJoint>,
    parent: Option<usize>,
    line: usize,
    end_site: bool,
    n_channels: &mut usize,
) -> Result<(), BvhError> {
    // The name is the rest of the keyword's line.
    let mut name_parts = Vec::new();
    while let Some((l, t)) = tk.peek() {
        if l != line {
            break;
        }
        name_parts.push(t);
        tk.pos += 1;
    }
    let name = if end_site {
        if name_parts.first() != Some(&"Site") {
            let t = name_parts.first().copied().unwrap_or("");
            return Err(tk.syntax(line, t, "expected \"Site\" after \"End\"".into()));
        }
        let p = parent.expect("an End Site has a parent");
        format!("{} End Site", joints[p].name)
    } else {
        if name_parts.is_empty() {
            if tk.peek().is_none() {
                return Err(BvhError::Truncated {
                    path: tk.path.into(),
                    line,
                    expected: "a joint name".into(),
                });
            }
            return Err(tk.syntax(line, "", "expected a joint name".into()));
        }
        name_parts.join(" ")
    };
    tk.expect("{")?;
    tk.expect("OFFSET")?;
    let offset = DVec3::new(
        tk.number("OFFSET x")?,
        tk.number("OFFSET y")?,
        tk.number("OFFSET z")?,
    );
    let mut channels = Vec::new();
    if !end_site {
        let l = tk.expect("CHANNELS")?;
        let (l2, t) = tk.next("the channel count")?;
        let n: usize = t.parse().map_err(|_| {
            tk.syntax(
                l2,
                t,
                "CHANNELS: malformed count (expected a whole number)".into(),
            )
        })?;
        if n > 6 {
            return Err(tk.syntax(l, t, "CHANNELS: at most 6 channels per joint".into()));
        }
        for _ in 0..n {
            let (l3, t) = tk.next("a channel name")?;
            let c = Channel::parse(t).ok_or_else(|| {
                tk.syntax(
                    l3,
                    t,
                    format!("channel of joint {name:?}: expected one of Xposition Yposition Zposition Xrotation Yrotation Zrotation (CHANNELS {n})"),
                )
            })?;
            if channels.contains(&c) {
                return Err(tk.syntax(l3, t, format!("channel listed twice in joint {name:?}")));
            }
            channels.push(c);
        }
    }
    let me = joints.len();
    joints.push(BvhJoint {
        name,
        parent,
        offset,
        first_channel: *n_channels,
        channels,
        end_site,
        line,
    });
    *n_channels += joints[me].channels.len();
    loop {
        let (l, t) = tk.next("\"}\"")?;
        match t {
            "}" => return Ok(()),
            "JOINT" if !end_site => parse_joint(tk, joints, Some(me), l, false, n_channels)?,
            "End" if !end_site => parse_joint(tk, joints, Some(me), l, true, n_channels)?,
            _ => {
                let msg = if end_site {
                    "expected \"}\" closing the End Site"
                } else {
                    "expected \"JOINT\", \"End Site\" or \"}\""
                };
                return Err(tk.syntax(l, t, msg.into()));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zxy_decomposition_round_trips() {
        let mut prev = [0.0; 3];
        for i in 0..400 {
            let a = [
                (i as f64 * 0.731).sin() * 3.1,
                (i as f64 * 0.377).sin() * 1.55,
                (i as f64 * 0.193).cos() * 3.1,
            ];
            let m = euler_matrix(&ROTATION_ORDER, a);
            let e = zxy_from_matrix(m);
            let back = euler_matrix(&ROTATION_ORDER, e);
            assert!(
                (back - m).to_cols_array().iter().all(|d| d.abs() < 1e-12),
                "{a:?}"
            );
            let n = zxy_near(m, prev);
            let back = euler_matrix(&ROTATION_ORDER, n);
            assert!((back - m).to_cols_array().iter().all(|d| d.abs() < 1e-12));
            prev = n;
        }
        // Gimbal lock.
        let m = euler_matrix(&ROTATION_ORDER, [0.4, std::f64::consts::FRAC_PI_2, -0.3]);
        let back = euler_matrix(&ROTATION_ORDER, zxy_from_matrix(m));
        assert!((back - m).to_cols_array().iter().all(|d| d.abs() < 1e-9));
    }

    #[test]
    fn continuity_prefers_the_nearby_solution() {
        let m = euler_matrix(&ROTATION_ORDER, [3.0, 0.2, -3.0]);
        let n = zxy_near(m, [3.1, 0.1, -3.1]);
        assert!((n[0] - 3.0).abs() < 1e-9 && (n[2] + 3.0).abs() < 1e-9);
        // Across ±π the angle keeps going instead of jumping by 2π.
        let m = euler_matrix(&ROTATION_ORDER, [-3.1, 0.0, 0.0]);
        let n = zxy_near(m, [3.1, 0.0, 0.0]);
        assert!((n[0] - (std::f64::consts::TAU - 3.1)).abs() < 1e-9);
    }

    #[test]
    fn bvh_rotation_matrix_is_column_vector_rz_rx_ry() {
        // Rotating x̂ by Rz(90°) alone must give ŷ (right-handed, column vectors).
        let m = euler_matrix(&ROTATION_ORDER, [std::f64::consts::FRAC_PI_2, 0.0, 0.0]);
        assert!((m * DVec3::X - DVec3::Y).length() < 1e-12);
        // The order: Rz·Rx·Ry applied to a vector is Ry first.
        let a = [0.3, -0.5, 0.8];
        let v = DVec3::new(0.2, 0.7, -0.4);
        let direct = DMat3::from_rotation_z(a[0])
            * (DMat3::from_rotation_x(a[1]) * (DMat3::from_rotation_y(a[2]) * v));
        assert!((euler_matrix(&ROTATION_ORDER, a) * v - direct).length() < 1e-12);
    }

    #[test]
    fn parsed_file_converts_back_to_the_same_animation() {
        let mut frames = Vec::new();
        for t in 0..6 {
            let mut f = [0.0; retime::skeleton::COLUMNS];
            for (c, v) in f.iter_mut().enumerate() {
                *v = ((c * 3 + t * 5) as f64 * 0.41).sin() * if c < 3 { 15.0 } else { 1.1 };
            }
            frames.push(f);
        }
        frames[0][..6].fill(0.0);
        let m = crate::skeletal::from_motion(&retime::Motion { frames }, 1, true);
        let b = Bvh::parse(&to_bvh_string(&m), Path::new("t.bvh")).unwrap();
        let back = b.to_skeletal().unwrap();
        let fk = b.h36m_positions().unwrap();
        for ((x, y), z) in back.positions().iter().zip(m.positions()).zip(fk) {
            for j in 0..NUM_JOINTS {
                assert!(
                    (x[j] - y[j]).length() < 1e-4 && (z[j] - y[j]).length() < 1e-4,
                    "joint {j}"
                );
            }
        }
    }
}
