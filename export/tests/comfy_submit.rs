//! The ComfyUI client against a local HTTP server that checks the requests.

use export::comfy::Server;
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::net::TcpListener;

/// Read one HTTP request: (request line, headers, body).
fn read_request(s: &mut std::net::TcpStream) -> (String, String, Vec<u8>) {
    let mut buf = Vec::new();
    let mut tmp = [0u8; 4096];
    let head_end = loop {
        let n = s.read(&mut tmp).unwrap();
        assert!(n > 0, "connection closed before the headers ended");
        buf.extend_from_slice(&tmp[..n]);
        if let Some(p) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break p;
        }
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).into_owned();
    let len: usize = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-length:")
                .map(|v| v.trim().parse().unwrap())
        })
        .expect("a Content-Length header");
    let mut body = buf[head_end + 4..].to_vec();
    while body.len() < len {
        let n = s.read(&mut tmp).unwrap();
        assert!(n > 0);
        body.extend_from_slice(&tmp[..n]);
    }
    let line = head.lines().next().unwrap().to_string();
    (line, head, body)
}

/// Serve `n` requests with `handler`, which checks each and returns (status, body).
fn serve(
    n: usize,
    handler: impl Fn(&str, &str, &[u8]) -> (u16, String) + Send + 'static,
) -> (String, std::thread::JoinHandle<()>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let h = std::thread::spawn(move || {
        for _ in 0..n {
            let (mut s, _) = listener.accept().unwrap();
            let (line, head, body) = read_request(&mut s);
            let (status, reply) = handler(&line, &head, &body);
            write!(s, "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{reply}", reply.len()).unwrap();
        }
    });
    (url, h)
}

fn workflow() -> Value {
    json!({"1": {"class_type": "CheckpointLoaderSimple", "inputs": {"ckpt_name": "m.safetensors"}}})
}

#[test]
fn queue_prompt_posts_the_api_format() {
    let (url, h) = serve(1, |line, head, body| {
        assert_eq!(line, "POST /prompt HTTP/1.0");
        assert!(head
            .to_ascii_lowercase()
            .contains("content-type: application/json"));
        let v: Value = serde_json::from_slice(body).unwrap();
        assert_eq!(v["client_id"], "neft-test");
        assert_eq!(v["prompt"]["1"]["class_type"], "CheckpointLoaderSimple");
        (
            200,
            json!({"prompt_id": "5b0d-42", "number": 3, "node_errors": {}}).to_string(),
        )
    });
    let id = Server::parse(&url)
        .unwrap()
        .queue_prompt(&workflow(), "neft-test")
        .unwrap();
    assert_eq!(id, "5b0d-42");
    h.join().unwrap();
}

#[test]
fn comfy_errors_are_reported() {
    let (url, h) = serve(1, |_, _, _| {
        let reply = json!({
            "error": {"type": "prompt_outputs_failed_validation", "message": "Prompt outputs failed validation", "details": ""},
            "node_errors": {"1": {"class_type": "CheckpointLoaderSimple",
                "errors": [{"message": "Value not in list", "details": "ckpt_name: 'm.safetensors' not in []"}]}}
        });
        (400, reply.to_string())
    });
    let e = Server::parse(&url)
        .unwrap()
        .queue_prompt(&workflow(), "c")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("HTTP 400") && e.contains("Value not in list") && e.contains("ckpt_name"),
        "{e}"
    );
    h.join().unwrap();
}

#[test]
fn upload_sends_the_image_as_multipart() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("S5_walking_1_sheet_0000.png");
    let bytes: Vec<u8> = (0..3000u32).map(|i| (i * 7 % 251) as u8).collect();
    std::fs::write(&png, &bytes).unwrap();
    let expect = bytes.clone();
    let (url, h) = serve(1, move |line, head, body| {
        assert_eq!(line, "POST /upload/image HTTP/1.0");
        let boundary = head
            .lines()
            .find_map(|l| l.split_once("boundary=").map(|(_, b)| b.trim().to_string()))
            .expect("a multipart boundary");
        let text = String::from_utf8_lossy(body);
        assert!(text.contains("name=\"image\"; filename=\"S5_walking_1_sheet_0000.png\""));
        assert!(text.contains(&format!("--{boundary}--")));
        assert!(
            body.windows(expect.len()).any(|w| w == expect.as_slice()),
            "the file bytes are not in the body"
        );
        (
            200,
            json!({"name": "S5_walking_1_sheet_0000.png", "subfolder": "", "type": "input"})
                .to_string(),
        )
    });
    let name = Server::parse(&url).unwrap().upload_image(&png).unwrap();
    assert_eq!(name, "S5_walking_1_sheet_0000.png");
    h.join().unwrap();
}

#[test]
fn unreachable_server_is_a_clear_error() {
    // A port that was just free: nothing listens there.
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let e = Server::parse(&format!("http://127.0.0.1:{port}"))
        .unwrap()
        .queue_prompt(&workflow(), "c")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("cannot reach the ComfyUI server") && e.contains(&port.to_string()),
        "{e}"
    );
}
