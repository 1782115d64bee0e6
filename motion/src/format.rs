//! The Human3.6M exponential-map text format: one frame per line, 99 comma-separated
//! decimal numbers (see [`crate::skeleton::COLUMNS`]), 50 Hz.
//!
//! The reader is strict: every line must hold exactly 99 finite numbers; errors name
//! the file, the 1-based line and the 1-based column. The writer prints seven
//! decimals like the release, so a file of the release is reproduced byte for byte
//! and a file we wrote reads back to the values we print.

use crate::error::DataError;
use crate::skeleton::COLUMNS;
use std::path::Path;

/// Largest magnitude of a value read (radians for rotations, mm for positions):
/// far beyond any motion, small enough that no rotation or sum of them overflows.
pub const MAX_ABS_VALUE: f64 = 1e6;

/// One frame: the 99 columns.
pub type Frame = [f64; COLUMNS];

/// A motion sequence in the release's encoding.
#[derive(Clone, Debug, PartialEq)]
pub struct Motion {
    pub frames: Vec<Frame>,
}

impl Motion {
    pub fn len(&self) -> usize {
        self.frames.len()
    }
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

/// The largest input file read whole (the largest Human3.6M file is about 5 MB).
pub const MAX_INPUT_BYTES: u64 = 512 * 1024 * 1024;

/// Most bytes of a text file the program reads whole besides motion data: a
/// configuration, anchor CSV, manifest, template or certificate.
pub const MAX_TEXT_BYTES: u64 = 64 * 1024 * 1024;

/// Read the input file `path` whole: only a regular file (links followed) of at
/// most [`MAX_INPUT_BYTES`], so that a device, a pipe or an endless file is an
/// error rather than a hang or exhausted memory.
pub fn read_input(path: &Path) -> std::io::Result<Vec<u8>> {
    read_bounded(path, MAX_INPUT_BYTES)
}

/// [`read_input`] with its own bound.
pub fn read_bounded(path: &Path, limit: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    // Checked before opening: opening a pipe with no writer blocks.
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file (a folder, device or pipe is not read as data)",
        ));
    }
    let too_big = || {
        let size = if limit >= 1 << 20 {
            format!("{} MiB", limit >> 20)
        } else {
            format!("{limit} bytes")
        };
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("larger than {size}, the most read as this kind of input"),
        )
    };
    if meta.len() > limit {
        return Err(too_big());
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    std::fs::File::open(path)?
        .take(limit + 1)
        .read_to_end(&mut bytes)?;
    if bytes.len() as u64 > limit {
        return Err(too_big());
    }
    Ok(bytes)
}

/// A text file from outside, read whole: a regular file of at most
/// [`MAX_TEXT_BYTES`], in UTF-8 (the error names the line that is not).
pub fn read_text(path: &Path) -> std::io::Result<String> {
    let bytes = read_bounded(path, MAX_TEXT_BYTES)?;
    String::from_utf8(bytes).map_err(|e| {
        let valid = &e.as_bytes()[..e.utf8_error().valid_up_to()];
        let line = valid.iter().filter(|&&b| b == b'\n').count() + 1;
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("line {line}: not valid UTF-8 text"),
        )
    })
}

/// Read a file in the expmap format.
pub fn read_motion(path: &Path) -> Result<Motion, DataError> {
    let bytes = read_input(path).map_err(|e| DataError::io(path, e))?;
    parse_motion(&bytes, path)
}

/// Parse the expmap format from bytes; `path` only names the source in errors.
pub fn parse_motion(bytes: &[u8], path: &Path) -> Result<Motion, DataError> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count()
            + 1;
        DataError::field(path, line, "text", "not valid UTF-8")
    })?;
    let mut frames = Vec::with_capacity(text.len() / 900 + 1);
    for (i, raw) in text.split('\n').enumerate() {
        let line_no = i + 1;
        let line = raw.strip_suffix('\r').unwrap_or(raw);
        if line.trim().is_empty() {
            // Only a final newline (or trailing blank lines) may be empty.
            if text.split('\n').skip(i + 1).all(|l| l.trim().is_empty()) {
                break;
            }
            return Err(DataError::ColumnCount {
                path: path.into(),
                line: line_no,
                expected: COLUMNS,
                found: 0,
            });
        }
        let mut frame = [0.0f64; COLUMNS];
        let mut n = 0usize;
        for field in line.split(',') {
            if n >= COLUMNS {
                n += 1;
                continue;
            }
            let f = field.trim();
            let v: f64 = f.parse().map_err(|_| DataError::NotANumber {
                path: path.into(),
                line: line_no,
                column: n + 1,
                text: f.to_string(),
            })?;
            if !v.is_finite() {
                return Err(DataError::NotFinite {
                    path: path.into(),
                    line: line_no,
                    column: n + 1,
                    text: f.to_string(),
                });
            }
            if v.abs() > MAX_ABS_VALUE {
                return Err(DataError::OutOfRange {
                    path: path.into(),
                    line: line_no,
                    column: n + 1,
                    text: f.to_string(),
                    limit: MAX_ABS_VALUE,
                });
            }
            frame[n] = v;
            n += 1;
        }
        if n != COLUMNS {
            return Err(DataError::ColumnCount {
                path: path.into(),
                line: line_no,
                expected: COLUMNS,
                found: n,
            });
        }
        frames.push(frame);
    }
    if frames.is_empty() {
        return Err(DataError::Empty {
            path: path.into(),
            expected: COLUMNS,
        });
    }
    Ok(Motion { frames })
}

/// Append `v` with seven decimals, as `format!("{v:.7}")` prints it (the sign of a
/// negative value that rounds to zero is kept: `-0.0000000`), without the generic
/// formatting machinery, which dominates writing time otherwise.
fn push_fixed7(out: &mut Vec<u8>, v: f64) {
    let scaled = (v.abs() * 1e7).round();
    if scaled.is_nan() || scaled >= 9.0e15 {
        // Too large for the integer path (never in joint data): exact formatter.
        out.extend_from_slice(format!("{v:.7}").as_bytes());
        return;
    }
    let n = scaled as u64;
    if v.is_sign_negative() {
        out.push(b'-');
    }
    let (int, frac) = (n / 10_000_000, n % 10_000_000);
    let mut buf = [0u8; 20];
    let mut i = buf.len();
    let mut x = int;
    loop {
        i -= 1;
        buf[i] = b'0' + (x % 10) as u8;
        x /= 10;
        if x == 0 {
            break;
        }
    }
    out.extend_from_slice(&buf[i..]);
    out.push(b'.');
    let mut f = [b'0'; 7];
    let mut x = frac;
    for d in f.iter_mut().rev() {
        *d = b'0' + (x % 10) as u8;
        x /= 10;
    }
    out.extend_from_slice(&f);
}

/// Format a motion in the release's text format (seven decimals, `\n` line ends).
pub fn format_motion(motion: &Motion) -> String {
    let mut s: Vec<u8> = Vec::with_capacity(motion.frames.len() * COLUMNS * 11);
    for frame in &motion.frames {
        for (k, v) in frame.iter().enumerate() {
            if k > 0 {
                s.push(b',');
            }
            push_fixed7(&mut s, *v);
        }
        s.push(b'\n');
    }
    String::from_utf8(s).expect("digits and punctuation are ASCII")
}

/// Write a motion atomically (temporary file in the same folder, then rename).
pub fn write_motion(path: &Path, motion: &Motion) -> Result<(), DataError> {
    // A computation that overflowed is an error, never a file.
    if let Some((t, c)) = motion
        .frames
        .iter()
        .enumerate()
        .find_map(|(t, f)| f.iter().position(|v| !v.is_finite()).map(|c| (t, c)))
    {
        return Err(DataError::invalid(
            path,
            format!(
                "frame {} column {}: the computed value is not finite; nothing was written",
                t + 1,
                c + 1
            ),
        ));
    }
    crate::atomic::write_file(path, format_motion(motion).as_bytes())
        .map_err(|e| DataError::write(path, e))
}

/// Round a value the way the writer prints it (seven decimals).
pub fn as_written(v: f64) -> f64 {
    format!("{v:.7}").parse().unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn line(values: &[&str]) -> String {
        values.join(",")
    }
    fn zeros(n: usize) -> Vec<&'static str> {
        vec!["0.0000000"; n]
    }
    fn p() -> PathBuf {
        PathBuf::from("test.txt")
    }

    #[test]
    fn parses_and_round_trips() {
        let mut vals = zeros(99);
        vals[5] = "-0.0000001";
        vals[98] = "1.2345678";
        let text = format!("{}\n{}\n", line(&vals), line(&zeros(99)));
        let m = parse_motion(text.as_bytes(), &p()).unwrap();
        assert_eq!(m.len(), 2);
        assert_eq!(m.frames[0][98], 1.2345678);
        assert_eq!(m.frames[0][5], -1e-7);
        assert_eq!(format_motion(&m), text);
        // What we write reads back to exactly the printed values.
        let mut odd = m.clone();
        odd.frames[1][7] = std::f64::consts::PI;
        let back = parse_motion(format_motion(&odd).as_bytes(), &p()).unwrap();
        assert_eq!(back.frames[1][7], as_written(std::f64::consts::PI));
        assert_eq!(format_motion(&back), format_motion(&odd));
    }

    #[test]
    fn fast_fixed_point_matches_std_formatting() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut values: Vec<f64> = (0..20000).map(|_| rng.gen_range(-4000.0..4000.0)).collect();
        values.extend((0..20000).map(|_| rng.gen_range(-3.5..3.5)));
        values.extend([
            0.0,
            -0.0,
            -0.00000003,
            0.00000005,
            1e-7,
            -1e-7,
            0.99999999,
            -12.34567895,
            1e9,
        ]);
        for v in values {
            let mut out = Vec::new();
            push_fixed7(&mut out, v);
            let ours = String::from_utf8(out).unwrap();
            let std = format!("{v:.7}");
            // Exact ties may round either way; both read back to within half a unit.
            if ours != std {
                let (a, b): (f64, f64) = (ours.parse().unwrap(), std.parse().unwrap());
                assert!(
                    (a - b).abs() <= 1.000001e-7 && (a - v).abs() <= 0.5000001e-7,
                    "{v}: {ours} vs {std}"
                );
            }
        }
    }

    #[test]
    fn accepts_missing_final_newline_and_crlf() {
        let text = format!("{}\r\n{}", line(&zeros(99)), line(&zeros(99)));
        assert_eq!(parse_motion(text.as_bytes(), &p()).unwrap().len(), 2);
    }

    #[test]
    fn wrong_column_count_names_line() {
        let text = format!("{}\n{}\n", line(&zeros(99)), line(&zeros(98)));
        let e = parse_motion(text.as_bytes(), &p()).unwrap_err();
        assert!(
            matches!(
                e,
                DataError::ColumnCount {
                    line: 2,
                    found: 98,
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(e.to_string(), "test.txt:2: expected 99 columns, found 98");
        let text = format!("{}\n", line(&zeros(100)));
        let e = parse_motion(text.as_bytes(), &p()).unwrap_err();
        assert!(
            matches!(
                e,
                DataError::ColumnCount {
                    line: 1,
                    found: 100,
                    ..
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn truncated_line_is_an_error() {
        let full = line(&zeros(99));
        let text = format!("{full}\n{}", &full[..200]);
        let e = parse_motion(text.as_bytes(), &p()).unwrap_err();
        assert!(e.to_string().starts_with("test.txt:2:"), "{e}");
    }

    #[test]
    fn non_number_names_line_and_column() {
        let mut vals = zeros(99);
        vals[41] = "0.12x";
        let text = format!("{}\n{}\n", line(&zeros(99)), line(&vals));
        let e = parse_motion(text.as_bytes(), &p()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "test.txt:2: column 42: expected a number, found \"0.12x\""
        );
        let mut vals = zeros(99);
        vals[3] = "";
        let e = parse_motion(line(&vals).as_bytes(), &p()).unwrap_err();
        assert!(matches!(e, DataError::NotANumber { column: 4, .. }));
    }

    #[test]
    fn nan_and_inf_are_rejected() {
        for bad in ["1e7", "-2e154", "1e300"] {
            let mut vals = zeros(99);
            vals[7] = bad;
            let e = parse_motion(line(&vals).as_bytes(), &p()).unwrap_err();
            assert!(
                matches!(
                    e,
                    DataError::OutOfRange {
                        line: 1,
                        column: 8,
                        ..
                    }
                ),
                "{bad}: {e}"
            );
        }
        let mut m = parse_motion(line(&zeros(99)).as_bytes(), &p()).unwrap();
        m.frames[0][3] = f64::NAN;
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("x.txt");
        let e = write_motion(&out, &m).unwrap_err().to_string();
        assert!(e.contains("not finite") && e.contains("column 4"), "{e}");
        assert!(!out.exists());
        for bad in ["NaN", "nan", "inf", "-inf", "1e999"] {
            let mut vals = zeros(99);
            vals[10] = bad;
            let e = parse_motion(line(&vals).as_bytes(), &p()).unwrap_err();
            assert!(
                matches!(
                    e,
                    DataError::NotFinite {
                        line: 1,
                        column: 11,
                        ..
                    }
                ),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn empty_file_and_blank_middle_line() {
        for text in ["", "\n", "  \n\n"] {
            let e = parse_motion(text.as_bytes(), &p()).unwrap_err();
            assert!(matches!(e, DataError::Empty { .. }), "{e}");
        }
        let text = format!("{}\n\n{}\n", line(&zeros(99)), line(&zeros(99)));
        let e = parse_motion(text.as_bytes(), &p()).unwrap_err();
        assert!(matches!(
            e,
            DataError::ColumnCount {
                line: 2,
                found: 0,
                ..
            }
        ));
    }

    #[test]
    fn real_file_round_trips_byte_for_byte() {
        let Some(dir) = testkit::h36m_dir() else {
            return;
        };
        let path = dir.join("S5").join("walking_1.txt");
        let bytes = std::fs::read(&path).unwrap();
        let m = parse_motion(&bytes, &path).unwrap();
        assert!(m.len() > 1000);
        assert_eq!(format_motion(&m).as_bytes(), &bytes[..]);
    }
}
