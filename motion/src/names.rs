//! Names from outside (command lines, CSV rows, manifests) that become paths:
//! each must stay inside the folder it names something in.

use std::path::{Path, PathBuf};

/// `name` as one path component: non-empty, not `.` or `..`, no separator (`/`,
/// `\`), no NUL or other control character, at most 255 bytes.
pub fn safe_component<'a>(name: &'a str, what: &str) -> Result<&'a str, String> {
    let bad = |why: &str| Err(format!("{what} {name:?}: {why}"));
    if name.is_empty() {
        return bad("empty");
    }
    if name == "." || name == ".." {
        return bad("`.` and `..` are not names");
    }
    if name.contains(['/', '\\']) {
        return bad("one name expected, found a path separator");
    }
    if name.chars().any(char::is_control) {
        return bad("control characters are not allowed");
    }
    if name.len() > 255 {
        return bad("longer than 255 bytes");
    }
    Ok(name)
}

/// `name` as a relative path of `/`-separated [`safe_component`]s (no absolute
/// path, no `..`).
pub fn safe_relative(name: &str, what: &str) -> Result<PathBuf, String> {
    if name.starts_with('/') || name.starts_with('\\') {
        return Err(format!("{what} {name:?}: an absolute path is not allowed"));
    }
    let mut p = PathBuf::new();
    for part in name.split('/') {
        safe_component(part, what).map_err(|e| {
            format!("{e} (in {name:?}: a relative name like S5/walking_1 expected)")
        })?;
        p.push(part);
    }
    Ok(p)
}

/// `root/name` for a relative `name` from outside, checked with [`safe_relative`]
/// and, links followed, still under `root`.
pub fn join_under(root: &Path, name: &str, what: &str) -> Result<PathBuf, String> {
    let rel = safe_relative(name, what)?;
    let joined = root.join(&rel);
    let (r, j) = (
        crate::atomic::resolve(root).map_err(|e| e.to_string())?,
        crate::atomic::resolve(&joined).map_err(|e| e.to_string())?,
    );
    if !j.starts_with(&r) {
        return Err(format!(
            "{what} {name:?}: {} leads outside {}",
            joined.display(),
            root.display()
        ));
    }
    Ok(joined)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_and_relative_names() {
        for ok in ["walking", "S5", "a b", "x.y"] {
            assert!(safe_component(ok, "name").is_ok(), "{ok}");
        }
        for bad in ["", ".", "..", "a/b", "a\\b", "a\0b", "a\nb"] {
            assert!(safe_component(bad, "name").is_err(), "{bad:?}");
        }
        assert!(safe_relative("S5/walking_1", "id").is_ok());
        for bad in ["/etc/passwd", "S5/../../x", "..", "S5//x", "S5/", ""] {
            assert!(safe_relative(bad, "id").is_err(), "{bad:?}");
        }
    }

    #[cfg(unix)]
    #[test]
    fn a_link_out_of_the_root_is_refused() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("root");
        std::fs::create_dir_all(&root).unwrap();
        std::os::unix::fs::symlink(d.path(), root.join("up")).unwrap();
        assert!(join_under(&root, "a/b", "name").is_ok());
        let e = join_under(&root, "up/x", "name").unwrap_err();
        assert!(e.contains("leads outside"), "{e}");
    }
}

/// Text from outside, fit to print in a message: control characters (ESC, CR,
/// BEL…) escaped so that they cannot drive the terminal, and cut after 40
/// characters.
pub fn shown(text: &str) -> String {
    const MAX: usize = 40;
    let mut out = String::new();
    for (i, c) in text.chars().enumerate() {
        if i == MAX {
            out.push('…');
            break;
        }
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod shown_tests {
    #[test]
    fn control_characters_are_escaped_and_long_text_cut() {
        assert_eq!(super::shown("a\u{1b}[2Jb\r\u{7}"), "a\\u{1b}[2Jb\\r\\u{7}");
        let long = "x".repeat(100);
        assert_eq!(super::shown(&long).chars().count(), 41);
    }
}
