//! Without a Python that has `bpy`, Blender rendering fails with a clear error.
//! (Its own test binary: it sets the process-wide interpreter variable.)

use export::blender::{self, PYTHON_ENV};

#[test]
fn missing_bpy_is_a_clear_error() {
    std::env::set_var(PYTHON_ENV, "/nonexistent/python3");
    let e = format!("{:#}", blender::find_python().unwrap_err());
    assert!(
        e.contains("bpy is not available")
            && e.contains("/nonexistent/python3")
            && e.contains("--engine builtin"),
        "{e}"
    );
    assert!(!blender::available());
    // An interpreter without bpy.
    std::env::set_var(PYTHON_ENV, "/usr/bin/env");
    let e = format!("{:#}", blender::find_python().unwrap_err());
    assert!(
        e.contains("import bpy failed") || e.contains("bpy is not available"),
        "{e}"
    );
}
