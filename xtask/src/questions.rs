//! The ablation's questions (docs/results.md, "What would let history help"), each
//! answered in two or three sentences from the run folders: the numbers at 400 ms
//! with the seed spread beside them, and the runs still to finish named, never
//! guessed.

use crate::results::{Group, PAPER, TABLE1_FRAMES};
use std::fmt::Write;

/// The last predicted frame (400 ms): the frame the ablation compares at.
const LAST: usize = 10;

/// Mean, lowest and highest over a group's seeds at future frame `f` (1-based).
fn at(g: &Group, f: usize) -> Option<(f64, f64, f64)> {
    let v: Vec<f64> = g
        .runs
        .iter()
        .filter_map(|r| r.report.average.get(f - 1).copied())
        .collect();
    if v.is_empty() {
        return None;
    }
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some((v.iter().sum::<f64>() / v.len() as f64, lo, hi))
}

fn find<'a>(groups: &'a [Group<'a>], name: &str) -> Option<&'a Group<'a>> {
    groups.iter().find(|g| g.name == name)
}

/// "42.47 mm (2 seeds, 42.03–42.92)" or "42.95 mm (1 seed)".
fn value(g: &Group) -> String {
    let (m, lo, hi) = at(g, LAST).unwrap_or((f64::NAN, f64::NAN, f64::NAN));
    match g.runs.len() {
        1 => format!("{m:.2} mm (1 seed)"),
        n => format!("{m:.2} mm ({n} seeds, {lo:.2}–{hi:.2})"),
    }
}

/// The largest range between seeds at 400 ms among the groups with several seeds,
/// and which group it is. Only re-timed S5 results count: the questions it judges
/// compare on them, and the original S5 is other test frames.
fn seed_spread<'a>(groups: &'a [Group<'a>]) -> Option<(f64, &'a str)> {
    groups
        .iter()
        .filter(|g| g.runs.len() > 1 && g.tested_on_retimed())
        .filter_map(|g| at(g, LAST).map(|(_, lo, hi)| (hi - lo, g.name.as_str())))
        .max_by(|a, b| a.0.total_cmp(&b.0))
}

/// "Still to finish: `a`, `b`." for the runs not collected yet, or nothing.
fn missing(groups: &[Group], names: &[&str]) -> String {
    let m: Vec<String> = names
        .iter()
        .filter(|n| find(groups, n).is_none())
        .map(|n| format!("`{n}`"))
        .collect();
    if m.is_empty() {
        String::new()
    } else {
        format!(" Still to finish: {}.", m.join(", "))
    }
}

fn list(frames: &[usize]) -> String {
    if frames.is_empty() {
        return "none".into();
    }
    frames
        .iter()
        .map(|f| f.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// One variant against a reference: "τ = 50 mm: 43.10 mm (1 seed), −0.09 mm against …".
fn against(groups: &[Group], label: &str, name: &str, reference: (f64, &str)) -> Option<String> {
    let g = find(groups, name)?;
    let (m, _, _) = at(g, LAST)?;
    Some(format!(
        "{label} gives {}, {} mm against {}",
        value(g),
        signed(m - reference.0),
        reference.1
    ))
}

/// A difference in mm to two places with its sign, "+0.13" or "−0.10": the
/// minus sign, not a hyphen, as in the labels ("offset −2 frames").
fn signed(x: f64) -> String {
    let hundredths = (x * 100.0).round();
    if hundredths < 0.0 {
        format!("\u{2212}{:.2}", -hundredths / 100.0)
    } else {
        format!("+{:.2}", hundredths.abs() / 100.0)
    }
}

/// "3–9" or "1, 3–5": frames (ascending) with consecutive runs joined.
fn spans(frames: &[usize]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while i < frames.len() {
        let mut j = i;
        while j + 1 < frames.len() && frames[j + 1] == frames[j] + 1 {
            j += 1;
        }
        parts.push(if j == i {
            frames[i].to_string()
        } else {
            format!("{}–{}", frames[i], frames[j])
        });
        i = j + 1;
    }
    parts.join(", ")
}

/// Where a variant's seed mean leaves a reference group's seed range before 400 ms:
/// "offset +2 frames is below it at frames 3–9 (by up to 0.17 mm)", or None when it
/// stays inside at every earlier frame.
fn leaves_range_before_last(label: &str, variant: &Group, reference: &Group) -> Option<String> {
    let (mut below, mut above) = (Vec::new(), Vec::new());
    let mut most: f64 = 0.0;
    for f in 1..LAST {
        let (Some((m, _, _)), Some((_, lo, hi))) = (at(variant, f), at(reference, f)) else {
            continue;
        };
        if m < lo {
            below.push(f);
            most = most.max(lo - m);
        } else if m > hi {
            above.push(f);
            most = most.max(m - hi);
        }
    }
    let side = |name: &str, frames: &[usize]| {
        let noun = if frames.len() == 1 { "frame" } else { "frames" };
        format!("{name} it at {noun} {}", spans(frames))
    };
    let sides: Vec<String> = [("below", &below), ("above", &above)]
        .into_iter()
        .filter(|(_, f)| !f.is_empty())
        .map(|(n, f)| side(n, f))
        .collect();
    if sides.is_empty() {
        return None;
    }
    Some(format!(
        "{label} is {} (by up to {most:.2} mm)",
        sides.join(" and ")
    ))
}

/// The labels of the `variants` (label, run) collected whose 400 ms mean passes `keep`.
fn labels_where<'a>(
    groups: &[Group],
    variants: &[(&'a str, &str)],
    keep: impl Fn(f64) -> bool,
) -> Vec<&'a str> {
    variants
        .iter()
        .filter(|(_, n)| {
            find(groups, n)
                .and_then(|g| at(g, LAST))
                .is_some_and(|(m, _, _)| keep(m))
        })
        .map(|(l, _)| *l)
        .collect()
}

/// The generated section: a subsection per question.
pub fn questions(groups: &[Group]) -> String {
    let mut s = String::new();
    let spread = seed_spread(groups);
    let spread_text = match spread {
        Some((d, g)) => format!("the largest seed spread measured, {d:.2} mm (`{g}`)"),
        None => "no seed spread (no group has two seeds yet)".into(),
    };
    let beyond = |d: f64| spread.is_some_and(|(s, _)| d.abs() > s);
    let neft_last = PAPER[2].1[TABLE1_FRAMES.len() - 1];

    // 1. Seeds for the best model.
    let _ = writeln!(s, "### 1. Is `2w-stack` below NeFT-Net as a seed mean?\n");
    match find(groups, "2w-stack-e50s4") {
        Some(g) => {
            let mut below = Vec::new();
            let mut above = Vec::new();
            let mut every_seed = true;
            for (k, &f) in TABLE1_FRAMES.iter().enumerate() {
                let Some((m, _, hi)) = at(g, f) else { continue };
                if m < PAPER[2].1[k] {
                    below.push(f);
                } else {
                    above.push(f);
                }
                every_seed &= hi < PAPER[2].1[k];
            }
            let base = find(groups, "1w-e50s4")
                .map(|b| format!(" and the 1-window baseline's {}", value(b)))
                .unwrap_or_default();
            let _ = writeln!(
                s,
                "At 400 ms `2w-stack` gives {}, against NeFT-Net's {neft_last:.2} mm (paper){base}. \
                 As a seed mean it is below the paper's NeFT-Net row at {}{}.{}\n",
                value(g),
                if above.is_empty() {
                    format!("every Table 1 frame ({})", list(&below))
                } else {
                    format!("Table 1 frames {} and above it at {}", list(&below), list(&above))
                },
                if every_seed && above.is_empty() {
                    "; every seed is below it at every frame"
                } else {
                    ""
                },
                {
                    let absent: Vec<&str> = [("seed 2", "2w-stack-e50s4-seed2"), ("seed 3", "2w-stack-e50s4-seed3")]
                        .into_iter()
                        .filter(|(_, n)| !g.runs.iter().any(|r| r.name == *n))
                        .map(|(l, _)| l)
                        .collect();
                    if absent.is_empty() {
                        String::new()
                    } else {
                        format!(" Still to finish: {}.", absent.join(", "))
                    }
                }
            );
        }
        None => {
            let _ = writeln!(s, "No `2w-stack-e50s4` run is collected yet.\n");
        }
    }

    // 2. A gate that opens.
    let _ = writeln!(s, "### 2. Does history help once the gate lets it in?\n");
    let taus = [
        ("τ = 1 mm (the faithful gate)", "3w-stack-e50s4"),
        ("τ = 50 mm", "3w-stack-tau50-e50s4"),
        ("τ = 200 mm", "3w-stack-tau200-e50s4"),
        ("τ = 1000 mm", "3w-stack-tau1000-e50s4"),
    ];
    match find(groups, "3w-stack-zeroed-e50s4").and_then(|c| Some((c, at(c, LAST)?))) {
        Some((c, (cm, _, _))) => {
            let reference = (cm, "the zeroed control");
            let parts: Vec<String> = taus
                .iter()
                .filter_map(|(label, name)| against(groups, label, name, reference))
                .collect();
            let helped = labels_where(groups, &taus, |m| cm - m > 0.0 && beyond(cm - m));
            let opened = taus[1..].iter().any(|(_, n)| find(groups, n).is_some());
            let verdict = if !opened {
                "No gate that opens (τ ≥ 50 mm) has finished yet.".to_string()
            } else if helped.is_empty() {
                format!(
                    "No gate setting beats the control by more than {spread_text}, so at this budget history does not help even let in."
                )
            } else {
                format!(
                    "{} beats the control by more than {spread_text}: history helps once it is let in.",
                    helped.join(" and ")
                )
            };
            let _ = writeln!(
                s,
                "At 400 ms the zeroed control (older windows set to zero) gives {}; {}. {verdict}{}\n",
                value(c),
                parts.join("; "),
                missing(groups, &taus.map(|t| t.1))
            );
        }
        None => {
            let _ = writeln!(
                s,
                "The zeroed control `3w-stack-zeroed-e50s4` is not collected yet.\n"
            );
        }
    }

    // 3. The offset.
    let _ = writeln!(s, "### 3. Is the window offset sensitive?\n");
    let offsets = [
        ("offset −2 frames", "3w-attend-offm2-e50s4"),
        ("offset +2 frames", "3w-attend-offp2-e50s4"),
    ];
    match find(groups, "3w-attend-e50s4").and_then(|b| Some((b, at(b, LAST)?))) {
        Some((b, (bm, blo, bhi))) => {
            let reference = (bm, "offset 0's seed mean");
            let parts: Vec<String> = offsets
                .iter()
                .filter_map(|(label, name)| against(groups, label, name, reference))
                .collect();
            let outside = labels_where(groups, &offsets, |m| m < blo || m > bhi);
            let done = offsets.iter().any(|(_, n)| find(groups, n).is_some());
            // The 400 ms verdict alone would hide a variant that leaves the seed
            // range at the earlier frames, so those are named too.
            let earlier: Vec<String> = offsets
                .iter()
                .filter_map(|(label, name)| leaves_range_before_last(label, find(groups, name)?, b))
                .collect();
            let earlier = if earlier.is_empty() {
                String::new()
            } else {
                format!(" Before 400 ms, {}.", earlier.join("; "))
            };
            let verdict = if !done {
                String::new()
            } else if outside.is_empty() && earlier.is_empty() {
                " The shifted offsets stay inside offset 0's seed range at every frame: at this budget the offset matters less than the seed.".to_string()
            } else if outside.is_empty() {
                format!(" The shifted offsets end inside offset 0's seed range.{earlier}")
            } else {
                format!(
                    " {} ends outside offset 0's seed range.{earlier}",
                    outside.join(" and ")
                )
            };
            let _ = writeln!(
                s,
                "`3w-attend` with offset 0 gives {} at 400 ms{}{}.{verdict}{}\n",
                value(b),
                if parts.is_empty() { "" } else { "; " },
                parts.join("; "),
                missing(groups, &offsets.map(|o| o.1))
            );
        }
        None => {
            let _ = writeln!(s, "`3w-attend-e50s4` is not collected yet.\n");
        }
    }

    // 4. Re-timing.
    let _ = writeln!(s, "### 4. What does the re-timing buy?\n");
    let pairs = [
        ("1w", "1w-e50s4", "orig-1w-e50s4"),
        ("3w-attend", "3w-attend-e50s4", "orig-3w-attend-e50s4"),
    ];
    // Their re-timed checkpoints (seed 1) evaluated on the original S5.
    const PAIRED: [&str; 2] = ["1w-e50s4-seed1-on-orig", "3w-attend-e50s4-seed1-on-orig"];
    let mut own = Vec::new();
    for (label, retimed, orig) in pairs {
        if let (Some(r), Some(o)) = (find(groups, retimed), find(groups, orig)) {
            own.push(format!(
                "`{label}` trained and tested on the re-timed data gives {}, on the original data {}",
                value(r),
                value(o)
            ));
        }
    }
    // Each re-timed model on the original S5 beside the model of its kind
    // trained on the original data, where there is one, judged against the seed
    // spread of its re-timed group (the run's seeds) at 400 ms.
    let (mut paired, mut lowered, mut raised, mut judged) = (Vec::new(), Vec::new(), Vec::new(), 0);
    for g in groups {
        let Some(run) = g.evaluates_again() else {
            continue;
        };
        let kind = g.runs[0].model.name();
        let orig = groups
            .iter()
            .find(|o| o.name.starts_with("orig-") && o.runs[0].model.name() == kind);
        let Some((o, (om, _, _), (rm, _, _))) =
            orig.and_then(|o| Some((o, at(o, LAST)?, at(g, LAST)?)))
        else {
            paired.push(format!(
                "`{run}` (trained re-timed) gives {}, with no `{kind}` trained on the original data to set beside it yet",
                value(g)
            ));
            continue;
        };
        let d = rm - om;
        let seeds = groups
            .iter()
            .find(|h| h.evaluates_again().is_none() && h.runs.iter().any(|r| r.name == run))
            .filter(|h| h.runs.len() > 1)
            .and_then(|h| at(h, LAST).map(|(_, lo, hi)| (h.name.as_str(), hi - lo)));
        let spread = match seeds {
            Some((h, w)) => {
                judged += 1;
                if d < -w {
                    lowered.push(format!("`{kind}`"));
                } else if d > w {
                    raised.push(format!("`{kind}`"));
                }
                format!(
                    ", {} `{h}`'s seed spread of {w:.2} mm",
                    if d.abs() > w { "beyond" } else { "within" }
                )
            }
            None => ", with no seed spread of its own to set it against".to_string(),
        };
        paired.push(format!(
            "`{run}` (trained re-timed) gives {}, `{}` (trained on the original) {} ({} mm for the re-timing{spread})",
            value(g),
            o.name,
            value(o),
            signed(d)
        ));
    }
    let verdict = if judged == 0 {
        String::new()
    } else if lowered.is_empty() {
        format!(
            " Trained re-timed, no model is ahead of its original-trained pair on the original S5 by more than its seed spread{}: on the original frames the re-timing buys nothing.",
            if raised.is_empty() {
                String::new()
            } else {
                format!(", and {} is behind it by more", raised.join(" and "))
            }
        )
    } else {
        format!(
            " Trained re-timed, {} is ahead of its original-trained pair on the original S5 by more than its seed spread: the re-timing helps on the original frames too.",
            lowered.join(" and ")
        )
    };
    let _ = writeln!(
        s,
        "{} {}{verdict}{}\n",
        if own.is_empty() {
            "No model trained on the original data is collected yet, so the unpaired comparison (each on its own test frames) has no second half.".to_string()
        } else {
            format!("{} (each on its own test frames).", own.join("; "))
        },
        if paired.is_empty() {
            "No re-timed model has been evaluated on the original S5 yet.".to_string()
        } else {
            format!(
                "Paired, on the original S5's test frames: {}.",
                paired.join("; ")
            )
        },
        missing(groups, &[pairs.map(|p| p.2), PAIRED].concat())
    );

    // 5. The DCT.
    let _ = writeln!(s, "### 5. What does the DCT do?\n");
    match (find(groups, "1w-nodct-e50s4"), find(groups, "1w-e50s4")) {
        (Some(n), Some(b)) => {
            let (nm, _, _) = at(n, LAST).unwrap_or_default();
            let (bm, blo, bhi) = at(b, LAST).unwrap_or_default();
            // Judged as the offsets are, against the same model's own seeds, and
            // against the largest spread of any model.
            let range = if b.runs.len() < 2 {
                "with no seed range of the DCT model to set it against (one seed)".to_string()
            } else if nm < blo || nm > bhi {
                format!("outside the DCT model's seed range ({blo:.2}–{bhi:.2})")
            } else {
                format!("inside the DCT model's seed range ({blo:.2}–{bhi:.2})")
            };
            let _ = writeln!(
                s,
                "`1w` with the identity in place of the DCT gives {}, against {} with it ({} mm). \
                 It ends {range}, and the difference is {} {spread_text}.\n",
                value(n),
                value(b),
                signed(nm - bm),
                if beyond(nm - bm) { "beyond" } else { "within" }
            );
        }
        _ => {
            let _ = writeln!(
                s,
                "The run without the DCT is not collected yet.{}\n",
                missing(groups, &["1w-nodct-e50s4"])
            );
        }
    }
    s.truncate(s.trim_end().len());
    s.push('\n');
    s
}

#[cfg(test)]
mod tests {
    use super::signed;

    #[test]
    fn signed_differences_use_the_minus_sign_and_never_show_minus_zero() {
        assert_eq!(signed(0.134), "+0.13");
        assert_eq!(signed(-0.104), "\u{2212}0.10");
        assert_eq!(signed(-1.186), "\u{2212}1.19");
        // Rounds to zero: no "−0.00".
        assert_eq!(signed(-0.004), "+0.00");
        assert_eq!(signed(0.0), "+0.00");
    }
}
