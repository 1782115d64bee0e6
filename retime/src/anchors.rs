//! Right-foot anchors: the authors' annotation CSV, validation, repair of annotation
//! errors, and automatic detection from forward kinematics.
//!
//! An anchor is a right-foot placement (the frame the foot lands), in 50 Hz source
//! frames. The CSV's first entry, 0, marks the sequence start, not a placement; it is
//! kept in [`AnnotatedSequence::start`] and left out of the anchor list.

use crate::dataset::SequenceId;
use crate::error::DataError;
use crate::fk::{positions, FkOptions};
use crate::format::Motion;
use crate::manifest::Correction;
use crate::skeleton::{FRAME_RATE_HZ, RIGHT_FOOT};
use std::path::{Path, PathBuf};

/// One row of the authors' CSV.
#[derive(Clone, Debug, PartialEq)]
pub struct AnnotatedSequence {
    pub id: SequenceId,
    /// Target period in 50 Hz frames (may be fractional, e.g. 72.5).
    pub period: f64,
    /// The first entry (the sequence start, normally 0).
    pub start: usize,
    /// Right-foot placements as annotated (may hold annotation errors).
    pub anchors: Vec<usize>,
    /// 1-based line in the CSV.
    pub line: usize,
}

/// The whole CSV.
#[derive(Clone, Debug, PartialEq)]
pub struct AnchorTable {
    pub path: PathBuf,
    pub entries: Vec<AnnotatedSequence>,
}

impl AnchorTable {
    pub fn get(&self, id: &SequenceId) -> Option<&AnnotatedSequence> {
        self.entries.iter().find(|e| &e.id == id)
    }
}

/// Longest period accepted from an anchor CSV (50 Hz frames).
pub const MAX_PERIOD: f64 = 10_000.0;
/// Largest frame number accepted from an anchor CSV.
pub const MAX_FRAME: usize = 100_000_000;

/// Read the authors' CSV.
pub fn read_csv(path: &Path) -> Result<AnchorTable, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_csv(&text, path)
}

/// Parse the authors' CSV: a header line, then `name,Period,_,_,start,anchor,…` with
/// trailing empty fields allowed.
pub fn parse_csv(text: &str, path: &Path) -> Result<AnchorTable, DataError> {
    let mut lines = text.lines().enumerate();
    let header = loop {
        match lines.next() {
            Some((_, l)) if l.trim().is_empty() => continue,
            Some((i, l)) => break (i + 1, l),
            None => {
                return Err(DataError::invalid(
                    path,
                    "empty anchor CSV (expected a header line)",
                ))
            }
        }
    };
    let cols: Vec<&str> = header.1.split(',').map(str::trim).collect();
    if cols.len() < 5 || cols[0] != "Dataset" || cols[1] != "Period" {
        return Err(DataError::field(
            path,
            header.0,
            "header",
            "expected a header starting with `Dataset,Period,…,Start Frame`",
        ));
    }
    let mut entries: Vec<AnnotatedSequence> = Vec::new();
    for (i, line) in lines {
        let line_no = i + 1;
        if line.trim().trim_matches(',').is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let name = fields[0];
        let id = SequenceId::from_csv_name(name).ok_or_else(|| {
            DataError::field(
                path,
                line_no,
                "Dataset",
                format!("{name:?} is not a sequence name like walking1_s5.txt"),
            )
        })?;
        if let Some(prev) = entries.iter().find(|e| e.id == id) {
            return Err(DataError::field(
                path,
                line_no,
                "Dataset",
                format!("{name} appears twice (first on line {})", prev.line),
            ));
        }
        let period_text = fields.get(1).copied().unwrap_or("");
        let period: f64 = period_text.parse().map_err(|_| {
            DataError::field(
                path,
                line_no,
                "Period",
                format!("expected a number, found {period_text:?}"),
            )
        })?;
        if !(period.is_finite() && period > 0.0) {
            return Err(DataError::field(
                path,
                line_no,
                "Period",
                format!("period must be a positive number of frames, found {period_text}"),
            ));
        }
        if period > MAX_PERIOD {
            return Err(DataError::field(
                path,
                line_no,
                "Period",
                format!("period {period_text} is beyond {MAX_PERIOD} frames (200 s at 50 Hz)"),
            ));
        }
        let mut frames = Vec::new();
        let mut seen_empty = None;
        for (k, f) in fields.iter().enumerate().skip(4) {
            if f.is_empty() {
                seen_empty.get_or_insert(k);
                continue;
            }
            if let Some(e) = seen_empty {
                return Err(DataError::field(
                    path,
                    line_no,
                    format!("column {}", k + 1),
                    format!("anchor after an empty field (column {})", e + 1),
                ));
            }
            let v: usize = f.parse().map_err(|_| {
                DataError::field(
                    path,
                    line_no,
                    format!("column {}", k + 1),
                    format!("expected a frame number, found {f:?}"),
                )
            })?;
            if v > MAX_FRAME {
                return Err(DataError::field(
                    path,
                    line_no,
                    format!("column {}", k + 1),
                    format!("frame {v} is beyond {MAX_FRAME}"),
                ));
            }
            frames.push(v);
        }
        if frames.len() < 3 {
            return Err(DataError::field(
                path,
                line_no,
                "Start Frame",
                format!(
                    "expected the start frame and at least two anchors, found {} entries",
                    frames.len()
                ),
            ));
        }
        entries.push(AnnotatedSequence {
            id,
            period,
            start: frames[0],
            anchors: frames[1..].to_vec(),
            line: line_no,
        });
    }
    if entries.is_empty() {
        return Err(DataError::invalid(
            path,
            "anchor CSV has a header but no sequences",
        ));
    }
    Ok(AnchorTable {
        path: path.to_path_buf(),
        entries,
    })
}

/// Check an annotated row against its sequence's length: anchors must not decrease
/// and must lie inside the sequence. Repeated frames are reported by `strict`
/// validation; otherwise [`repair`] removes them and records it.
pub fn validate(
    entry: &AnnotatedSequence,
    frames: usize,
    csv: &Path,
    strict: bool,
) -> Result<(), DataError> {
    let all: Vec<usize> = std::iter::once(entry.start)
        .chain(entry.anchors.iter().copied())
        .collect();
    for (k, w) in all.windows(2).enumerate() {
        if w[1] < w[0] {
            return Err(DataError::field(
                csv,
                entry.line,
                format!("column {}", k + 6),
                format!(
                    "{}: anchors not sorted: {} comes after {}",
                    entry.id, w[1], w[0]
                ),
            ));
        }
        if strict && w[1] == w[0] {
            return Err(DataError::field(
                csv,
                entry.line,
                format!("column {}", k + 6),
                format!("{}: anchor {} is repeated", entry.id, w[1]),
            ));
        }
    }
    for (k, &a) in all.iter().enumerate() {
        if a >= frames {
            return Err(DataError::field(
                csv,
                entry.line,
                format!("column {}", k + 5),
                format!(
                    "{}: anchor {a} is out of range (the sequence has {frames} frames)",
                    entry.id
                ),
            ));
        }
    }
    Ok(())
}

/// Like the start entry 0, some rows end with the sequence's last frame or its
/// frame count (`walkingtogether1_s11.txt`: 1793 of 1793 frames): an end marker,
/// not a placement. Returns the row without it, and the correction made.
pub fn strip_end_marker(
    entry: &AnnotatedSequence,
    frames: usize,
) -> (AnnotatedSequence, Option<Correction>) {
    let mut e = entry.clone();
    match e.anchors.last() {
        Some(&last) if last + 1 == frames || last == frames => {
            e.anchors.pop();
            let c = Correction {
                kind: "end".into(),
                frames: vec![last],
                detail: format!("last entry {last} marks the end of the {frames}-frame sequence, not a placement; dropped"),
            };
            (e, Some(c))
        }
        _ => (e, None),
    }
}

/// Thresholds of [`repair`], as fractions of the median cycle length.
#[derive(Clone, Copy, Debug)]
pub struct RepairOptions {
    /// A cycle shorter than this has a spurious anchor.
    pub short: f64,
    /// A cycle longer than this has missed anchors.
    pub long: f64,
    /// Two neighbouring cycles deviating by more than this, in opposite directions,
    /// and summing to about two cycles, share a misplaced anchor.
    pub misplaced: f64,
}

impl Default for RepairOptions {
    fn default() -> Self {
        RepairOptions {
            short: 0.6,
            long: 1.6,
            misplaced: 0.25,
        }
    }
}

/// Anchors after repair, and what was changed.
#[derive(Clone, Debug, PartialEq)]
pub struct Repaired {
    pub anchors: Vec<usize>,
    pub corrections: Vec<Correction>,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    if n == 0 {
        return 0.0;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Median cycle length of an anchor list.
pub fn median_cycle(anchors: &[usize]) -> f64 {
    let mut c: Vec<f64> = anchors.windows(2).map(|w| (w[1] - w[0]) as f64).collect();
    median(&mut c)
}

/// Fix annotation errors: repeated anchors, spurious anchors (a cycle much shorter
/// than the median), missed anchors (a cycle near a multiple of the median, split
/// where the foot actually lands — the nearest detected placement in `landings` —
/// or evenly when none is near) and misplaced anchors (moved to the detected
/// placement). Every change is recorded.
pub fn repair(anchors: &[usize], landings: &[usize], opts: RepairOptions) -> Repaired {
    let mut a: Vec<usize> = Vec::with_capacity(anchors.len());
    let mut corrections = Vec::new();
    for &x in anchors {
        if a.last() == Some(&x) {
            corrections.push(Correction {
                kind: "duplicate".into(),
                frames: vec![x],
                detail: format!("anchor {x} listed twice; kept once"),
            });
        } else {
            a.push(x);
        }
    }
    if a.len() < 3 {
        return Repaired {
            anchors: a,
            corrections,
        };
    }
    let m = median_cycle(&a);
    // Spurious anchors: merge the shortest too-short cycle first, dropping whichever
    // end makes the merged cycle closest to the median.
    loop {
        let shortest = (0..a.len() - 1)
            .filter(|&i| ((a[i + 1] - a[i]) as f64) < opts.short * m)
            .min_by_key(|&i| a[i + 1] - a[i]);
        let Some(i) = shortest else { break };
        let cost = |drop: usize| -> f64 {
            // Dropping a[drop] merges its two neighbouring cycles.
            let lo = if drop == 0 { None } else { Some(a[drop - 1]) };
            let hi = a.get(drop + 1).copied();
            match (lo, hi) {
                (Some(l), Some(h)) => ((h - l) as f64 - m).abs(),
                _ => 0.5 * m, // an end anchor: dropping shortens the sequence
            }
        };
        let drop = if cost(i) <= cost(i + 1) { i } else { i + 1 };
        let (x, y) = (a[i], a[i + 1]);
        corrections.push(Correction {
            kind: "spurious".into(),
            frames: vec![a[drop]],
            detail: format!(
                "cycle {x}→{y} lasts {} frames (median {m}); dropped anchor {}",
                y - x,
                a[drop]
            ),
        });
        a.remove(drop);
        if a.len() < 3 {
            return Repaired {
                anchors: a,
                corrections,
            };
        }
    }
    // Misplaced anchors: neighbouring cycles too long and too short that together
    // make about two cycles.
    let near = |target: f64, radius: f64| -> Option<usize> {
        landings
            .iter()
            .copied()
            .filter(|&l| (l as f64 - target).abs() <= radius)
            .min_by(|&p, &q| {
                (p as f64 - target)
                    .abs()
                    .partial_cmp(&(q as f64 - target).abs())
                    .unwrap()
            })
    };
    for i in 1..a.len() - 1 {
        let l1 = (a[i] - a[i - 1]) as f64;
        let l2 = (a[i + 1] - a[i]) as f64;
        let opposite = (l1 - m) * (l2 - m) < 0.0;
        if opposite
            && (l1 - m).abs().max((l2 - m).abs()) > opts.misplaced * m
            && ((l1 + l2) - 2.0 * m).abs() < opts.misplaced * m
        {
            let mid = 0.5 * (a[i - 1] + a[i + 1]) as f64;
            let to = near(mid, 0.3 * m).unwrap_or(mid.round() as usize);
            // A landing within a few frames of the anchor means the anchor is right
            // and the cycles are really uneven (a stop, a turn): leave it.
            if to > a[i - 1] && to < a[i + 1] && to.abs_diff(a[i]) > 3 {
                corrections.push(Correction {
                    kind: "moved".into(),
                    frames: vec![a[i], to],
                    detail: format!(
                        "cycles {}→{}→{} last {l1} and {l2} frames (median {m}); moved anchor {} to {to}",
                        a[i - 1],
                        a[i],
                        a[i + 1],
                        a[i]
                    ),
                });
                a[i] = to;
            }
        }
    }
    // Missed anchors: split long cycles into round(L/m) cycles at detected landings.
    let mut out = vec![a[0]];
    for w in a.windows(2) {
        let (x, y) = (w[0], w[1]);
        let len = (y - x) as f64;
        if len > opts.long * m {
            let parts = (len / m).round().max(2.0) as usize;
            let mut inserted = Vec::new();
            let mut prev = x;
            for k in 1..parts {
                let expected = x as f64 + len * k as f64 / parts as f64;
                let at = near(expected, 0.35 * m)
                    .filter(|&l| l > prev && l < y)
                    .unwrap_or(expected.round() as usize);
                inserted.push(at);
                prev = at;
            }
            let how = if inserted.iter().all(|f| landings.contains(f)) {
                "at the detected right-foot landing(s)"
            } else {
                "(no landing detected nearby: evenly)"
            };
            corrections.push(Correction {
                kind: "missed".into(),
                frames: inserted.clone(),
                detail: format!(
                    "cycle {x}→{y} lasts {len} frames (median {m}): {parts} cycles; inserted {inserted:?} {how}"
                ),
            });
            out.extend(inserted);
        }
        out.push(y);
    }
    Repaired {
        anchors: out,
        corrections,
    }
}

/// Options of the right-foot placement detector.
///
/// The defaults were chosen on all 28 real sequences against the authors'
/// annotations (one setting for every subject; the annotations are not used by
/// the detector itself).
#[derive(Clone, Copy, Debug)]
pub struct DetectOptions {
    /// Smoothing window of the foot speed (frames, odd).
    pub smooth: usize,
    /// The foot is flat when its speed falls below this fraction of its swing peak.
    pub speed_fraction: f64,
    /// Where between foot-flat (0) and the foot's farthest forward reach in front
    /// of the pelvis (1, about heel strike) the placement lies. The annotated
    /// placements fall between the two events.
    pub reach_weight: f64,
    /// The farthest reach is looked for within this many frames after the swing
    /// peak.
    pub reach_window: usize,
    /// A cycle longer than this many median cycles has no swing: the walker
    /// stands. The rhythm is carried through the stop with placements every median
    /// cycle after the last one, as the annotators did (0 disables).
    pub stop_fill: f64,
    /// Shift applied to the detected placement (frames).
    pub shift: i64,
}

impl Default for DetectOptions {
    fn default() -> Self {
        DetectOptions {
            smooth: 3,
            speed_fraction: 0.2,
            reach_weight: 0.4,
            reach_window: 40,
            stop_fill: 1.5,
            shift: 0,
        }
    }
}

/// Signals the detector works on, per 50 Hz frame: right-foot speed in the ground
/// plane (mm/frame, global), right-foot height above the root (mm) and the
/// right foot's forward reach: its position relative to the root along the
/// walking direction (mm).
pub struct FootSignals {
    pub speed: Vec<f64>,
    pub height: Vec<f64>,
    pub reach: Vec<f64>,
}

fn moving_average(x: &[f64], w: usize) -> Vec<f64> {
    let h = (w / 2) as isize;
    let n = x.len() as isize;
    (0..n)
        .map(|i| {
            let lo = (i - h).max(0);
            let hi = (i + h).min(n - 1);
            x[lo as usize..=hi as usize].iter().sum::<f64>() / (hi - lo + 1) as f64
        })
        .collect()
}

/// Central difference (one-sided at the ends).
fn gradient(x: &[f64]) -> Vec<f64> {
    let n = x.len();
    (0..n)
        .map(|t| match (t, n) {
            (_, 0 | 1) => 0.0,
            (0, _) => x[1] - x[0],
            (t, n) if t == n - 1 => x[t] - x[t - 1],
            (t, _) => 0.5 * (x[t + 1] - x[t - 1]),
        })
        .collect()
}

/// Smoothing window of the root velocity that gives the walking direction: about
/// one second, so that a step's sway does not turn it.
const HEADING_WINDOW: usize = 51;

/// Foot signals from forward kinematics with the root trajectory kept.
pub fn foot_signals(motion: &Motion) -> FootSignals {
    let pos = positions(
        motion,
        FkOptions {
            every: 1,
            keep_root: true,
        },
    );
    let n = pos.len();
    let mut speed = vec![0.0; n];
    for t in 0..n {
        let a = pos[t.saturating_sub(1)][RIGHT_FOOT];
        let b = pos[(t + 1).min(n - 1)][RIGHT_FOOT];
        let d = b - a;
        let steps = ((t + 1).min(n - 1) - t.saturating_sub(1)).max(1) as f64;
        speed[t] = (d.x * d.x + d.z * d.z).sqrt() / steps;
    }
    let height = pos.iter().map(|p| p[RIGHT_FOOT].y - p[0].y).collect();
    let rx: Vec<f64> = pos.iter().map(|p| p[0].x).collect();
    let rz: Vec<f64> = pos.iter().map(|p| p[0].z).collect();
    let vx = moving_average(&gradient(&rx), HEADING_WINDOW);
    let vz = moving_average(&gradient(&rz), HEADING_WINDOW);
    let reach = (0..n)
        .map(|t| {
            let norm = (vx[t] * vx[t] + vz[t] * vz[t]).sqrt() + 1e-9;
            let d = pos[t][RIGHT_FOOT] - pos[t][0];
            (d.x * vx[t] + d.z * vz[t]) / norm
        })
        .collect();
    FootSignals {
        speed,
        height,
        reach,
    }
}

/// Detect right-foot placements. Each swing is a peak of foot speed; after it the
/// heel strikes about where the foot reaches farthest in front of the pelvis, and
/// the foot is flat where its speed first falls below a fraction of the peak. The
/// placement is taken between the two ([`DetectOptions::reach_weight`]). Where the
/// walker stands, placements continue every median cycle
/// ([`DetectOptions::stop_fill`]).
pub fn detect(motion: &Motion, opts: DetectOptions) -> Vec<usize> {
    let sig = foot_signals(motion);
    detect_from_signals(&sig, opts)
}

/// [`detect`] on precomputed signals.
pub fn detect_from_signals(sig: &FootSignals, opts: DetectOptions) -> Vec<usize> {
    let n = sig.speed.len();
    if n < 10 {
        return Vec::new();
    }
    let v = moving_average(&sig.speed, opts.smooth.max(1));
    // Swing peaks: local maxima above the median speed, at least ~0.5 s apart
    // (a walking cycle at 50 Hz is 55–90 frames; half a second is 25 frames).
    let mut sorted = v.clone();
    let med = median(&mut sorted);
    let min_sep = (0.5 * FRAME_RATE_HZ) as usize;
    let mut peaks: Vec<usize> = Vec::new();
    let radius = 12usize;
    for t in 1..n - 1 {
        let lo = t.saturating_sub(radius);
        let hi = (t + radius).min(n - 1);
        let is_max = v[lo..=hi].iter().all(|&x| x <= v[t]) && v[t] > 2.0 * med.max(1e-9);
        if is_max {
            if let Some(&last) = peaks.last() {
                if t - last < min_sep {
                    if v[t] > v[last] {
                        peaks.pop();
                    } else {
                        continue;
                    }
                }
            }
            peaks.push(t);
        }
    }
    let mut out: Vec<usize> = Vec::new();
    for (k, &p) in peaks.iter().enumerate() {
        let limit = peaks.get(k + 1).copied().unwrap_or(n);
        let thr = opts.speed_fraction * v[p];
        // Where the foot pivots or slides (turns), the speed may never drop that far:
        // then the slowest frame before the next swing is the foot-flat frame.
        let flat = (p..limit)
            .find(|&t| v[t] < thr)
            .or_else(|| (p + 1..limit).min_by(|&x, &y| v[x].partial_cmp(&v[y]).unwrap()));
        let Some(flat) = flat else { continue };
        let reach = if sig.reach.len() == n {
            // First frame of the farthest reach within the window.
            (p..limit.min(p + opts.reach_window.max(1)))
                .fold(None, |best: Option<usize>, t| match best {
                    Some(b) if sig.reach[b] >= sig.reach[t] => Some(b),
                    _ => Some(t),
                })
                .unwrap_or(flat)
        } else {
            flat
        };
        let at = flat as f64 + opts.reach_weight * (reach as f64 - flat as f64);
        let t = (at.round() as i64 + opts.shift).clamp(0, n as i64 - 1) as usize;
        if out.last().is_none_or(|&l| t > l) {
            out.push(t);
        }
    }
    if opts.stop_fill > 0.0 {
        out = carry_through_stops(&out, opts.stop_fill);
    }
    out
}

/// A cycle longer than `long` median cycles holds no swing of the right foot: the
/// walker stopped. Keep the rhythm through the stop with a placement every median
/// cycle after the last real one (round(L/m) − 1 of them), so every cycle stays
/// about one period long.
fn carry_through_stops(placements: &[usize], long: f64) -> Vec<usize> {
    if placements.len() < 3 {
        return placements.to_vec();
    }
    let m = median_cycle(placements);
    let mut out = vec![placements[0]];
    for w in placements.windows(2) {
        let (x, y) = (w[0], w[1]);
        let len = (y - x) as f64;
        if len > long * m {
            let parts = ((len / m).round() as usize).max(2);
            for k in 1..parts {
                out.push((x as f64 + m * k as f64).round() as usize);
            }
        }
        out.push(y);
    }
    out
}

/// How many of `annotated` have a detected anchor within `tolerance` frames.
pub fn matched(annotated: &[usize], detected: &[usize], tolerance: usize) -> usize {
    annotated
        .iter()
        .filter(|&&a| detected.iter().any(|&d| d.abs_diff(a) <= tolerance))
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "Dataset,Period,OurDualWindowDCT,HisRepFixedDCT,Start Frame,,,\n";

    fn p() -> PathBuf {
        PathBuf::from("a.csv")
    }

    #[test]
    fn parses_authors_format() {
        let text = format!("{HEADER}walking1_s5.txt,72.5,mp4,mp4,0,95,161,232,,,\nwalkingtogether2_s11.txt,61,mp4,mp4,0,82,152,,,\n");
        let t = parse_csv(&text, &p()).unwrap();
        assert_eq!(t.entries.len(), 2);
        let e = t.get(&SequenceId::new(5, "walking", 1)).unwrap();
        assert_eq!(e.period, 72.5);
        assert_eq!(e.start, 0);
        assert_eq!(e.anchors, vec![95, 161, 232]);
        assert_eq!(e.line, 2);
        assert_eq!(t.entries[1].id, SequenceId::new(11, "walkingtogether", 2));
    }

    #[test]
    fn bad_rows_name_line_and_field() {
        let cases = [
            ("running1_s5,72,mp4,mp4,0,1,2\n", "a.csv:2: Dataset:"),
            (
                "walking1_s5.txt,abc,mp4,mp4,0,1,2\n",
                "a.csv:2: Period: expected a number",
            ),
            (
                "walking1_s5.txt,0,mp4,mp4,0,1,2\n",
                "a.csv:2: Period: period must be a positive",
            ),
            (
                "walking1_s5.txt,-3,mp4,mp4,0,1,2\n",
                "a.csv:2: Period: period must be a positive",
            ),
            (
                "walking1_s5.txt,72,mp4,mp4,0,1,x2\n",
                "a.csv:2: column 7: expected a frame number",
            ),
            (
                "walking1_s5.txt,72,mp4,mp4,0,1,,5\n",
                "a.csv:2: column 8: anchor after an empty field",
            ),
            ("walking1_s5.txt,72,mp4,mp4,0\n", "a.csv:2: Start Frame:"),
        ];
        for (row, want) in cases {
            let e = parse_csv(&format!("{HEADER}{row}"), &p())
                .unwrap_err()
                .to_string();
            assert!(e.starts_with(want), "{row}: {e}");
        }
        let e = parse_csv("", &p()).unwrap_err().to_string();
        assert!(e.contains("empty anchor CSV"), "{e}");
        let e = parse_csv("a,b\n", &p()).unwrap_err().to_string();
        assert!(e.contains("header"), "{e}");
        let dup =
            format!("{HEADER}walking1_s5.txt,72,mp4,mp4,0,1,2\nwalking1_s5.txt,72,mp4,mp4,0,1,2\n");
        assert!(parse_csv(&dup, &p())
            .unwrap_err()
            .to_string()
            .contains("appears twice"));
    }

    fn entry(anchors: Vec<usize>) -> AnnotatedSequence {
        AnnotatedSequence {
            id: SequenceId::new(5, "walking", 1),
            period: 70.0,
            start: 0,
            anchors,
            line: 4,
        }
    }

    #[test]
    fn validation_errors() {
        let e = validate(&entry(vec![10, 80, 70]), 1000, &p(), false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("a.csv:4:") && e.contains("not sorted: 70 comes after 80"),
            "{e}"
        );
        let e = validate(&entry(vec![10, 80, 1000]), 1000, &p(), false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("anchor 1000 is out of range (the sequence has 1000 frames)"),
            "{e}"
        );
        assert!(validate(&entry(vec![10, 80, 80, 150]), 1000, &p(), false).is_ok());
        let e = validate(&entry(vec![10, 80, 80, 150]), 1000, &p(), true)
            .unwrap_err()
            .to_string();
        assert!(e.contains("anchor 80 is repeated"), "{e}");
    }

    #[test]
    fn repair_fixes_each_kind_and_records_it() {
        // Regular cycles of 70 with a duplicate, a spurious anchor 3 frames after a
        // real one, a missed anchor and a misplaced one.
        let truth: Vec<usize> = (0..20).map(|i| 100 + 70 * i).collect();
        let mut a = truth.clone();
        a.insert(3, a[3]); // duplicate
        a.insert(7, a[6] + 3); // spurious
        let missed = truth[12];
        a.retain(|&x| x != missed);
        let misplaced_at = a.iter().position(|&x| x == truth[16]).unwrap();
        a[misplaced_at] += 25;
        let landings: Vec<usize> = truth.iter().map(|&x| x + 1).collect();
        let r = repair(&a, &landings, RepairOptions::default());
        let kinds: Vec<&str> = r.corrections.iter().map(|c| c.kind.as_str()).collect();
        assert_eq!(
            kinds,
            ["duplicate", "spurious", "moved", "missed"],
            "{:?}",
            r.corrections
        );
        assert_eq!(r.corrections[2].frames, vec![truth[16] + 25, truth[16] + 1]);
        assert_eq!(r.corrections[3].frames, vec![missed + 1]);
        assert_eq!(r.anchors.len(), truth.len());
        for (x, y) in r.anchors.iter().zip(&truth) {
            assert!(x.abs_diff(*y) <= 1);
        }
        // Clean anchors are left alone.
        let clean = repair(&truth, &[], RepairOptions::default());
        assert_eq!(clean.anchors, truth);
        assert!(clean.corrections.is_empty());
    }

    #[test]
    fn missed_anchor_without_detection_splits_evenly() {
        let a = vec![0, 70, 140, 280, 350, 420];
        let r = repair(&a, &[], RepairOptions::default());
        assert_eq!(r.anchors, vec![0, 70, 140, 210, 280, 350, 420]);
        assert!(r.corrections[0].detail.contains("evenly"));
    }

    #[test]
    fn stops_keep_the_rhythm() {
        // A 210-frame cycle among 70-frame ones: the walker stood for two cycles.
        let p = vec![0, 70, 140, 350, 420, 490];
        assert_eq!(
            carry_through_stops(&p, 1.5),
            vec![0, 70, 140, 210, 280, 350, 420, 490]
        );
        let regular: Vec<usize> = (0..6).map(|i| 70 * i).collect();
        assert_eq!(carry_through_stops(&regular, 1.5), regular);
    }

    #[test]
    fn shared_csv_errors_are_all_found() {
        let Some(csv) = crate::testdata::anchors_csv() else {
            return;
        };
        let table = read_csv(&csv).unwrap();
        assert_eq!(table.entries.len(), 28);
        let expect = [
            ("S7/walking_1", "duplicate", &[2314][..]),
            // 415 and 418 are 3 frames apart: either one is the spurious anchor.
            ("S8/walking_2", "spurious", &[415, 418][..]),
            ("S9/walking_1", "missed", &[][..]),
            ("S5/walkingtogether_1", "missed", &[][..]),
            ("S5/walkingtogether_2", "missed", &[][..]),
        ];
        for (name, kind, frames) in expect {
            let e = table.get(&name.parse().unwrap()).unwrap();
            let r = repair(&e.anchors, &[], RepairOptions::default());
            let hit = r.corrections.iter().any(|c| {
                c.kind == kind && (frames.is_empty() || frames.iter().any(|f| c.frames.contains(f)))
            });
            assert!(hit, "{name}: {:?}", r.corrections);
            // After repair no cycle is far from the median.
            let m = median_cycle(&r.anchors);
            for w in r.anchors.windows(2) {
                let l = (w[1] - w[0]) as f64;
                assert!(l > 0.6 * m && l < 1.6 * m, "{name}: cycle {w:?} vs {m}");
            }
        }
        // The gap S9 walking_1 919 → 1034 is split between them.
        let e = table.get(&"S9/walking_1".parse().unwrap()).unwrap();
        let r = repair(&e.anchors, &[], RepairOptions::default());
        assert!(r.anchors.iter().any(|&x| x > 919 && x < 1034));
    }
}
