//! Repair of annotation errors: spurious, misplaced and missed anchors, judged
//! against the median cycle.

use crate::manifest::Correction;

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

pub(super) fn median(v: &mut [f64]) -> f64 {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::anchors::read_csv;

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
    fn shared_csv_errors_are_all_found() {
        let Some(csv) = testkit::anchors_csv() else {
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
