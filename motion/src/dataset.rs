//! The folder layout of the release: `S{subject}/{action}_{subaction}.txt`.

use crate::error::DataError;
use std::fmt;
use std::path::{Path, PathBuf};

/// One sequence of the release, e.g. `S5/walking_1`.
#[derive(
    Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(try_from = "String", into = "String")]
pub struct SequenceId {
    pub subject: u32,
    pub action: String,
    pub subaction: u32,
}

impl SequenceId {
    pub fn new(subject: u32, action: &str, subaction: u32) -> Self {
        SequenceId {
            subject,
            action: action.to_string(),
            subaction,
        }
    }
    /// Path of the sequence's file relative to the data folder.
    pub fn relative_path(&self) -> PathBuf {
        PathBuf::from(format!("S{}", self.subject))
            .join(format!("{}_{}.txt", self.action, self.subaction))
    }
    /// The file inside a data folder.
    pub fn path_in(&self, dir: &Path) -> PathBuf {
        dir.join(self.relative_path())
    }
    /// The name the authors' CSV uses (`walking1_s5.txt`).
    pub fn csv_name(&self) -> String {
        format!("{}{}_s{}.txt", self.action, self.subaction, self.subject)
    }
    /// Parse the authors' CSV name (`walking1_s5.txt`, `walkingtogether2_s11.txt`).
    pub fn from_csv_name(name: &str) -> Option<Self> {
        let stem = name.trim().strip_suffix(".txt")?;
        let (left, subject) = stem.rsplit_once("_s")?;
        let subject: u32 = subject.parse().ok()?;
        let digits = left
            .chars()
            .rev()
            .take_while(|c| c.is_ascii_digit())
            .count();
        if digits == 0 || digits == left.len() {
            return None;
        }
        let (action, sub) = left.split_at(left.len() - digits);
        crate::names::safe_component(action, "action").ok()?;
        Some(SequenceId::new(subject, action, sub.parse().ok()?))
    }
}

impl fmt::Display for SequenceId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "S{}/{}_{}", self.subject, self.action, self.subaction)
    }
}

impl std::str::FromStr for SequenceId {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?} is not a sequence name like S5/walking_1");
        let s2 = s.strip_suffix(".txt").unwrap_or(s);
        let (subj, rest) = s2.split_once('/').ok_or_else(bad)?;
        let subject: u32 = subj
            .strip_prefix('S')
            .ok_or_else(bad)?
            .parse()
            .map_err(|_| bad())?;
        let (action, sub) = rest.rsplit_once('_').ok_or_else(bad)?;
        if action.is_empty() {
            return Err(bad());
        }
        // The action becomes a file name: it must stay one name inside its folder.
        crate::names::safe_component(action, "sequence action")
            .map_err(|e| format!("{s:?} is not a sequence name like S5/walking_1: {e}"))?;
        Ok(SequenceId::new(
            subject,
            action,
            sub.parse().map_err(|_| bad())?,
        ))
    }
}

impl TryFrom<String> for SequenceId {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}
impl From<SequenceId> for String {
    fn from(s: SequenceId) -> String {
        s.to_string()
    }
}

/// Every sequence file in a data folder, sorted. Files that don't follow the layout
/// are ignored; a folder with none is an error.
pub fn discover(dir: &Path) -> Result<Vec<(SequenceId, PathBuf)>, DataError> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    for e in entries {
        let e = e.map_err(|e| DataError::io(dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(subject) = name.strip_prefix('S').and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        if !e.path().is_dir() {
            continue;
        }
        let sub_entries =
            std::fs::read_dir(e.path()).map_err(|err| DataError::io(e.path(), err))?;
        for f in sub_entries {
            let f = f.map_err(|err| DataError::io(e.path(), err))?;
            let fname = f.file_name().to_string_lossy().into_owned();
            let Some(stem) = fname.strip_suffix(".txt") else {
                continue;
            };
            if let Ok(id) = format!("S{subject}/{stem}").parse::<SequenceId>() {
                out.push((id, f.path()));
            }
        }
    }
    if out.is_empty() {
        return Err(DataError::invalid(
            dir,
            "no sequences found (expected S<subject>/<action>_<subaction>.txt files)",
        ));
    }
    out.sort();
    // `walking_1.txt` and `walking_01.txt` are one sequence: which one wins must
    // not depend on the order the folder lists them in.
    for w in out.windows(2) {
        if w[0].0 == w[1].0 {
            return Err(DataError::invalid(
                dir,
                format!(
                    "{} and {} are both sequence {} (rename or remove one)",
                    w[0].1.display(),
                    w[1].1.display(),
                    w[0].0
                ),
            ));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_both_ways() {
        let id = SequenceId::from_csv_name("walkingtogether2_s11.txt").unwrap();
        assert_eq!(id, SequenceId::new(11, "walkingtogether", 2));
        assert_eq!(id.to_string(), "S11/walkingtogether_2");
        assert_eq!(id.csv_name(), "walkingtogether2_s11.txt");
        assert_eq!(
            "S5/walking_1".parse::<SequenceId>().unwrap(),
            SequenceId::new(5, "walking", 1)
        );
        assert!("S5walking_1".parse::<SequenceId>().is_err());
        for bad in [
            "S5/../../victim/evil_1",
            "S5/a/b_1",
            "S5/.._1",
            "S5/a\\b_1",
            "S5/_1",
        ] {
            assert!(bad.parse::<SequenceId>().is_err(), "{bad}");
        }
        assert!(SequenceId::from_csv_name("../../x1_s5.txt").is_none());
        assert!(SequenceId::from_csv_name("a/b1_s5.txt").is_none());
        assert!(SequenceId::from_csv_name("walking_s5.txt").is_none());
        assert!(SequenceId::from_csv_name("walking1_s5.csv").is_none());
        assert_eq!(
            id.relative_path(),
            PathBuf::from("S11/walkingtogether_2.txt")
        );
    }

    #[test]
    fn discover_finds_layout_and_rejects_empty() {
        let d = tempfile::tempdir().unwrap();
        assert!(discover(d.path()).is_err());
        std::fs::create_dir_all(d.path().join("S5")).unwrap();
        std::fs::write(d.path().join("S5/walking_1.txt"), "x").unwrap();
        std::fs::write(d.path().join("S5/notes.md"), "x").unwrap();
        let found = discover(d.path()).unwrap();
        assert_eq!(found.len(), 1);
        assert_eq!(found[0].0.to_string(), "S5/walking_1");
        std::fs::write(d.path().join("S5/walking_01.txt"), "x").unwrap();
        let e = discover(d.path()).unwrap_err().to_string();
        assert!(
            e.contains("walking_1.txt") && e.contains("walking_01.txt") && e.contains("both"),
            "{e}"
        );
    }
}
