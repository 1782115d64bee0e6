//! The ComfyUI template: placeholders, filling, the structure of the result, and
//! its check against a server's own `/object_info` (the stand-in's, shaped as
//! ComfyUI's).

#[path = "support/comfy_standin.rs"]
mod standin;

use export::comfy::{
    check_against_server, validate_workflow, Client, ClientOptions, Template, PLACEHOLDERS,
};
use serde_json::{json, Value};
use standin::{Mode, StandIn};
use std::collections::BTreeMap;
use std::path::Path;

/// A stand-in's `/object_info`, and the stand-in (kept alive).
fn server_info() -> (StandIn, Value) {
    let srv = StandIn::start(Mode::Http);
    let info = Client::new(&srv.url, &ClientOptions::default())
        .unwrap()
        .object_info()
        .unwrap();
    (srv, info)
}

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
    let (_srv, info) = server_info();
    check_against_server(&filled.workflow, &info).unwrap();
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
                    slot < info[src_class]["output"].as_array().unwrap().len(),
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
    // Slots, link types and required inputs are the server's to say.
    let (_srv, info) = server_info();
    let mut bad = good.clone();
    bad["4"]["inputs"]["clip"] = json!(["1", 3]);
    validate_workflow(&bad).unwrap();
    let e = check_against_server(&bad, &info).unwrap_err().to_string();
    assert!(e.contains("3 output"), "{e}");
    let mut bad = good.clone();
    bad["8"]["inputs"]["model"] = json!(["1", 1]);
    let e = check_against_server(&bad, &info).unwrap_err().to_string();
    assert!(e.contains("expects MODEL"), "{e}");
    let mut bad = good;
    bad["8"]["inputs"]
        .as_object_mut()
        .unwrap()
        .remove("latent_image");
    assert!(check_against_server(&bad, &info)
        .unwrap_err()
        .to_string()
        .contains("latent_image"));
}

/// The shipped template with an upscaler (a node type of ComfyUI's) and a custom
/// node between the decoder and the saver.
fn with_extra_nodes(dir: &Path, custom: &str) -> std::path::PathBuf {
    let mut v: Value =
        serde_json::from_str(&std::fs::read_to_string(template_path()).unwrap()).unwrap();
    v["20"] = json!({"class_type": "ImageScaleBy", "inputs": {"image": ["9", 0], "upscale_method": "bilinear", "scale_by": 2.0}});
    v["21"] = json!({"class_type": custom, "inputs": {"image": ["20", 0], "upscale_method": "bilinear",
        "scale_by": 1.0, "weight": 0.8}});
    v["10"]["inputs"]["images"] = json!(["21", 0]);
    let p = dir.join("mine.json");
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    p
}

#[test]
fn any_node_type_passes_offline_and_the_server_names_what_it_lacks() {
    let dir = tempfile::tempdir().unwrap();
    let t = Template::load(&with_extra_nodes(dir.path(), "IPAdapterAdvanced")).unwrap();
    let wf = t.fill(&values()).unwrap().workflow;
    let (srv, info) = server_info();
    let e = check_against_server(&wf, &info).unwrap_err().to_string();
    assert!(
        e.contains("no node type \"IPAdapterAdvanced\"") && !e.contains("ImageScaleBy"),
        "{e}"
    );
    // With a node type the server has, it passes; without the upscaler, it is named.
    let t = Template::load(&with_extra_nodes(dir.path(), "ImageScaleBy")).unwrap();
    let wf = t.fill(&values()).unwrap().workflow;
    check_against_server(&wf, &info).unwrap();
    srv.state.lock().unwrap().missing_classes = vec!["ImageScaleBy".into()];
    let info = Client::new(&srv.url, &ClientOptions::default())
        .unwrap()
        .object_info()
        .unwrap();
    let e = check_against_server(&wf, &info).unwrap_err().to_string();
    assert!(e.contains("no node type \"ImageScaleBy\""), "{e}");
}

#[test]
fn seed_or_sheet_only_inside_a_string_is_refused_where_written() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(template_path()).unwrap();
    for (from, to, name, at) in [
        (
            "\"seed\": \"{{seed}}\"",
            "\"seed\": \"seed {{seed}}\"",
            "seed",
            "8.inputs.seed",
        ),
        (
            "\"image\": \"{{sheet}}\"",
            "\"image\": \"sheets/{{sheet}}\"",
            "sheet",
            "3.inputs.image",
        ),
    ] {
        assert!(text.contains(from));
        let bad = text.replace(from, to);
        let line = bad.lines().position(|l| l.contains(to)).unwrap() + 1;
        let p = dir.path().join("inside.json");
        std::fs::write(&p, &bad).unwrap();
        let e = Template::load(&p).unwrap_err().to_string();
        assert!(
            e.contains(&format!("inside.json:{line}:"))
                && e.contains(&format!(
                    "{{{{{name}}}}} appears only inside a longer string"
                ))
                && e.contains(at),
            "{e}"
        );
    }
}

#[test]
fn user_text_is_substituted_once() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(template_path()).unwrap().replace(
        "\"{{positive}}\"",
        "\"masterpiece, {{positive}} | {{negative}}\"",
    );
    let p = dir.path().join("t.json");
    std::fs::write(&p, text).unwrap();
    let t = Template::load(&p).unwrap();
    let mut v = values();
    v.insert("positive".into(), json!("walk {{negative}} {{seed}}"));
    v.insert("negative".into(), json!("blurry"));
    let wf = t.fill(&v).unwrap().workflow;
    assert_eq!(
        wf["4"]["inputs"]["text"],
        "masterpiece, walk {{negative}} {{seed}} | blurry"
    );
    // As a whole value too.
    let t = Template::load(&template_path()).unwrap();
    let wf = t.fill(&v).unwrap().workflow;
    assert_eq!(wf["4"]["inputs"]["text"], "walk {{negative}} {{seed}}");
}

#[cfg(unix)]
#[test]
fn special_and_huge_template_files_are_refused_before_reading() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("fifo.json");
    assert!(std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let big = dir.path().join("big.json");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(export::comfy::MAX_WORKFLOW_BYTES + 1)
        .unwrap();
    let t = std::time::Instant::now();
    for (p, want) in [
        (Path::new("/dev/zero"), "not a regular file"),
        (fifo.as_path(), "not a regular file"),
        (big.as_path(), "more than the 16384 KiB accepted"),
    ] {
        let e = Template::load(p).unwrap_err().to_string();
        assert!(
            e.contains(&p.display().to_string()) && e.contains(want),
            "{e}"
        );
    }
    assert!(t.elapsed() < std::time::Duration::from_secs(5));
}

/// The workflow template reader: the shipped template mutated 10,000 times
/// (bytes flipped, inserted, deleted, truncation, huge and non-finite numbers).
/// None may panic; an error names the file; an accepted template fills into a
/// workflow that passes the structural check, with no placeholder left in it.
#[test]
fn mutated_templates_never_panic() {
    let base = std::fs::read(template_path()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.json");
    let (mut loaded, mut filled, mut rejected) = (0, 0, 0);
    for (k, m) in testkit::mutations(&base, 10_000, 17)
        .into_iter()
        .enumerate()
    {
        std::fs::write(&path, &m).unwrap();
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            match Template::load(&path) {
                Ok(t) => match t.fill(&values()) {
                    Ok(f) => {
                        validate_workflow(&f.workflow).unwrap();
                        let text = f.workflow.to_string();
                        for p in PLACEHOLDERS {
                            assert!(
                                !text.contains(&format!("{{{{{p}}}}}")),
                                "{p} left in {text}"
                            );
                        }
                        (1, 1)
                    }
                    Err(e) => {
                        assert!(e.to_string().contains("t.json"), "{e}");
                        (1, 0)
                    }
                },
                Err(e) => {
                    assert!(format!("{e:#}").contains("t.json"), "{e:#}");
                    (0, 0)
                }
            }
        }));
        match r {
            Ok((l, f)) => {
                loaded += l;
                filled += f;
                rejected += 1 - l;
            }
            Err(_) => panic!("case {k} panicked on {:?}", String::from_utf8_lossy(&m)),
        }
    }
    assert!(
        filled > 100 && rejected > 1000 && loaded > filled,
        "{loaded} loaded, {filled} filled, {rejected} rejected"
    );
}
