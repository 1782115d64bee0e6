//! The BVH reader: a strict parser of any hierarchy and channel order, and the
//! file's own forward kinematics.
//!
//! BVH composes channels in the order listed, column vectors: a joint's local
//! rotation is the product of its rotation channels in file order, its world
//! transform `W = W_parent · T(offset) · R`; position channels (on any joint)
//! replace the joint's offset on their axes (Blender's reading).
//!
//! Everything from the file is checked before use: counts are bounded before any
//! allocation ([`MAX_FRAMES`], [`MAX_JOINTS`], [`MAX_DEPTH`]), the frame time lies
//! in [`FRAME_TIME_RANGE`], and every number is finite and within [`MAX_ABS_VALUE`].
//! Errors name the file, the line, the column and the offending token.

use crate::bvh::{axis_rotation, Channel};
use glam::{DMat3, DVec3};
use motion::fk::Pose;
use motion::skeleton::{children, JOINT_NAMES, NUM_JOINTS};
use std::path::{Path, PathBuf};

/// Most frames a file may declare (a day at 120 fps is about 10 million).
pub const MAX_FRAMES: usize = 20_000_000;
/// Most joints in a hierarchy (End Sites, at most one per joint, come on top).
pub const MAX_JOINTS: usize = 10_000;
/// Longest joint name, in characters.
pub const MAX_NAME_CHARS: usize = 1024;
/// Deepest nesting of joints.
pub const MAX_DEPTH: usize = 256;
/// Allowed Frame Time, seconds (100 kHz … one frame a minute).
pub const FRAME_TIME_RANGE: (f64, f64) = (1e-5, 60.0);
/// Largest magnitude of an offset or channel value: anything larger is no body
/// (a billion millimetres is 1000 km) and would only overflow later arithmetic.
pub const MAX_ABS_VALUE: f64 = 1e9;

/// A problem with a BVH file, located by line, column and token.
#[derive(Debug, thiserror::Error)]
pub enum BvhError {
    // The I/O error is part of the message, not a source: a chain of errors
    // prints it once.
    #[error("{}: cannot read: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{}:{line}:{column}: {message}, found {token:?}", path.display())]
    Syntax {
        path: PathBuf,
        line: usize,
        /// 1-based character column of the token (0 when the line has none).
        column: usize,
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

/// A token: 1-based line, 1-based character column, text.
type Tok<'a> = (usize, usize, &'a str);

/// The whitespace-separated tokens of one line with their columns, in one pass
/// over the line (a column is counted from the previous token, never from the
/// line's start, so a long line costs linear time).
struct LineTokens<'a> {
    line_no: usize,
    rest: std::str::CharIndices<'a>,
    text: &'a str,
    /// Characters consumed so far.
    col: usize,
}

impl<'a> LineTokens<'a> {
    fn new(line_no: usize, text: &'a str) -> Self {
        LineTokens {
            line_no,
            rest: text.char_indices(),
            text,
            col: 0,
        }
    }
}

impl<'a> Iterator for LineTokens<'a> {
    type Item = Tok<'a>;
    fn next(&mut self) -> Option<Tok<'a>> {
        let (start, start_col) = loop {
            let (i, c) = self.rest.next()?;
            self.col += 1;
            if !c.is_whitespace() {
                break (i, self.col);
            }
        };
        let mut end = self.text.len();
        for (i, c) in self.rest.by_ref() {
            self.col += 1;
            if c.is_whitespace() {
                end = i;
                break;
            }
        }
        Some((self.line_no, start_col, &self.text[start..end]))
    }
}

/// The lines of `text`, ended by `\n`, `\r\n` or a lone `\r` (old Mac files).
fn split_lines(text: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let bytes = text.as_bytes();
    let (mut start, mut i) = (0, 0);
    while i < bytes.len() {
        match bytes[i] {
            b'\n' => {
                out.push(&text[start..i]);
                start = i + 1;
            }
            b'\r' => {
                out.push(&text[start..i]);
                if bytes.get(i + 1) == Some(&b'\n') {
                    i += 1;
                }
                start = i + 1;
            }
            _ => {}
        }
        i += 1;
    }
    if start < bytes.len() {
        out.push(&text[start..]);
    }
    out
}

/// The header's tokens, read lazily line by line (a token list of a huge header
/// line would cost many times the line's size).
struct Tokens<'a> {
    path: &'a Path,
    lines: &'a [&'a str],
    /// Index of the line `cur` reads.
    line: usize,
    /// The header's lines end before this index.
    end: usize,
    cur: LineTokens<'a>,
    peeked: Option<Tok<'a>>,
    last_line: usize,
}

impl<'a> Tokens<'a> {
    fn new(path: &'a Path, lines: &'a [&'a str], end: usize) -> Self {
        Tokens {
            path,
            lines,
            line: 0,
            end,
            cur: LineTokens::new(1, lines.first().copied().unwrap_or("")),
            peeked: None,
            last_line: lines.len().max(1),
        }
    }
    fn advance(&mut self) -> Option<Tok<'a>> {
        if let Some(t) = self.peeked.take() {
            return Some(t);
        }
        loop {
            if self.line >= self.end {
                return None;
            }
            if let Some(t) = self.cur.next() {
                return Some(t);
            }
            self.line += 1;
            if self.line >= self.end {
                return None;
            }
            self.cur = LineTokens::new(self.line + 1, self.lines[self.line]);
        }
    }
    fn next(&mut self, expected: &str) -> Result<Tok<'a>, BvhError> {
        self.advance().ok_or_else(|| BvhError::Truncated {
            path: self.path.into(),
            line: self.last_line,
            expected: expected.into(),
        })
    }
    fn peek(&mut self) -> Option<Tok<'a>> {
        if self.peeked.is_none() {
            self.peeked = self.advance();
        }
        self.peeked
    }
    /// Drop the token [`Tokens::peek`] returned.
    fn bump(&mut self) {
        self.peeked = None;
    }
    fn expect(&mut self, word: &str) -> Result<usize, BvhError> {
        let tok = self.next(&format!("{word:?}"))?;
        if tok.2 != word {
            return Err(self.syntax(tok, format!("expected {word:?}")));
        }
        Ok(tok.0)
    }
    fn number(&mut self, what: &str) -> Result<f64, BvhError> {
        let tok = self.next(what)?;
        checked_number(tok.2).map_err(|why| self.syntax(tok, format!("{what}: {why}")))
    }
    fn syntax(&self, tok: Tok, message: String) -> BvhError {
        BvhError::Syntax {
            path: self.path.into(),
            line: tok.0,
            column: tok.1,
            token: tok.2.into(),
            message,
        }
    }
}

/// A number from the file: finite and within [`MAX_ABS_VALUE`].
fn checked_number(t: &str) -> Result<f64, String> {
    let v: f64 = t.parse().map_err(|_| "malformed number".to_string())?;
    if !v.is_finite() {
        return Err("value is not finite".into());
    }
    if v.abs() > MAX_ABS_VALUE {
        return Err(format!("value out of range (|v| ≤ {MAX_ABS_VALUE:e})"));
    }
    Ok(v)
}

impl Bvh {
    /// Read and parse a BVH file.
    pub fn read(path: &Path) -> Result<Bvh, BvhError> {
        let bytes = motion::format::read_input(path).map_err(|error| BvhError::Io {
            path: path.into(),
            error,
        })?;
        let text = String::from_utf8(bytes).map_err(|e| {
            let valid = &e.as_bytes()[..e.utf8_error().valid_up_to()];
            let line = valid.iter().filter(|&&b| b == b'\n').count() + 1;
            let line_start = valid.iter().rposition(|&b| b == b'\n').map_or(0, |p| p + 1);
            let column = String::from_utf8_lossy(&valid[line_start..])
                .chars()
                .count()
                + 1;
            BvhError::Syntax {
                path: path.into(),
                line,
                column,
                token: String::new(),
                message: "not valid UTF-8".into(),
            }
        })?;
        Bvh::parse(&text, path)
    }

    /// Parse BVH text; `path` only names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Bvh, BvhError> {
        // A byte-order mark (some Windows exporters write one) is not text.
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let lines = split_lines(text);
        // The hierarchy and the motion header are token streams; frames are lines.
        // The header ends with the line holding "Frame Time: <t>".
        let frames_start = lines
            .iter()
            .position(|l| {
                let mut w = l.split_whitespace();
                w.next() == Some("Frame") && w.next() == Some("Time:")
            })
            .map_or(lines.len(), |i| i + 1);
        let mut tk = Tokens::new(path, &lines, frames_start);
        tk.expect("HIERARCHY")?;
        let mut joints = Vec::new();
        let root = tk.next("\"ROOT\"")?;
        if root.2 != "ROOT" {
            return Err(tk.syntax(root, "expected \"ROOT\"".into()));
        }
        let mut counts = Counts::default();
        parse_joint(&mut tk, &mut joints, None, root.0, false, &mut counts, 0)?;
        let n_channels = counts.channels;
        let tok = tk.next("\"MOTION\"")?;
        if tok.2 != "MOTION" {
            let msg = if tok.2 == "ROOT" {
                "a second ROOT: files with several roots are not supported (one skeleton per file); expected \"MOTION\""
            } else {
                "expected \"MOTION\""
            };
            return Err(tk.syntax(tok, msg.into()));
        }
        let frames_line = tk.expect("Frames:")?;
        let tok = tk.next("the frame count")?;
        let declared: usize = tok.2.parse().map_err(|_| {
            tk.syntax(
                tok,
                "Frames: malformed count (expected a whole number)".into(),
            )
        })?;
        if declared > MAX_FRAMES {
            return Err(tk.syntax(
                tok,
                format!("Frames: {declared} is more than the {MAX_FRAMES} frames a file may have"),
            ));
        }
        tk.expect("Frame")?;
        tk.expect("Time:")?;
        let tok = tk.next("the frame time")?;
        let (lo, hi) = FRAME_TIME_RANGE;
        let frame_time = tok
            .2
            .parse::<f64>()
            .ok()
            .filter(|v| (lo..=hi).contains(v))
            .ok_or_else(|| {
                tk.syntax(
                    tok,
                    format!("Frame Time: expected seconds per frame between {lo} and {hi}"),
                )
            })?;
        if let Some(t) = tk.peek() {
            return Err(tk.syntax(t, "unexpected token after Frame Time".into()));
        }
        // Frame lines: only trailing blank lines may be empty.
        let mut last = frames_start;
        for (i, l) in lines.iter().enumerate().skip(frames_start) {
            if !l.trim().is_empty() {
                last = i + 1;
            }
        }
        // Never trust the declared count for the allocation: at most the lines there are.
        let mut frames = Vec::with_capacity(declared.min(last.saturating_sub(frames_start)));
        for (i, l) in lines.iter().enumerate().take(last).skip(frames_start) {
            let line = i + 1;
            // Counted before anything is kept: a line is never held as tokens.
            let found = l.split_whitespace().count();
            if found != n_channels {
                return Err(BvhError::ChannelCount {
                    path: path.into(),
                    line,
                    frame: frames.len(),
                    expected: n_channels,
                    found,
                });
            }
            let mut row = Vec::with_capacity(n_channels);
            for (k, tok) in LineTokens::new(line, l).enumerate() {
                let x = checked_number(tok.2).map_err(|why| {
                    tk.syntax(
                        tok,
                        format!(
                            "frame {}: value {} ({}): {why}",
                            frames.len(),
                            k + 1,
                            channel_label(&joints, k)
                        ),
                    )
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

    /// The root joint (always joint 0).
    pub fn root(&self) -> &BvhJoint {
        &self.joints[0]
    }

    /// Set the root's channels (position and rotation) to zero in every frame:
    /// each pose in its own root frame, as the benchmark protocol has it.
    pub fn zero_root(&mut self) {
        let (a, n) = (self.root().first_channel, self.root().channels.len());
        for f in &mut self.frames {
            f[a..a + n].fill(0.0);
        }
    }

    /// Positions of every joint and End Site from the offsets alone (the rest pose).
    pub fn rest_positions(&self) -> Vec<DVec3> {
        let mut out: Vec<DVec3> = Vec::with_capacity(self.joints.len());
        for j in &self.joints {
            let p = j.parent.map_or(DVec3::ZERO, |p| out[p]);
            out.push(p + j.offset);
        }
        out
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
            let parent = motion::skeleton::PARENTS[j].map(|p| map[p]);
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
                let want = motion::skeleton::PARENTS[j]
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

    #[cfg(test)]
    /// Convert back to skeletal animation on the H3.6M skeleton (local rotations of
    /// the joints with channels; the file's offsets are not kept).
    pub(crate) fn to_skeletal(&self) -> Result<crate::skeletal::SkeletalMotion, BvhError> {
        use crate::skeletal::{SkeletalFrame, SkeletalMotion};
        use glam::DQuat;
        let map = self.h36m_joints()?;
        let frames = (0..self.frames.len())
            .map(|f| {
                let vals = &self.frames[f];
                let mut out = SkeletalFrame::REST;
                for (j, &m) in map.iter().enumerate() {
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

/// What the hierarchy holds so far.
#[derive(Default)]
struct Counts {
    /// Channel values per frame.
    channels: usize,
    /// Joints, End Sites not counted.
    named: usize,
}

fn parse_joint(
    tk: &mut Tokens,
    joints: &mut Vec<BvhJoint>,
    parent: Option<usize>,
    line: usize,
    end_site: bool,
    counts: &mut Counts,
    depth: usize,
) -> Result<(), BvhError> {
    // The name is the rest of the keyword's line.
    let mut name_parts = Vec::new();
    let mut first_tok = None;
    let mut name_chars = 0;
    while let Some(t) = tk.peek() {
        if t.0 != line {
            break;
        }
        first_tok.get_or_insert(t);
        name_chars += t.2.chars().count() + 1;
        if name_chars > MAX_NAME_CHARS + 1 {
            let first = first_tok.unwrap_or(t);
            return Err(tk.syntax(
                (first.0, first.1, ""),
                format!("a joint name longer than {MAX_NAME_CHARS} characters"),
            ));
        }
        name_parts.push(t.2);
        tk.bump();
    }
    let name = if end_site {
        if name_parts.first() != Some(&"Site") {
            let t = first_tok.unwrap_or((line, 0, ""));
            return Err(tk.syntax(t, "expected \"Site\" after \"End\"".into()));
        }
        let Some(p) = parent else {
            return Err(tk.syntax((line, 0, "End"), "an End Site needs a parent".into()));
        };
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
            return Err(tk.syntax((line, 0, ""), "expected a joint name".into()));
        }
        name_parts.join(" ")
    };
    if !end_site && counts.named >= MAX_JOINTS || joints.len() >= 2 * MAX_JOINTS {
        return Err(tk.syntax(
            first_tok.unwrap_or((line, 0, "")),
            format!("more than {MAX_JOINTS} joints"),
        ));
    }
    if depth > MAX_DEPTH {
        return Err(tk.syntax(
            first_tok.unwrap_or((line, 0, "")),
            format!("joints nested more than {MAX_DEPTH} deep"),
        ));
    }
    tk.expect("{")?;
    tk.expect("OFFSET")?;
    let offset = DVec3::new(
        tk.number("OFFSET x")?,
        tk.number("OFFSET y")?,
        tk.number("OFFSET z")?,
    );
    let mut channels = Vec::new();
    if !end_site {
        tk.expect("CHANNELS")?;
        let tok = tk.next("the channel count")?;
        let n: usize = tok.2.parse().map_err(|_| {
            tk.syntax(
                tok,
                "CHANNELS: malformed count (expected a whole number)".into(),
            )
        })?;
        if n > 6 {
            return Err(tk.syntax(tok, "CHANNELS: at most 6 channels per joint".into()));
        }
        for _ in 0..n {
            let t = tk.next("a channel name")?;
            let c = Channel::parse(t.2).ok_or_else(|| {
                tk.syntax(
                    t,
                    format!("channel of joint {name:?}: expected one of Xposition Yposition Zposition Xrotation Yrotation Zrotation (CHANNELS {n})"),
                )
            })?;
            if channels.contains(&c) {
                return Err(tk.syntax(t, format!("channel listed twice in joint {name:?}")));
            }
            channels.push(c);
        }
    }
    let me = joints.len();
    joints.push(BvhJoint {
        name,
        parent,
        offset,
        first_channel: counts.channels,
        channels,
        end_site,
        line,
    });
    counts.channels += joints[me].channels.len();
    counts.named += usize::from(!end_site);
    loop {
        let t = tk.next("\"}\"")?;
        match t.2 {
            "}" => return Ok(()),
            "JOINT" if !end_site => {
                parse_joint(tk, joints, Some(me), t.0, false, counts, depth + 1)?
            }
            "End" if !end_site => parse_joint(tk, joints, Some(me), t.0, true, counts, depth + 1)?,
            _ => {
                let msg = if end_site {
                    "expected \"}\" closing the End Site"
                } else {
                    "expected \"JOINT\", \"End Site\" or \"}\""
                };
                return Err(tk.syntax(t, msg.into()));
            }
        }
    }
}
