//! The BVH reader against hostile input: header numbers beyond every bound, non-
//! finite values, and a seeded mutation run (flipped, inserted and deleted bytes,
//! huge and non-finite numbers, truncation) over files of three rigs. Nothing may
//! panic; an accepted file must give finite joint positions; a rejected one a
//! located error.

mod rigs;

use export::bvh::{Bvh, BvhError};
use export::rig::Rig;
use std::path::Path;

fn parse(text: &str) -> Result<Bvh, BvhError> {
    Bvh::parse(text, Path::new("m.bvh"))
}

fn small() -> String {
    rigs::mixamo(0.2).text
}

#[test]
fn huge_frame_count_is_refused_before_allocating() {
    let t = small();
    let line = t.lines().position(|l| l.starts_with("Frames:")).unwrap() + 1;
    for n in ["18446744073709551615", "99999999999", "20000001"] {
        let bad = t.replacen(
            &format!("Frames: {}", parse(&t).unwrap().frames.len()),
            &format!("Frames: {n}"),
            1,
        );
        let e = parse(&bad).unwrap_err().to_string();
        assert!(
            e.contains(&format!("m.bvh:{line}:9:")) && e.contains("more than")
                || e.contains("malformed count"),
            "{n}: {e}"
        );
    }
    // 18446744073709551616 does not fit a count at all.
    let bad = t.replacen("Frames: ", "Frames: 18446744073709551616 ", 1);
    assert!(parse(&bad).is_err());
}

#[test]
fn frame_time_and_channel_counts_are_bounded() {
    let t = small();
    for ft in ["1e300", "0", "-0.03", "nan", "inf", "1e-9", "61"] {
        let bad = t.replacen("Frame Time: 0.03333333", &format!("Frame Time: {ft}"), 1);
        let e = parse(&bad).unwrap_err().to_string();
        assert!(
            e.contains("Frame Time") && e.contains("between"),
            "{ft}: {e}"
        );
    }
    for n in ["18446744073709551615", "7", "1e3"] {
        let bad = t.replacen("CHANNELS 3", &format!("CHANNELS {n}"), 1);
        let e = parse(&bad).unwrap_err().to_string();
        assert!(e.contains("CHANNELS"), "{n}: {e}");
    }
}

#[test]
fn non_finite_and_huge_values_name_line_and_column() {
    let t = small();
    let lines: Vec<&str> = t.lines().collect();
    let first = lines
        .iter()
        .position(|l| l.starts_with("Frame Time"))
        .unwrap()
        + 1;
    for v in ["nan", "inf", "-inf", "1e400", "2e154", "1e10"] {
        let mut ls: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
        let mut vals: Vec<String> = ls[first].split(' ').map(String::from).collect();
        vals[4] = v.to_string();
        let col = vals[..4].iter().map(|s| s.len() + 1).sum::<usize>() + 1;
        ls[first] = vals.join(" ");
        let e = parse(&ls.join("\n")).unwrap_err().to_string();
        assert!(
            e.contains(&format!("m.bvh:{}:{col}:", first + 1)) && e.contains("value 5"),
            "{v}: {e}"
        );
        assert!(
            e.contains("not finite") || e.contains("out of range") || e.contains("malformed"),
            "{v}: {e}"
        );
    }
    // In an offset.
    let bad = t.replacen(
        "OFFSET 0.000000 0.000000 0.000000",
        "OFFSET 0.000000 NaN 0.000000",
        1,
    );
    let e = parse(&bad).unwrap_err().to_string();
    assert!(
        e.contains("m.bvh:4:") && e.contains("OFFSET y") && e.contains("not finite"),
        "{e}"
    );
}

#[test]
fn deep_nesting_is_refused() {
    let mut s = String::from(
        "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n",
    );
    for i in 0..400 {
        s.push_str(&format!("JOINT j{i}\n{{\nOFFSET 0 1 0\nCHANNELS 0\n"));
    }
    for _ in 0..401 {
        s.push_str("}\n");
    }
    s.push_str("MOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0\n");
    let e = parse(&s).unwrap_err().to_string();
    assert!(e.contains("nested more than"), "{e}");
}

/// A small seeded generator, so every run mutates the same way.
struct Rng(motion::hash::SplitMix64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0.next_u64()
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const NASTY: [&str; 14] = [
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e400",
    "-1e308",
    "2e154",
    "18446744073709551615",
    "99999999999999999999",
    "0",
    "-0",
    "1e-320",
    "}",
    "{",
];

fn mutate(base: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut b = base.to_vec();
    for _ in 0..1 + rng.below(3) {
        let n = b.len().max(1);
        match rng.below(6) {
            0 => {
                let i = rng.below(n);
                if i < b.len() {
                    b[i] ^= 1 << rng.below(8);
                }
            }
            1 => {
                let i = rng.below(n + 1).min(b.len());
                let c = b" \n{}0123456789.-eE:ABCXYZ\t"[rng.below(25)];
                b.insert(i, c);
            }
            2 => {
                if !b.is_empty() {
                    let i = rng.below(b.len());
                    let len = 1 + rng.below(8);
                    b.drain(i..(i + len).min(b.len()));
                }
            }
            3 => {
                // Replace one number token with a huge, tiny or non-finite one.
                let text = String::from_utf8_lossy(&b).into_owned();
                let starts: Vec<usize> = text
                    .char_indices()
                    .filter(|&(i, c)| {
                        (c.is_ascii_digit() || c == '-')
                            && (i == 0 || text.as_bytes()[i - 1].is_ascii_whitespace())
                    })
                    .map(|(i, _)| i)
                    .collect();
                if let Some(&s) = starts.get(rng.below(starts.len())) {
                    let e = text[s..]
                        .find(|c: char| c.is_ascii_whitespace())
                        .map_or(text.len(), |e| s + e);
                    let mut t = text[..s].to_string();
                    t.push_str(NASTY[rng.below(NASTY.len())]);
                    t.push_str(&text[e..]);
                    b = t.into_bytes();
                }
            }
            4 => b.truncate(rng.below(n)),
            _ => {
                // Duplicate or drop a whole line.
                let text = String::from_utf8_lossy(&b).into_owned();
                let mut lines: Vec<&str> = text.lines().collect();
                if !lines.is_empty() {
                    let i = rng.below(lines.len());
                    if rng.below(2) == 0 {
                        let l = lines[i];
                        lines.insert(i, l);
                    } else {
                        lines.remove(i);
                    }
                }
                b = lines.join("\n").into_bytes();
            }
        }
    }
    b
}

#[test]
fn seeded_mutations_never_panic() {
    let bases = [
        rigs::mixamo(0.15).text,
        rigs::cmu(0.05).text,
        rigs::motionbuilder(0.1).text,
    ];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.bvh");
    let mut rng = Rng(motion::hash::SplitMix64::new(0x5EED_B7F1));
    let (mut accepted, mut rejected, mut unlocated) = (0, 0, 0);
    let total = 10_000;
    for k in 0..total {
        let base = bases[k % bases.len()].as_bytes();
        let input = mutate(base, &mut rng);
        std::fs::write(&path, &input).unwrap();
        let outcome = std::panic::catch_unwind(|| {
            let r = Bvh::read(&path);
            if let Ok(b) = &r {
                for f in 0..b.frames.len() {
                    assert!(
                        b.positions(f).iter().all(|p| p.is_finite()),
                        "accepted file gives non-finite positions"
                    );
                }
                // The rig reader either accepts it or explains why.
                let _ = Rig::from_bvh(b, None, false).map(|r| r.body());
            }
            r.map(|_| ()).map_err(|e| e.to_string())
        });
        match outcome {
            Err(_) => panic!(
                "mutation {k} panicked; input:\n{}",
                String::from_utf8_lossy(&input)
            ),
            Ok(Ok(())) => accepted += 1,
            Ok(Err(e)) => {
                rejected += 1;
                // Every error names the file, and a line where the file has lines.
                if !e.contains("m.bvh:") {
                    unlocated += 1;
                    assert!(e.contains("m.bvh"), "mutation {k}: {e}");
                }
            }
        }
    }
    eprintln!("{total} mutated BVH files: {accepted} accepted, {rejected} rejected ({unlocated} without a line)");
    assert_eq!(accepted + rejected, total);
    assert!(rejected > total / 2, "most mutations break the file");
}

/// Lines of any length cost time and memory in proportion to their length: an
/// 8 MB frame line is refused by its count without being held as tokens, an 8 MB
/// joint name at the name bound, and columns are counted in one pass.
#[test]
fn long_lines_are_bounded_errors() {
    let t = small();
    let frames_at = t.find("Frame Time:").unwrap();
    let body_at = frames_at + t[frames_at..].find('\n').unwrap() + 1;
    let mut long = t[..body_at].to_string();
    long.push_str(&"0 ".repeat(4_000_000));
    long.push('\n');
    let e = parse(&long).unwrap_err().to_string();
    assert!(e.contains("found 4000000"), "{e}");
    let name = t.replacen("ROOT ", &format!("ROOT {}", "a ".repeat(4_000_000)), 1);
    let e = parse(&name).unwrap_err().to_string();
    assert!(
        e.contains("a joint name longer than 1024 characters"),
        "{e}"
    );
    // A long value late on a line is located by its character column.
    let line = t[body_at..].lines().next().unwrap();
    let n = line.split_whitespace().count();
    let mut cols: Vec<String> = line.split_whitespace().map(str::to_string).collect();
    cols[n - 1] = "é".repeat(100);
    let bad = format!("{}{}\n", &t[..body_at], cols.join(" "));
    let e = parse(&bad).unwrap_err().to_string();
    let col = cols[..n - 1]
        .iter()
        .map(|c| c.chars().count() + 1)
        .sum::<usize>()
        + 1;
    assert!(e.contains(&format!(":{col}: ")), "column {col}: {e}");
}

/// A byte-order mark and old-Mac (CR only) or Windows (CRLF) line ends read the
/// same as plain LF.
#[test]
fn byte_order_mark_and_line_ends() {
    let t = small();
    let plain = parse(&t).unwrap();
    for variant in [
        format!("\u{feff}{t}"),
        t.replace('\n', "\r"),
        t.replace('\n', "\r\n"),
    ] {
        let b = parse(&variant).unwrap();
        assert_eq!(b.joints, plain.joints);
        assert_eq!(b.frames, plain.frames);
    }
}

/// A straight chain of 200 joints (deep but within the bounds) reads, with finite
/// positions; End Sites do not count towards the joint limit.
#[test]
fn a_long_chain_reads() {
    let mut text = String::from("HIERARCHY\nROOT j0\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n");
    for i in 1..200 {
        text.push_str(&format!(
            "JOINT j{i}\n{{\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n"
        ));
    }
    text.push_str("End Site\n{\n  OFFSET 0 1 0\n}\n");
    text.push_str(&"}\n".repeat(200));
    let values = 6 + 3 * 199;
    text.push_str("MOTION\nFrames: 2\nFrame Time: 0.04\n");
    for f in 0..2 {
        let row: Vec<String> = (0..values)
            .map(|k| {
                if k >= 6 {
                    format!("{}", f + 1)
                } else {
                    "0".into()
                }
            })
            .collect();
        text.push_str(&row.join(" "));
        text.push('\n');
    }
    let b = parse(&text).unwrap();
    assert_eq!(b.joints.len(), 201);
    for f in 0..2 {
        assert!(b.positions(f).iter().all(|p| p.is_finite()));
    }
}
