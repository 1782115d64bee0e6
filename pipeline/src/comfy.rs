//! `neft comfy submit`: queue the workflows of a sheets folder on a ComfyUI server,
//! one prompt per sheet and seed, and report ComfyUI's prompt ids (or its error).

use anyhow::{Context, Result};
use export::comfy::{set_input, validate_workflow, Server};
use serde_json::{json, Value};
use std::path::PathBuf;

#[derive(clap::Subcommand, Clone, Debug)]
pub enum ComfyCommand {
    /// Upload every sheet and queue its workflow once per seed.
    Submit(SubmitArgs),
}

#[derive(clap::Args, Clone, Debug)]
pub struct SubmitArgs {
    /// The ComfyUI server, e.g. http://127.0.0.1:8188
    #[arg(long)]
    pub server: String,
    /// A sheets folder (from `neft sheets`).
    #[arg(long, default_value = "sheets")]
    pub dir: PathBuf,
    /// Do not upload the sheets (they are already in ComfyUI's input folder).
    #[arg(long)]
    pub no_upload: bool,
    /// ComfyUI client id (default: neft-<process id>).
    #[arg(long)]
    pub client_id: Option<String>,
}

pub fn run(c: &ComfyCommand) -> Result<()> {
    match c {
        ComfyCommand::Submit(a) => {
            let results = submit(a)?;
            for r in &results {
                println!(
                    "{} sheet {} seed {}: prompt {}",
                    r["sequence"].as_str().unwrap_or("?"),
                    r["index"],
                    r["seed"],
                    r["prompt_id"].as_str().unwrap_or("?")
                );
            }
            eprintln!("queued {} prompt(s) on {}", results.len(), a.server);
            Ok(())
        }
    }
}

fn field<'a>(v: &'a Value, key: &str, file: &std::path::Path) -> Result<&'a Value> {
    v.get(key)
        .with_context(|| format!("{}: field {key:?} missing", file.display()))
}

/// Submit every sheet of `a.dir`; returns one record per queued prompt.
pub fn submit(a: &SubmitArgs) -> Result<Vec<Value>> {
    let server = Server::parse(&a.server)?;
    let (manifest_path, manifest) =
        crate::sheets::read_manifest(&a.dir, "no sheets manifest (run `neft sheets` first)")?;
    let sheets = field(&manifest, "sheets", &manifest_path)?
        .as_array()
        .with_context(|| format!("{}: \"sheets\" is not a list", manifest_path.display()))?;
    anyhow::ensure!(
        !sheets.is_empty(),
        "{}: no sheets to submit",
        manifest_path.display()
    );
    let client_id = a
        .client_id
        .clone()
        .unwrap_or_else(|| format!("neft-{}", std::process::id()));
    let mut out = Vec::new();
    for s in sheets {
        let rel = field(s, "json", &manifest_path)?
            .as_str()
            .with_context(|| {
                format!(
                    "{}: sheet entry without a json path",
                    manifest_path.display()
                )
            })?;
        let info_path = a.dir.join(rel);
        let info: Value = serde_json::from_str(
            &std::fs::read_to_string(&info_path)
                .with_context(|| format!("reading {}", info_path.display()))?,
        )
        .with_context(|| format!("{}: not valid JSON", info_path.display()))?;
        let base = info_path.parent().unwrap_or(&a.dir).to_path_buf();
        let wf_path = base.join(
            field(&info, "workflow", &info_path)?
                .as_str()
                .with_context(|| {
                    format!("{}: \"workflow\" is not a file name", info_path.display())
                })?,
        );
        let mut workflow: Value = serde_json::from_str(
            &std::fs::read_to_string(&wf_path)
                .with_context(|| format!("reading {}", wf_path.display()))?,
        )
        .with_context(|| format!("{}: not valid JSON", wf_path.display()))?;
        validate_workflow(&workflow)
            .with_context(|| format!("{}: invalid workflow", wf_path.display()))?;
        let pairs = |key: &str| -> Result<Vec<(String, String)>> {
            serde_json::from_value(field(&info, key, &info_path)?.clone()).with_context(|| {
                format!(
                    "{}: field {key:?} is not a list of [node, input]",
                    info_path.display()
                )
            })
        };
        if !a.no_upload {
            let png = base.join(field(&info, "sheet", &info_path)?.as_str().with_context(
                || format!("{}: \"sheet\" is not a file name", info_path.display()),
            )?);
            // Uploaded under a name unique across sequences, which the workflow then loads.
            let upload = info
                .get("upload_name")
                .and_then(Value::as_str)
                .map(|n| png.with_file_name(n));
            let tmp;
            let file = match upload {
                Some(u) if u != png => {
                    tmp = std::env::temp_dir().join(format!(
                        "neft-{}-{}",
                        std::process::id(),
                        u.file_name().unwrap().to_string_lossy()
                    ));
                    std::fs::copy(&png, &tmp)
                        .with_context(|| format!("reading {}", png.display()))?;
                    tmp.clone()
                }
                _ => png.clone(),
            };
            let name = server.upload_image(&file);
            if file != png {
                let _ = std::fs::remove_file(&file);
            }
            let name = name?;
            for (node, input) in pairs("image_inputs")? {
                set_input(&mut workflow, &node, &input, json!(name))?;
            }
        }
        let seeds: Vec<u64> = serde_json::from_value(field(&info, "seeds", &info_path)?.clone())
            .with_context(|| {
                format!(
                    "{}: \"seeds\" is not a list of integers",
                    info_path.display()
                )
            })?;
        let seed_inputs = pairs("seed_inputs")?;
        for seed in seeds {
            for (node, input) in &seed_inputs {
                set_input(&mut workflow, node, input, json!(seed))?;
            }
            let id = server
                .queue_prompt(&workflow, &client_id)
                .with_context(|| format!("submitting {} with seed {seed}", wf_path.display()))?;
            out.push(json!({
                "sequence": info.get("sequence"),
                "index": info.get("index"),
                "seed": seed,
                "prompt_id": id,
            }));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    //! The render → sheets → submit chain on a small generated sequence.
    use super::*;
    use crate::render::{self, Engine, RenderArgs};
    use crate::sheets::{self, SheetsArgs};
    use retime::dataset::SequenceId;
    use std::io::{Read, Write};
    use std::net::TcpListener;
    use std::path::Path;

    fn data_dir(dir: &Path, frames: usize) -> PathBuf {
        let id = SequenceId::new(5, "walking", 1);
        let opts = retime::synth::SynthOptions {
            min_frames: 400,
            max_frames: 400,
            ..Default::default()
        };
        let mut motion = retime::synth::generate_sequence(&id, &opts).motion;
        motion.frames.truncate(frames);
        let data = dir.join("data");
        retime::format::write_motion(&id.path_in(&data), &motion).unwrap();
        data
    }

    fn render_args(data: &Path, out: &Path, frames: &str) -> RenderArgs {
        RenderArgs {
            input: None,
            data: Some(data.to_path_buf()),
            sequence: vec!["S5/walking_1".into()],
            out: out.to_path_buf(),
            engine: Engine::Builtin,
            size: 48,
            frames: Some(frames.into()),
            keep_root: false,
            threads: 2,
            artist: Default::default(),
        }
    }

    fn sheets_args(render: &Path, out: &Path) -> SheetsArgs {
        SheetsArgs {
            render: render.to_path_buf(),
            out: out.to_path_buf(),
            k: 4,
            selection: Default::default(),
            template: None,
            seeds: vec![7, 8],
            checkpoint: "ckpt.safetensors".into(),
            controlnet: "depth.pth".into(),
            strength: 1.0,
            steps: 20,
            cfg: 7.0,
            positive: "person walking forward, side view, consistent lighting".into(),
            negative: "bad".into(),
        }
    }

    #[test]
    fn render_sheets_submit() {
        let tmp = tempfile::tempdir().unwrap();
        let data = data_dir(tmp.path(), 60);
        let rdir = tmp.path().join("render");
        render::run(&render_args(&data, &rdir, "0..9")).unwrap();
        let frame = rdir.join("S5/walking_1/gt/frame_0003.png");
        assert!(frame.is_file());
        // A rerun renders only what is missing.
        std::fs::remove_file(&frame).unwrap();
        let before = std::fs::metadata(rdir.join("S5/walking_1/gt/frame_0000.png"))
            .unwrap()
            .modified()
            .unwrap();
        render::run(&render_args(&data, &rdir, "0..9")).unwrap();
        assert!(frame.is_file());
        let after = std::fs::metadata(rdir.join("S5/walking_1/gt/frame_0000.png"))
            .unwrap()
            .modified()
            .unwrap();
        assert_eq!(before, after, "an existing frame was rendered again");

        let sdir = tmp.path().join("sheets");
        sheets::run(&sheets_args(&rdir, &sdir)).unwrap();
        // 9 frames, K = 4: two complete windows.
        let info: Value = serde_json::from_str(
            &std::fs::read_to_string(sdir.join("S5/walking_1/sheet_0001.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(info["frames"], json!([4, 5, 6, 7]));
        assert_eq!(info["rows"], json!(["gt"]));
        assert!(!sdir.join("S5/walking_1/sheet_0002.json").exists());
        let img = export::render::DepthImage::read_png(&sdir.join("S5/walking_1/sheet_0000.png"))
            .unwrap();
        assert_eq!((img.width, img.height), (192, 64));

        // Submit against a local server that checks each request.
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let server = std::thread::spawn(move || {
            let mut seen = Vec::new();
            for n in 0..6 {
                let (mut s, _) = listener.accept().unwrap();
                let mut buf = Vec::new();
                let mut tmp = [0u8; 65536];
                let (head, body) = loop {
                    let k = s.read(&mut tmp).unwrap();
                    buf.extend_from_slice(&tmp[..k]);
                    if let Some(p) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
                        let head = String::from_utf8_lossy(&buf[..p]).into_owned();
                        let len: usize = head
                            .lines()
                            .find_map(|l| {
                                l.to_ascii_lowercase()
                                    .strip_prefix("content-length:")
                                    .map(|v| v.trim().parse().unwrap())
                            })
                            .unwrap();
                        while buf.len() < p + 4 + len {
                            let k = s.read(&mut tmp).unwrap();
                            buf.extend_from_slice(&tmp[..k]);
                        }
                        break (head, buf[p + 4..p + 4 + len].to_vec());
                    }
                };
                let reply = if head.starts_with("POST /upload/image") {
                    json!({"name": format!("up{n}.png"), "subfolder": "", "type": "input"})
                } else {
                    assert!(head.starts_with("POST /prompt"), "{head}");
                    let v: Value = serde_json::from_slice(&body).unwrap();
                    validate_workflow(&v["prompt"]).unwrap();
                    let wf = v["prompt"].as_object().unwrap();
                    let seed = wf.values().find(|n| n["class_type"] == "KSampler").unwrap()
                        ["inputs"]["seed"]
                        .clone();
                    let image = wf
                        .values()
                        .find(|n| n["class_type"] == "LoadImage")
                        .unwrap()["inputs"]["image"]
                        .clone();
                    seen.push((seed, image));
                    json!({"prompt_id": format!("p{n}"), "number": n, "node_errors": {}})
                };
                let text = reply.to_string();
                write!(
                    s,
                    "HTTP/1.1 200 OK\r\nContent-Length: {}\r\n\r\n{text}",
                    text.len()
                )
                .unwrap();
            }
            seen
        });
        let out = submit(&SubmitArgs {
            server: url,
            dir: sdir.clone(),
            no_upload: false,
            client_id: Some("t".into()),
        })
        .unwrap();
        let seen = server.join().unwrap();
        // Two sheets × (one upload + two seeds).
        assert_eq!(out.len(), 4);
        assert_eq!(
            out.iter()
                .map(|r| r["prompt_id"].as_str().unwrap())
                .collect::<Vec<_>>(),
            ["p1", "p2", "p4", "p5"]
        );
        assert_eq!(
            seen,
            vec![
                (json!(7), json!("up0.png")),
                (json!(8), json!("up0.png")),
                (json!(7), json!("up3.png")),
                (json!(8), json!("up3.png"))
            ]
        );

        // Unreachable server.
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let e = submit(&SubmitArgs {
            server: format!("http://127.0.0.1:{port}"),
            dir: sdir.clone(),
            no_upload: true,
            client_id: None,
        })
        .unwrap_err();
        assert!(
            format!("{e:#}").contains("cannot reach the ComfyUI server"),
            "{e:#}"
        );

        // A frame the render manifest lists but is gone: a clear error, no output.
        std::fs::remove_file(rdir.join("S5/walking_1/gt/frame_0005.png")).unwrap();
        let sdir2 = tmp.path().join("sheets2");
        let e = sheets::run(&sheets_args(&rdir, &sdir2)).unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("frame_0005.png") && msg.contains("missing"),
            "{msg}"
        );
        assert!(!sdir2.exists(), "partial sheets output left behind");
    }

    #[test]
    fn bad_render_input_is_a_clear_error() {
        let tmp = tempfile::tempdir().unwrap();
        let data = data_dir(tmp.path(), 0);
        let e = render::run(&render_args(&data, &tmp.path().join("r"), "0..4")).unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("walking_1.txt") && msg.contains("empty"),
            "{msg}"
        );
        let data = data_dir(tmp.path(), 20);
        let e = render::run(&render_args(&data, &tmp.path().join("r"), "0..40")).unwrap_err();
        assert!(format!("{e:#}").contains("only 10 frames"), "{e:#}");
        let e = sheets::run(&sheets_args(
            &tmp.path().join("nothing"),
            &tmp.path().join("s"),
        ))
        .unwrap_err();
        assert!(format!("{e:#}").contains("manifest.json"), "{e:#}");
    }
}
