//! Which frames `neft render` renders: `--frames` and the checks of every clip's frames.

use super::Clip;
use anyhow::{Context, Result};

/// Which frames to render.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameSelection {
    All,
    Range(std::ops::Range<usize>),
    Every(usize),
    /// K frames spread evenly over each whole gait cycle.
    Cycle(usize),
}

/// Most frames per cycle `--frames cycle=K` may ask for.
pub const MAX_CYCLE_FRAMES: usize = 64;

impl FrameSelection {
    pub fn parse(spec: Option<&str>) -> Result<FrameSelection> {
        let Some(s) = spec.map(str::trim) else {
            return Ok(FrameSelection::All);
        };
        if s == "cycle" {
            return Ok(FrameSelection::Cycle(4));
        }
        if let Some(k) = s.strip_prefix("cycle=") {
            let k: usize = k
                .trim()
                .parse()
                .ok()
                .filter(|k| (1..=MAX_CYCLE_FRAMES).contains(k))
                .with_context(|| {
                    format!("--frames {s:?}: cycle=K needs a whole K from 1 to {MAX_CYCLE_FRAMES}")
                })?;
            return Ok(FrameSelection::Cycle(k));
        }
        if let Some(n) = s.strip_prefix("every=") {
            let n: usize = n
                .trim()
                .parse()
                .ok()
                .filter(|n| *n >= 1)
                .with_context(|| format!("--frames {s:?}: every=N needs a whole N ≥ 1"))?;
            return Ok(FrameSelection::Every(n));
        }
        Ok(FrameSelection::Range(parse_frames(s)?))
    }

    /// The frames of a clip of `n` frames with gait `cycle` (start, period).
    pub fn frames(&self, n: usize, cycle: Option<(usize, f64)>, what: &str) -> Result<Vec<usize>> {
        Ok(match self {
            FrameSelection::All => (0..n).collect(),
            FrameSelection::Every(k) => (0..n).step_by(*k).collect(),
            FrameSelection::Range(r) => {
                anyhow::ensure!(
                    r.end <= n,
                    "--frames {}..{}: {what} has only {n} frames",
                    r.start,
                    r.end
                );
                r.clone().collect()
            }
            FrameSelection::Cycle(k) => {
                let whole = cycle
                    .map(|(start, period)| cycle_frames(start, period, *k, n))
                    .unwrap_or_default();
                if whole.is_empty() {
                    let f = evenly_spaced(*k, n);
                    eprintln!(
                        "--frames cycle: {}; rendering {} evenly spaced frames instead ({})",
                        match cycle {
                            Some((start, period)) => format!(
                                "{what} ({n} frames) holds no whole gait cycle of {period} frames from frame {start}"
                            ),
                            None => format!(
                                "no gait cycle found in {what} (no retiming period and no regular foot contacts)"
                            ),
                        },
                        f.len(),
                        f.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", ")
                    );
                    f
                } else {
                    whole
                }
            }
        })
    }
}

impl FrameSelection {
    /// The frames of every source of every clip, each source checked (it has
    /// frames, and the selection fits it) before anything is written.
    pub fn choose(&self, clips: &[Clip]) -> Result<Vec<Vec<Vec<usize>>>> {
        let mut chosen = Vec::new();
        for clip in clips {
            let mut per = Vec::new();
            for s in &clip.sources {
                let n = s.poses.len();
                anyhow::ensure!(n > 0, "{}: the sequence has no frames", s.file.display());
                let what = format!("sequence {} ({})", clip.name, s.kind);
                per.push(self.frames(n, clip.cycle.as_ref().map(|c| (c.0, c.1)), &what)?);
            }
            chosen.push(per);
        }
        Ok(chosen)
    }
}

/// `k` frames spread evenly over `0..n` (first and last included), fewer where
/// the clip is shorter.
pub fn evenly_spaced(k: usize, n: usize) -> Vec<usize> {
    if n == 0 || k == 0 {
        return Vec::new();
    }
    if k == 1 || n == 1 {
        return vec![0];
    }
    let mut f: Vec<usize> = (0..k)
        .map(|j| ((j * (n - 1)) as f64 / (k - 1) as f64).round() as usize)
        .collect();
    f.dedup();
    f
}

/// K frames spread evenly over each whole cycle of `period` frames from `start`.
pub fn cycle_frames(start: usize, period: f64, k: usize, n: usize) -> Vec<usize> {
    export::sheets::cycle_windows(start, period, k, n)
        .into_iter()
        .flatten()
        .collect()
}

/// Parse `a..b`, `a..=b` or `a` into a half-open range.
pub fn parse_frames(spec: &str) -> Result<std::ops::Range<usize>> {
    let bad = || format!("--frames {spec:?}: expected a..b, a..=b or a single frame index");
    // Far beyond any sequence, and far from overflowing `b + 1`.
    const MAX_FRAME: usize = 100_000_000;
    let index = |t: &str| -> Result<usize> {
        let v: usize = t.trim().parse().with_context(bad)?;
        anyhow::ensure!(
            v <= MAX_FRAME,
            "--frames {spec:?}: frame {v} is beyond {MAX_FRAME}"
        );
        Ok(v)
    };
    let s = spec.trim();
    let r = if let Some((a, b)) = s.split_once("..=") {
        index(a)?..index(b)? + 1
    } else if let Some((a, b)) = s.split_once("..") {
        let a = if a.trim().is_empty() { 0 } else { index(a)? };
        a..index(b)?
    } else {
        let a = index(s)?;
        a..a + 1
    };
    anyhow::ensure!(r.start < r.end, "--frames {spec:?} is empty");
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_frame_ranges() {
        assert_eq!(parse_frames("2..5").unwrap(), 2..5);
        assert_eq!(parse_frames("2..=5").unwrap(), 2..6);
        assert_eq!(parse_frames("7").unwrap(), 7..8);
        for huge in ["0..=18446744073709551615", "5..100000001", "100000001"] {
            let e = parse_frames(huge).unwrap_err().to_string();
            assert!(e.contains("is beyond 100000000"), "{huge}: {e}");
        }
        assert!(parse_frames("5..5").is_err());
        assert!(parse_frames("a..b").is_err());
    }

    #[test]
    fn cycle_without_a_cycle_falls_back_to_evenly_spaced_frames() {
        assert_eq!(evenly_spaced(4, 100), vec![0, 33, 66, 99]);
        assert_eq!(evenly_spaced(4, 2), vec![0, 1]);
        let f = FrameSelection::Cycle(4).frames(100, None, "clip").unwrap();
        assert_eq!(f, vec![0, 33, 66, 99]);
        // A cycle longer than the clip: the same fallback.
        let f = FrameSelection::Cycle(4)
            .frames(100, Some((10, 200.0)), "clip")
            .unwrap();
        assert_eq!(f, vec![0, 33, 66, 99]);
        let f = FrameSelection::Cycle(4)
            .frames(100, Some((10, 40.0)), "clip")
            .unwrap();
        assert_eq!(f, vec![10, 20, 30, 40, 50, 60, 70, 80]);
    }
}
