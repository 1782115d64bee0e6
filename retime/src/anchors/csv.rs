//! The authors' anchor CSV: parsing, validation against the sequences, and the
//! end marker.

use crate::manifest::Correction;
use motion::dataset::SequenceId;
use motion::error::DataError;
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
    let text = motion::format::read_text(path).map_err(|e| DataError::io(path, e))?;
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
}
