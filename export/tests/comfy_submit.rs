//! The ComfyUI client against a local stand-in server speaking ComfyUI's endpoints.

#[path = "support/comfy_standin.rs"]
mod standin;

use export::comfy::client::{Client, ClientOptions, Outcome, MAX_IMAGES_PER_PROMPT};
use serde_json::{json, Value};
use standin::{Mode, StandIn};
use std::time::{Duration, Instant};

fn client(url: &str) -> Client {
    Client::new(url, &ClientOptions::default()).unwrap()
}

fn workflow(image: &str, seed: u64) -> Value {
    json!({
        "1": {"class_type": "CheckpointLoaderSimple", "inputs": {"ckpt_name": "ckpt.safetensors"}},
        "3": {"class_type": "LoadImage", "inputs": {"image": image}},
        "8": {"class_type": "KSampler", "inputs": {"seed": seed}},
        "10": {"class_type": "SaveImage", "inputs": {"filename_prefix": "neft/S5_walking_1_sheet_0000"}}
    })
}

fn png(dir: &std::path::Path) -> std::path::PathBuf {
    let p = dir.join("S5_walking_1_sheet_0000.png");
    let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
    bytes.extend((0..3000u32).map(|i| (i * 7 % 251) as u8));
    std::fs::write(&p, &bytes).unwrap();
    p
}

#[test]
fn upload_queue_wait_view() {
    let srv = StandIn::start(Mode::Http);
    srv.state.lock().unwrap().fail_seeds = vec![9];
    let dir = tempfile::tempdir().unwrap();
    let file = png(dir.path());
    let c = client(&srv.url);
    // Uploaded under the given name; a second upload replaces it.
    for _ in 0..2 {
        let name = c
            .upload_image(&file, "S5_walking_1_sheet_0000.png")
            .unwrap();
        assert_eq!(name, "S5_walking_1_sheet_0000.png");
    }
    {
        let s = srv.state.lock().unwrap();
        assert_eq!(s.inputs.len(), 1);
        assert_eq!(
            s.inputs["S5_walking_1_sheet_0000.png"],
            std::fs::read(&file).unwrap()
        );
    }
    let ok = c
        .queue_prompt(&workflow("S5_walking_1_sheet_0000.png", 7), "t")
        .unwrap();
    let bad = c
        .queue_prompt(&workflow("S5_walking_1_sheet_0000.png", 9), "t")
        .unwrap();
    // Running at first, then done.
    assert_eq!(c.history(&ok).unwrap(), None);
    let Some(Outcome::Success(images)) = c.history(&ok).unwrap() else {
        panic!("prompt {ok} did not succeed")
    };
    assert_eq!(images.len(), 1);
    assert_eq!(images[0].subfolder, "neft");
    assert_eq!(c.view(&images[0]).unwrap(), std::fs::read(&file).unwrap());
    assert_eq!(c.history(&bad).unwrap(), None);
    assert_eq!(
        c.history(&bad).unwrap(),
        Some(Outcome::Failed {
            node: "8".into(),
            node_type: "KSampler".into(),
            message: "torch.OutOfMemoryError: Allocation on device \\nThis error means you ran out of memory on your GPU.".into()
        })
    );
    let m = c.models().unwrap();
    assert!(m.controlnets.contains(&"depth.pth".to_string()));
    assert!(m.checkpoints.contains(&"ckpt.safetensors".to_string()));
}

#[test]
fn comfy_refusals_are_reported() {
    let srv = StandIn::start(Mode::Http);
    let e = client(&srv.url)
        .queue_prompt(&workflow("absent.png", 1), "c")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("HTTP 400")
            && e.contains("Value not in list")
            && e.contains("node 3 (LoadImage)")
            && e.contains("absent.png"),
        "{e}"
    );
}

#[test]
fn unreachable_server_is_a_clear_error() {
    // A port that was just free: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let e = client(&format!("http://127.0.0.1:{port}"))
        .models()
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("cannot reach the ComfyUI server") && e.contains(&port.to_string()),
        "{e}"
    );
}

#[test]
fn a_dripping_server_meets_the_request_deadline() {
    // One byte every 200 ms: without a deadline this reply takes days.
    let srv = StandIn::start(Mode::Drip(200));
    let opts = ClientOptions {
        request_timeout: Duration::from_millis(800),
        ..Default::default()
    };
    let t = Instant::now();
    let e = Client::new(&srv.url, &opts)
        .unwrap()
        .models()
        .unwrap_err()
        .to_string();
    assert!(e.contains("no complete reply within 0.8 s"), "{e}");
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());

    // The whole-submit deadline cuts a request short too, and then refuses new ones.
    let mut c = client(&srv.url);
    c.set_deadline(Duration::from_millis(600));
    let t = Instant::now();
    let e = c.models().unwrap_err().to_string();
    assert!(e.contains("no complete reply within"), "{e}");
    assert!(t.elapsed() < Duration::from_secs(5));
    let e = c.models().unwrap_err().to_string();
    assert!(e.contains("submit deadline"), "{e}");
}

#[test]
fn a_reply_above_the_cap_is_refused() {
    let srv = StandIn::start(Mode::Huge(3 << 20));
    let opts = ClientOptions {
        max_reply_bytes: 1 << 20,
        ..Default::default()
    };
    let e = Client::new(&srv.url, &opts)
        .unwrap()
        .history("x")
        .unwrap_err()
        .to_string();
    assert!(e.contains("larger than the cap of 1048576 bytes"), "{e}");
}

#[test]
fn https_with_a_self_made_certificate() {
    let srv = StandIn::start(Mode::Https);
    assert!(srv.url.starts_with("https://127.0.0.1:"));
    let dir = tempfile::tempdir().unwrap();
    // Not trusted by default: the public roots do not know it.
    let e = client(&srv.url).models().unwrap_err().to_string();
    assert!(
        e.to_lowercase().contains("certificate") || e.to_lowercase().contains("unknownissuer"),
        "{e}"
    );
    let ca = dir.path().join("ca.pem");
    std::fs::write(&ca, srv.cert_pem.as_ref().unwrap()).unwrap();
    let c = Client::new(
        &srv.url,
        &ClientOptions {
            ca_cert: Some(ca.clone()),
            ..Default::default()
        },
    )
    .unwrap();
    let file = png(dir.path());
    assert_eq!(
        c.upload_image(&file, "S5_walking_1_sheet_0000.png")
            .unwrap(),
        "S5_walking_1_sheet_0000.png"
    );
    let id = c
        .queue_prompt(&workflow("S5_walking_1_sheet_0000.png", 1), "c")
        .unwrap();
    assert_eq!(c.history(&id).unwrap(), None);
    assert!(matches!(c.history(&id).unwrap(), Some(Outcome::Success(_))));
    // A file that is no certificate is a clear error.
    std::fs::write(&ca, "not a certificate").unwrap();
    let e = Client::new(
        &srv.url,
        &ClientOptions {
            ca_cert: Some(ca),
            ..Default::default()
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("ca.pem") && e.contains("certificate"), "{e}");
}

#[test]
fn upload_names_are_one_file_name() {
    let srv = StandIn::start(Mode::Http);
    let dir = tempfile::tempdir().unwrap();
    let file = png(dir.path());
    for bad in ["../x.png", "a/b.png", "", ".."] {
        let e = client(&srv.url).upload_image(&file, bad).unwrap_err();
        assert!(e.to_string().contains("one file name"), "{e}");
    }
    assert!(srv.state.lock().unwrap().inputs.is_empty());
}

#[test]
fn server_text_is_printed_with_control_characters_escaped() {
    let srv = StandIn::start(Mode::Http);
    {
        let mut s = srv.state.lock().unwrap();
        s.fail_seeds = vec![9];
        s.error_text = Some("\u{1b}[2J\u{1b}]0;owned\u{7}bad\rS5 done".into());
    }
    let dir = tempfile::tempdir().unwrap();
    let c = client(&srv.url);
    c.upload_image(&png(dir.path()), "S5_walking_1_sheet_0000.png")
        .unwrap();
    let id = c
        .queue_prompt(&workflow("S5_walking_1_sheet_0000.png", 9), "t")
        .unwrap();
    let _ = c.history(&id).unwrap();
    let Some(Outcome::Failed { message, .. }) = c.history(&id).unwrap() else {
        panic!()
    };
    assert!(!message.chars().any(char::is_control), "{message:?}");
    assert!(
        message.contains("\\u{1b}[2J\\u{1b}]0;owned\\u{7}bad\\rS5 done"),
        "{message}"
    );
    // A refusal quoting a name with control characters.
    let e = c
        .queue_prompt(&workflow("\u{1b}[31mred\u{7}.png", 1), "t")
        .unwrap_err()
        .to_string();
    assert!(
        !e.chars().any(char::is_control) && e.contains("\\u{1b}[31mred"),
        "{e:?}"
    );
}

#[test]
fn thousands_of_outputs_and_undecodable_images_are_refused() {
    let srv = StandIn::start(Mode::Http);
    let dir = tempfile::tempdir().unwrap();
    let c = client(&srv.url);
    // A real PNG, so that the genuine output decodes.
    let sheet = dir.path().join("s.png");
    image::RgbImage::new(4, 4).save(&sheet).unwrap();
    c.upload_image(&sheet, "s.png").unwrap();
    srv.state.lock().unwrap().images_per_prompt = 3000;
    let id = c.queue_prompt(&workflow("s.png", 1), "t").unwrap();
    let _ = c.history(&id);
    let e = format!("{:#}", c.history(&id).unwrap_err());
    assert!(
        e.contains(&format!("more than {MAX_IMAGES_PER_PROMPT} output images")),
        "{e}"
    );
    srv.state.lock().unwrap().images_per_prompt = 1;
    let id = c.queue_prompt(&workflow("s.png", 2), "t").unwrap();
    let _ = c.history(&id);
    let Some(Outcome::Success(images)) = c.history(&id).unwrap() else {
        panic!()
    };
    let bytes = c.view(&images[0]).unwrap();
    export::comfy::client::check_png(&bytes, &images[0]).unwrap();
    // Only the signature, or a cut file: not an image.
    for body in [
        b"\x89PNG\r\n\x1a\n".to_vec(),
        bytes[..bytes.len() - 8].to_vec(),
    ] {
        srv.state.lock().unwrap().view_body = Some(body);
        let b = c.view(&images[0]).unwrap();
        let e = export::comfy::client::check_png(&b, &images[0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not decode as a PNG image"), "{e}");
    }
}

#[cfg(unix)]
#[test]
fn special_and_huge_ca_cert_files_are_refused_before_reading() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("ca.fifo");
    assert!(std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let big = dir.path().join("big.pem");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(export::comfy::MAX_CA_CERT_BYTES + 1)
        .unwrap();
    for (p, want) in [
        (std::path::PathBuf::from("/dev/zero"), "not a regular file"),
        (fifo, "not a regular file"),
        (big.clone(), "more than the 4096 KiB accepted"),
    ] {
        let e = Client::new(
            "http://127.0.0.1:9",
            &ClientOptions {
                ca_cert: Some(p.clone()),
                ..Default::default()
            },
        )
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains(&p.display().to_string()) && e.contains(want),
            "{e}"
        );
    }
}
