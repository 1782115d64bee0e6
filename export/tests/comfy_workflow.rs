//! The ComfyUI template: placeholders, filling, and the structure of the result.

use export::comfy::{output_types, validate_workflow, Template, PLACEHOLDERS};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;

fn template_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../comfy_workflows/depth_sheet.json")
}

fn values() -> BTreeMap<String, Value> {
    let mut v: BTreeMap<String, Value> = PLACEHOLDERS
        .iter()
        .map(|p| (p.to_string(), json!(format!("x-{p}"))))
        .collect();
    v.insert("seed".into(), json!(42));
    v.insert("width".into(), json!(2048));
    v.insert("height".into(), json!(1024));
    v.insert("sheet".into(), json!("S5_walking_1_sheet_0000.png"));
    v
}

#[test]
fn template_fills_into_a_well_formed_workflow() {
    let t = Template::load(&template_path()).unwrap();
    let filled = t.fill(&values()).unwrap();
    let wf = filled.workflow.as_object().unwrap();
    let classes: Vec<&str> = wf
        .values()
        .map(|n| n["class_type"].as_str().unwrap())
        .collect();
    for need in [
        "CheckpointLoaderSimple",
        "ControlNetLoader",
        "LoadImage",
        "CLIPTextEncode",
        "ControlNetApplyAdvanced",
        "EmptyLatentImage",
        "KSampler",
        "VAEDecode",
        "SaveImage",
    ] {
        assert!(classes.contains(&need), "no {need} node");
    }
    // Every link [node_id, slot] names an existing node and one of its outputs.
    let mut links = 0;
    for (id, node) in wf {
        for (name, v) in node["inputs"].as_object().unwrap() {
            if let Some(a) = v.as_array() {
                let src = a[0]
                    .as_str()
                    .unwrap_or_else(|| panic!("node {id} input {name}: bad link"));
                let slot = a[1].as_u64().unwrap() as usize;
                let src_class = wf
                    .get(src)
                    .unwrap_or_else(|| panic!("node {id} links to missing {src}"))["class_type"]
                    .as_str()
                    .unwrap();
                assert!(
                    slot < output_types(src_class).unwrap().len(),
                    "node {id} input {name}: slot {slot} of {src_class}"
                );
                links += 1;
            }
        }
    }
    assert!(links >= 12);
    // No placeholder survives; typed values stay typed.
    let text = serde_json::to_string(&filled.workflow).unwrap();
    assert!(!text.contains("{{"), "{text}");
    let latent = wf
        .values()
        .find(|n| n["class_type"] == "EmptyLatentImage")
        .unwrap();
    assert_eq!(latent["inputs"]["width"], json!(2048));
    assert_eq!(latent["inputs"]["height"], json!(1024));
    let sampler = wf.values().find(|n| n["class_type"] == "KSampler").unwrap();
    assert_eq!(sampler["inputs"]["seed"], json!(42));
    assert_eq!(filled.inputs_of("seed").len(), 1);
    assert_eq!(filled.inputs_of("sheet").len(), 1);
    let (node, input) = &filled.inputs_of("sheet")[0];
    assert_eq!(wf[node]["class_type"], "LoadImage");
    assert_eq!(input, "image");
    let save = wf
        .values()
        .find(|n| n["class_type"] == "SaveImage")
        .unwrap();
    assert_eq!(save["inputs"]["filename_prefix"], json!("neft/x-prefix"));
}

#[test]
fn unknown_placeholder_names_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(template_path())
        .unwrap()
        .replace("{{steps}}", "{{stepz}}");
    let line = text.lines().position(|l| l.contains("{{stepz}}")).unwrap() + 1;
    let p = dir.path().join("bad.json");
    std::fs::write(&p, text).unwrap();
    let e = Template::load(&p).unwrap_err().to_string();
    assert!(
        e.contains("bad.json") && e.contains(&format!(":{line}:")) && e.contains("stepz"),
        "{e}"
    );
}

#[test]
fn missing_value_and_broken_links_are_errors() {
    let t = Template::load(&template_path()).unwrap();
    let mut v = values();
    v.remove("cfg");
    let e = t.fill(&v).unwrap_err().to_string();
    assert!(e.contains("cfg"), "{e}");

    let good = t.fill(&values()).unwrap().workflow;
    let mut bad = good.clone();
    bad["9"]["inputs"]["samples"] = json!(["99", 0]);
    let e = validate_workflow(&bad).unwrap_err().to_string();
    assert!(e.contains("99") && e.contains("does not exist"), "{e}");
    let mut bad = good.clone();
    bad["4"]["inputs"]["clip"] = json!(["1", 3]);
    let e = validate_workflow(&bad).unwrap_err().to_string();
    assert!(e.contains("3 output"), "{e}");
    let mut bad = good.clone();
    bad["8"]["inputs"]["model"] = json!(["1", 1]);
    let e = validate_workflow(&bad).unwrap_err().to_string();
    assert!(e.contains("expects MODEL"), "{e}");
    let mut bad = good;
    bad["8"]["inputs"]
        .as_object_mut()
        .unwrap()
        .remove("latent_image");
    assert!(validate_workflow(&bad)
        .unwrap_err()
        .to_string()
        .contains("latent_image"));
}
