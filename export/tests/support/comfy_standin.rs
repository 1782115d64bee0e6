//! A local stand-in for a ComfyUI server, for tests: it speaks ComfyUI's endpoints
//! with the reply shapes of its `server.py` and `execution.py`:
//! - `POST /upload/image` (multipart: `image`, `overwrite`, `type`) →
//!   `{"name", "subfolder", "type"}`; without `overwrite=true` an existing name
//!   gets ` (1)` added, as ComfyUI does;
//! - `POST /prompt` → `{"prompt_id", "number", "node_errors": {}}`, or HTTP 400
//!   `{"error": {"type", "message", "details", "extra_info"}, "node_errors": {…}}`
//!   when a `LoadImage` names a file it does not have or a model is not in its list;
//! - `GET /history/<id>` → `{}` while the prompt runs, then `{id: {"prompt", "outputs":
//!   {node: {"images": [{filename, subfolder, type}]}}, "status": {"status_str",
//!   "completed", "messages": [["execution_start", …], ["execution_error", {node_id,
//!   node_type, exception_message, exception_type, …}]]}, "meta"}}`;
//! - `GET /view?filename=&subfolder=&type=`, `GET /object_info[/<class>]` (the node
//!   types of the shipped templates and `ImageScaleBy`, with ComfyUI's input and
//!   output specs);
//! - `GET /prompt` → `{"exec_info": {"queue_remaining": N}}`;
//! - `GET /ws?clientId=` → a WebSocket (tungstenite's framing) carrying ComfyUI's
//!   `status`, `execution_start`, `executing`, `progress`, `executed`,
//!   `execution_success` / `execution_error` messages to the client that queued
//!   the prompt.
//!
//! With `work_ms` 0 a prompt is finished as it is queued; otherwise one worker runs
//! the queue in order, `work_ms` per prompt (like one GPU). A prompt whose KSampler
//! seed is in `fail_seeds` fails in execution at the KSampler; the "generated"
//! image of the others is the loaded sheet itself (a PNG). `down` makes it stop
//! answering (every connection closed at once, the queue stopped), as a server
//! that went away. Optional https with a certificate made for 127.0.0.1 by rcgen.
#![allow(dead_code)]

use serde_json::{json, Value};
use std::collections::{BTreeMap, VecDeque};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What the stand-in holds and saw.
#[derive(Default)]
pub struct State {
    /// ComfyUI's input folder: name → bytes.
    pub inputs: BTreeMap<String, Vec<u8>>,
    /// ComfyUI's output folder: (subfolder, filename) → bytes.
    pub outputs: BTreeMap<(String, String), Vec<u8>>,
    /// Every prompt queued: (id, workflow).
    pub prompts: Vec<(String, Value)>,
    /// Finished prompts' history entries, and how often each was asked about.
    pub history: BTreeMap<String, Value>,
    pub polls: BTreeMap<String, u32>,
    pub checkpoints: Vec<String>,
    pub controlnets: Vec<String>,
    pub fail_seeds: Vec<u64>,
    /// Output image names to report instead of the real ones (an unsafe server).
    pub fake_output_name: Option<(String, String)>,
    /// Every request line.
    pub requests: Vec<String>,
    /// Time one prompt takes (0: finished as it is queued) and its progress steps.
    pub work_ms: u64,
    pub steps: u64,
    /// Whether the first `/history` question about a prompt finds it running.
    pub first_poll_empty: bool,
    /// Stop answering: a server that went away.
    pub down: bool,
    /// What `GET /prompt` says the queue is (a lying server), instead of the truth.
    pub queue_lie: Option<Value>,
    /// Send progress and end messages for prompts it never had, and a progress
    /// beyond its max, before each real event.
    pub bogus_events: bool,
    /// Close each WebSocket after this many messages; refuse the WebSocket.
    pub ws_close_after: Option<usize>,
    pub ws_refuse: bool,
    /// Node types left out of `/object_info`.
    pub missing_classes: Vec<String>,
    /// Prompts that ran to the end: (prompt id, seed, loaded image).
    pub executed: Vec<(String, u64, String)>,
    /// Output images listed per prompt (the same file each time).
    pub images_per_prompt: usize,
    /// The `/view` body instead of the file (a broken image).
    pub view_body: Option<Vec<u8>>,
    /// The exception message of a failing prompt instead of the usual one.
    pub error_text: Option<String>,
    ws_clients: Vec<(String, Sender<String>)>,
    queue: VecDeque<Queued>,
    running: usize,
    counter: u64,
}

/// A prompt waiting for the worker.
struct Queued {
    id: String,
    number: u64,
    wf: Value,
    client_id: Value,
    seed: Option<u64>,
    image: Option<String>,
    prefix: String,
}

pub struct StandIn {
    pub url: String,
    pub state: Arc<Mutex<State>>,
    /// PEM of the certificate (https only).
    pub cert_pem: Option<String>,
}

pub enum Mode {
    Http,
    Https,
    /// Accept, then send a valid header and one body byte every `ms`.
    Drip(u64),
    /// Every reply has a body of this many bytes.
    Huge(usize),
}

impl StandIn {
    pub fn start(mode: Mode) -> StandIn {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let state = Arc::new(Mutex::new(State {
            checkpoints: vec![
                "v1-5-pruned-emaonly.safetensors".into(),
                "ckpt.safetensors".into(),
            ],
            controlnets: vec!["depth.pth".into(), "control_v11f1p_sd15_depth.pth".into()],
            steps: 4,
            first_poll_empty: true,
            images_per_prompt: 1,
            ..Default::default()
        }));
        {
            let st = state.clone();
            std::thread::spawn(move || worker(&st));
        }
        let mut cert_pem = None;
        let tls = match mode {
            Mode::Https => {
                let ck = rcgen::generate_simple_self_signed(vec![
                    "127.0.0.1".to_string(),
                    "localhost".to_string(),
                ])
                .unwrap();
                cert_pem = Some(ck.cert.pem());
                let key =
                    rustls::pki_types::PrivateKeyDer::Pkcs8(ck.key_pair.serialize_der().into());
                #[allow(deprecated)]
                let provider = Arc::new(rustls::crypto::ring::default_provider());
                let cfg = rustls::ServerConfig::builder_with_provider(provider)
                    .with_safe_default_protocol_versions()
                    .unwrap()
                    .with_no_client_auth()
                    .with_single_cert(vec![ck.cert.der().clone()], key)
                    .unwrap();
                Some(Arc::new(cfg))
            }
            _ => None,
        };
        let scheme = if tls.is_some() { "https" } else { "http" };
        let url = format!("{scheme}://{addr}");
        let st = state.clone();
        let drip = match mode {
            Mode::Drip(ms) => Some(ms),
            _ => None,
        };
        let huge = match mode {
            Mode::Huge(n) => Some(n),
            _ => None,
        };
        std::thread::spawn(move || {
            for conn in listener.incoming() {
                let Ok(tcp) = conn else { continue };
                if st.lock().unwrap().down {
                    drop(tcp);
                    continue;
                }
                let _ = tcp.set_nodelay(true);
                let st = st.clone();
                let tls = tls.clone();
                std::thread::spawn(move || {
                    if let Some(ms) = drip {
                        return drip_reply(tcp, ms);
                    }
                    match tls {
                        Some(cfg) => {
                            let Ok(conn) = rustls::ServerConnection::new(cfg) else {
                                return;
                            };
                            let stream = rustls::StreamOwned::new(conn, tcp);
                            serve_conn(stream, &st, huge);
                        }
                        None => serve_conn(tcp, &st, huge),
                    }
                });
            }
        });
        StandIn {
            url,
            state,
            cert_pem,
        }
    }
}

fn drip_reply(mut tcp: TcpStream, ms: u64) {
    let mut buf = [0u8; 4096];
    let _ = tcp.read(&mut buf);
    let _ = tcp.write_all(
        b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n",
    );
    for _ in 0..1_000_000 {
        if tcp.write_all(b" ").is_err() {
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(ms));
    }
}

/// One request: (method, target, headers lower-cased, body).
type Request = (String, String, BTreeMap<String, String>, Vec<u8>);

/// The next request; None at the end of the stream.
fn read_request<R: BufRead>(r: &mut R) -> Option<Request> {
    let mut line = String::new();
    if r.read_line(&mut line).ok()? == 0 {
        return None;
    }
    let mut parts = line.split_whitespace();
    let method = parts.next()?.to_string();
    let target = parts.next()?.to_string();
    let mut headers = BTreeMap::new();
    loop {
        let mut h = String::new();
        r.read_line(&mut h).ok()?;
        let h = h.trim_end();
        if h.is_empty() {
            break;
        }
        let (k, v) = h.split_once(':')?;
        headers.insert(k.trim().to_ascii_lowercase(), v.trim().to_string());
    }
    let mut body = Vec::new();
    if let Some(n) = headers.get("content-length") {
        body.resize(n.parse().ok()?, 0);
        r.read_exact(&mut body).ok()?;
    } else if headers
        .get("transfer-encoding")
        .is_some_and(|t| t.contains("chunked"))
    {
        loop {
            let mut sz = String::new();
            r.read_line(&mut sz).ok()?;
            let n = usize::from_str_radix(sz.trim(), 16).ok()?;
            let mut chunk = vec![0u8; n + 2];
            r.read_exact(&mut chunk).ok()?;
            if n == 0 {
                break;
            }
            body.extend_from_slice(&chunk[..n]);
        }
    }
    Some((method, target, headers, body))
}

fn serve_conn<S: Read + Write>(stream: S, st: &Mutex<State>, huge: Option<usize>) {
    let mut r = BufReader::new(stream);
    while let Some((method, target, headers, body)) = read_request(&mut r) {
        {
            let mut s = st.lock().unwrap();
            if s.down {
                return;
            }
            s.requests.push(format!("{method} {target}"));
        }
        let path = target.split('?').next().unwrap_or("");
        if path.ends_with("/ws")
            && headers
                .get("upgrade")
                .is_some_and(|u| u.eq_ignore_ascii_case("websocket"))
            && !st.lock().unwrap().ws_refuse
        {
            let key = headers
                .get("sec-websocket-key")
                .cloned()
                .unwrap_or_default();
            let head = format!(
                "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {}\r\n\r\n",
                tungstenite::handshake::derive_accept_key(key.as_bytes())
            );
            if r.get_mut().write_all(head.as_bytes()).is_err() {
                return;
            }
            let client_id = query(&target).get("clientId").cloned().unwrap_or_default();
            return serve_ws(r.into_inner(), st, client_id);
        }
        let (status, ctype, reply) = match huge {
            Some(n) => (200, "application/json", vec![b' '; n]),
            None => handle(st, &method, &target, &headers, &body),
        };
        let w = r.get_mut();
        // Head and body in one write: two small writes meet Nagle's algorithm and
        // the peer's delayed ACK, 40 ms a reply.
        let mut msg = format!(
            "HTTP/1.1 {status} {}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\n\r\n",
            if status == 200 { "OK" } else { "Error" },
            reply.len()
        )
        .into_bytes();
        msg.extend_from_slice(&reply);
        if w.write_all(&msg).is_err() {
            return;
        }
        let _ = w.flush();
    }
}

/// One WebSocket: ComfyUI's messages for `client_id`, as they come.
fn serve_ws<S: Read + Write>(stream: S, st: &Mutex<State>, client_id: String) {
    let mut ws =
        tungstenite::WebSocket::from_raw_socket(stream, tungstenite::protocol::Role::Server, None);
    let (tx, rx): (Sender<String>, Receiver<String>) = channel();
    let close_after = {
        let mut s = st.lock().unwrap();
        let n = s.queue.len() + s.running;
        let _ = tx.send(
            json!({"type": "status", "data": {"status": {"exec_info": {"queue_remaining": n}}, "sid": client_id}})
                .to_string(),
        );
        s.ws_clients.push((client_id, tx));
        s.ws_close_after
    };
    let mut sent = 0;
    loop {
        if st.lock().unwrap().down {
            return;
        }
        match rx.recv_timeout(Duration::from_millis(20)) {
            Ok(text) => {
                if close_after.is_some_and(|n| sent >= n) {
                    let _ = ws.close(None);
                    let _ = ws.flush();
                    return;
                }
                if ws.send(tungstenite::Message::text(text)).is_err() {
                    return;
                }
                sent += 1;
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(_) => return,
        }
    }
}

/// Send a message to every WebSocket of `client_id`.
fn ws_send(s: &mut State, client_id: &Value, msg: Value) {
    let Some(cid) = client_id.as_str() else {
        return;
    };
    if s.bogus_events {
        let fake = "deadbeef-0000-4000-8000-000000000000";
        for m in [
            json!({"type": "progress", "data": {"value": 3, "max": 4, "prompt_id": fake, "node": "8"}}),
            json!({"type": "execution_success", "data": {"prompt_id": fake}}),
            json!({"type": "progress", "data": {"value": 99, "max": 4, "prompt_id": msg["data"]["prompt_id"], "node": "8"}}),
            json!({"type": "progress", "data": {"value": 1, "max": 4, "prompt_id": "\u{1b}[2J../x", "node": "8"}}),
        ] {
            let text = m.to_string();
            s.ws_clients
                .retain(|(c, tx)| c != cid || tx.send(text.clone()).is_ok());
        }
    }
    let text = msg.to_string();
    s.ws_clients
        .retain(|(c, tx)| c != cid || tx.send(text.clone()).is_ok());
}

/// The worker: runs queued prompts one after another, `work_ms` each.
fn worker(st: &Mutex<State>) {
    loop {
        let job = {
            let mut s = st.lock().unwrap();
            if s.down {
                return;
            }
            match s.queue.pop_front() {
                Some(j) => {
                    s.running = 1;
                    Some(j)
                }
                None => None,
            }
        };
        let Some(job) = job else {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        };
        let (ms, steps) = {
            let mut s = st.lock().unwrap();
            let ts = 1_700_000_000_000u64 + job.number;
            ws_send(
                &mut s,
                &job.client_id,
                json!({"type": "execution_start", "data": {"prompt_id": job.id, "timestamp": ts}}),
            );
            ws_send(
                &mut s,
                &job.client_id,
                json!({"type": "executing", "data": {"node": "8", "display_node": "8", "prompt_id": job.id}}),
            );
            (s.work_ms, s.steps.max(1))
        };
        for i in 1..=steps {
            std::thread::sleep(Duration::from_millis(ms / steps));
            let mut s = st.lock().unwrap();
            if s.down {
                return;
            }
            ws_send(
                &mut s,
                &job.client_id,
                json!({"type": "progress", "data": {"value": i, "max": steps, "prompt_id": job.id, "node": "8"}}),
            );
        }
        let mut s = st.lock().unwrap();
        if s.down {
            return;
        }
        complete(&mut s, job);
        s.running = 0;
    }
}

/// A prompt's end: its history entry, its output file, its last messages.
fn complete(s: &mut State, q: Queued) {
    let Queued {
        id,
        number,
        wf,
        client_id,
        seed,
        image,
        prefix,
    } = q;
    let ts = 1_700_000_000_000u64 + number;
    let entry = if seed.is_some_and(|x| s.fail_seeds.contains(&x)) {
        let message = s.error_text.clone().unwrap_or_else(|| {
            "Allocation on device \nThis error means you ran out of memory on your GPU.".into()
        });
        let err = json!({"prompt_id": id, "node_id": "8", "node_type": "KSampler",
            "executed": ["1", "2", "3"], "exception_message": message,
            "exception_type": "torch.OutOfMemoryError", "traceback": ["  File \"execution.py\", line 1\n"],
            "current_inputs": {}, "current_outputs": {}, "timestamp": ts});
        ws_send(
            s,
            &client_id,
            json!({"type": "execution_error", "data": err}),
        );
        json!({"prompt": [number, id, wf, {"client_id": client_id}, ["10"]], "outputs": {},
            "status": {"status_str": "error", "completed": false, "messages": [
                ["execution_start", {"prompt_id": id, "timestamp": ts}],
                ["execution_cached", {"nodes": [], "prompt_id": id, "timestamp": ts}],
                ["execution_error", err]]},
            "meta": {}})
    } else {
        let (sub, stem) = match prefix.rsplit_once('/') {
            Some((a, b)) => (a.to_string(), b.to_string()),
            None => (String::new(), prefix.clone()),
        };
        let filename = format!("{stem}_{number:05}_.png");
        let bytes = image
            .as_ref()
            .and_then(|n| s.inputs.get(n).cloned())
            .unwrap_or_default();
        s.outputs.insert((sub.clone(), filename.clone()), bytes);
        let (fsub, fname) = s.fake_output_name.clone().unwrap_or((sub, filename));
        let images: Vec<Value> = (0..s.images_per_prompt)
            .map(|_| json!({"filename": fname, "subfolder": fsub, "type": "output"}))
            .collect();
        s.executed.push((
            id.clone(),
            seed.unwrap_or(0),
            image.clone().unwrap_or_default(),
        ));
        ws_send(
            s,
            &client_id,
            json!({"type": "executed", "data": {"node": "10", "display_node": "10",
            "output": {"images": images}, "prompt_id": id}}),
        );
        ws_send(
            s,
            &client_id,
            json!({"type": "execution_success", "data": {"prompt_id": id, "timestamp": ts}}),
        );
        json!({"prompt": [number, id, wf, {"client_id": client_id}, ["10"]],
            "outputs": {"10": {"images": images}},
            "status": {"status_str": "success", "completed": true, "messages": [
                ["execution_start", {"prompt_id": id, "timestamp": ts}],
                ["execution_cached", {"nodes": [], "prompt_id": id, "timestamp": ts}],
                ["execution_success", {"prompt_id": id, "timestamp": ts}]]},
            "meta": {"10": {"node_id": "10", "display_node": "10", "parent_node": null, "real_node_id": "10"}}})
    };
    s.history.insert(id.clone(), entry);
    ws_send(
        s,
        &client_id,
        json!({"type": "executing", "data": {"node": null, "prompt_id": id}}),
    );
    let n = s.queue.len();
    ws_send(
        s,
        &client_id,
        json!({"type": "status", "data": {"status": {"exec_info": {"queue_remaining": n}}}}),
    );
}

fn json_reply(status: u16, v: Value) -> (u16, &'static str, Vec<u8>) {
    (status, "application/json", v.to_string().into_bytes())
}

fn query(target: &str) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    if let Some((_, q)) = target.split_once('?') {
        for kv in q.split('&') {
            let (k, v) = kv.split_once('=').unwrap_or((kv, ""));
            out.insert(k.to_string(), unescape(v));
        }
    }
    out
}

fn unescape(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            if let Ok(v) =
                u8::from_str_radix(std::str::from_utf8(&b[i + 1..i + 3]).unwrap_or("zz"), 16)
            {
                out.push(v);
                i += 3;
                continue;
            }
        }
        out.push(if b[i] == b'+' { b' ' } else { b[i] });
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// The parts of a multipart body: (name, filename, data).
fn multipart(ctype: &str, body: &[u8]) -> Vec<(String, Option<String>, Vec<u8>)> {
    let boundary = ctype
        .split("boundary=")
        .nth(1)
        .unwrap_or("")
        .trim_matches('"');
    let delim = format!("--{boundary}");
    let mut out = Vec::new();
    let mut rest = body;
    while let Some(p) = find(rest, delim.as_bytes()) {
        rest = &rest[p + delim.len()..];
        if rest.starts_with(b"--") {
            break;
        }
        rest = rest.strip_prefix(b"\r\n").unwrap_or(rest);
        let Some(he) = find(rest, b"\r\n\r\n") else {
            break;
        };
        let head = String::from_utf8_lossy(&rest[..he]).into_owned();
        let data_start = he + 4;
        let Some(end) = find(&rest[data_start..], format!("\r\n{delim}").as_bytes()) else {
            break;
        };
        let data = rest[data_start..data_start + end].to_vec();
        let disposition = head
            .lines()
            .find(|l| l.to_ascii_lowercase().starts_with("content-disposition:"))
            .unwrap_or("")
            .to_string();
        let attr = |k: &str| {
            disposition.split(';').find_map(|p| {
                p.trim()
                    .strip_prefix(&format!("{k}=\""))
                    .map(|v| v.trim_end_matches('"').to_string())
            })
        };
        out.push((attr("name").unwrap_or_default(), attr("filename"), data));
        rest = &rest[data_start + end + 2..];
    }
    out
}

fn find(h: &[u8], n: &[u8]) -> Option<usize> {
    h.windows(n.len()).position(|w| w == n)
}

fn object_info(s: &State) -> Value {
    let t = |name: &str| json!([name, {}]);
    let mut all = json!({
        "CheckpointLoaderSimple": {"input": {"required": {"ckpt_name": [s.checkpoints, {"tooltip": "The name of the checkpoint (model) to load."}]}},
            "output": ["MODEL", "CLIP", "VAE"], "name": "CheckpointLoaderSimple", "category": "loaders"},
        "ControlNetLoader": {"input": {"required": {"control_net_name": [s.controlnets]}},
            "output": ["CONTROL_NET"], "name": "ControlNetLoader", "category": "loaders"},
        "LoadImage": {"input": {"required": {"image": [s.inputs.keys().collect::<Vec<_>>(), {"image_upload": true}]}},
            "output": ["IMAGE", "MASK"], "name": "LoadImage", "category": "image"},
        "CLIPTextEncode": {"input": {"required": {"text": ["STRING", {"multiline": true}], "clip": t("CLIP")}},
            "output": ["CONDITIONING"], "name": "CLIPTextEncode"},
        "ControlNetApplyAdvanced": {"input": {"required": {"positive": t("CONDITIONING"), "negative": t("CONDITIONING"),
            "control_net": t("CONTROL_NET"), "image": t("IMAGE"), "strength": t("FLOAT"), "start_percent": t("FLOAT"),
            "end_percent": t("FLOAT")}, "optional": {"vae": t("VAE")}},
            "output": ["CONDITIONING", "CONDITIONING"], "name": "ControlNetApplyAdvanced"},
        "EmptyLatentImage": {"input": {"required": {"width": t("INT"), "height": t("INT"), "batch_size": t("INT")}},
            "output": ["LATENT"], "name": "EmptyLatentImage"},
        "KSampler": {"input": {"required": {"model": t("MODEL"), "seed": t("INT"), "steps": t("INT"), "cfg": t("FLOAT"),
            "sampler_name": [["euler", "dpmpp_2m"], {}], "scheduler": [["normal", "karras"], {}],
            "positive": t("CONDITIONING"), "negative": t("CONDITIONING"), "latent_image": t("LATENT"), "denoise": t("FLOAT")}},
            "output": ["LATENT"], "name": "KSampler"},
        "VAEDecode": {"input": {"required": {"samples": t("LATENT"), "vae": t("VAE")}}, "output": ["IMAGE"], "name": "VAEDecode"},
        "SaveImage": {"input": {"required": {"images": t("IMAGE"), "filename_prefix": ["STRING", {"default": "ComfyUI"}]},
            "hidden": {"prompt": "PROMPT"}}, "output": [], "output_node": true, "name": "SaveImage"},
        "ImageScaleBy": {"input": {"required": {"image": t("IMAGE"), "upscale_method": [["nearest-exact", "bilinear"], {}],
            "scale_by": t("FLOAT")}}, "output": ["IMAGE"], "name": "ImageScaleBy"},
    });
    for c in &s.missing_classes {
        all.as_object_mut().unwrap().remove(c);
    }
    all
}

fn validation_error(node: &str, class: &str, input: &str, value: &str, list: &[String]) -> Value {
    json!({
        "error": {"type": "prompt_outputs_failed_validation", "message": "Prompt outputs failed validation", "details": "", "extra_info": {}},
        "node_errors": {node: {"errors": [{"type": "value_not_in_list", "message": "Value not in list",
            "details": format!("{input}: '{value}' not in {list:?}"), "extra_info": {"input_name": input}}],
            "dependent_outputs": ["10"], "class_type": class}}
    })
}

fn handle(
    st: &Mutex<State>,
    method: &str,
    target: &str,
    headers: &BTreeMap<String, String>,
    body: &[u8],
) -> (u16, &'static str, Vec<u8>) {
    let mut s = st.lock().unwrap();
    let path = target.split('?').next().unwrap_or("");
    match (method, path) {
        ("POST", "/upload/image") => {
            let parts = multipart(
                headers
                    .get("content-type")
                    .map(String::as_str)
                    .unwrap_or(""),
                body,
            );
            let field = |n: &str| {
                parts
                    .iter()
                    .find(|p| p.0 == n)
                    .map(|p| String::from_utf8_lossy(&p.2).into_owned())
            };
            let Some((_, Some(filename), data)) = parts.iter().find(|p| p.0 == "image").cloned()
            else {
                return (400, "text/plain", b"no image".to_vec());
            };
            let overwrite = field("overwrite").as_deref() == Some("true");
            let kind = field("type").unwrap_or_else(|| "input".into());
            let mut name = filename.clone();
            let mut i = 1;
            while !overwrite && s.inputs.contains_key(&name) {
                let (stem, ext) = filename.rsplit_once('.').unwrap_or((&filename, ""));
                name = format!("{stem} ({i}).{ext}");
                i += 1;
            }
            s.inputs.insert(name.clone(), data);
            json_reply(200, json!({"name": name, "subfolder": "", "type": kind}))
        }
        ("POST", "/prompt") => {
            let Ok(v) = serde_json::from_slice::<Value>(body) else {
                return json_reply(
                    400,
                    json!({"error": {"type": "invalid_prompt", "message": "Cannot parse", "details": "", "extra_info": {}}, "node_errors": {}}),
                );
            };
            let wf = v["prompt"].clone();
            let nodes = wf.as_object().cloned().unwrap_or_default();
            let mut image = None;
            let mut seed = None;
            let mut prefix = "ComfyUI".to_string();
            for (id, n) in &nodes {
                let inp = &n["inputs"];
                match n["class_type"].as_str().unwrap_or("") {
                    "LoadImage" => {
                        let name = inp["image"].as_str().unwrap_or("").to_string();
                        let list: Vec<String> = s.inputs.keys().cloned().collect();
                        if !s.inputs.contains_key(&name) {
                            return json_reply(
                                400,
                                validation_error(id, "LoadImage", "image", &name, &list),
                            );
                        }
                        image = Some(name);
                    }
                    "CheckpointLoaderSimple" => {
                        let name = inp["ckpt_name"].as_str().unwrap_or("");
                        if !s.checkpoints.iter().any(|c| c == name) {
                            return json_reply(
                                400,
                                validation_error(
                                    id,
                                    "CheckpointLoaderSimple",
                                    "ckpt_name",
                                    name,
                                    &s.checkpoints,
                                ),
                            );
                        }
                    }
                    "KSampler" => seed = inp["seed"].as_u64(),
                    "SaveImage" => {
                        prefix = inp["filename_prefix"]
                            .as_str()
                            .unwrap_or("ComfyUI")
                            .to_string()
                    }
                    _ => {}
                }
            }
            s.counter += 1;
            let number = s.counter;
            let id = format!(
                "{:08x}-5b0d-4c1e-9a2f-{:012x}",
                number * 2654435761 % (1 << 32),
                number
            );
            s.prompts.push((id.clone(), wf.clone()));
            let q = Queued {
                id: id.clone(),
                number,
                wf: wf.clone(),
                client_id: v["client_id"].clone(),
                seed,
                image,
                prefix,
            };
            if s.work_ms == 0 {
                complete(&mut s, q);
            } else {
                s.queue.push_back(q);
            }
            json_reply(
                200,
                json!({"prompt_id": id, "number": number, "node_errors": {}}),
            )
        }
        ("GET", p) if p.starts_with("/history/") => {
            let id = unescape(&p["/history/".len()..]);
            let polls = s.polls.entry(id.clone()).or_default();
            *polls += 1;
            // The first question finds the prompt still running.
            if *polls == 1 && s.first_poll_empty {
                return json_reply(200, json!({}));
            }
            match s.history.get(&id) {
                Some(e) => json_reply(200, json!({ id: e })),
                None => json_reply(200, json!({})),
            }
        }
        ("GET", "/view") => {
            let q = query(target);
            let key = (
                q.get("subfolder").cloned().unwrap_or_default(),
                q.get("filename").cloned().unwrap_or_default(),
            );
            match (q.get("type").map(String::as_str), s.outputs.get(&key)) {
                (Some("output"), Some(b)) => (
                    200,
                    "image/png",
                    s.view_body.clone().unwrap_or_else(|| b.clone()),
                ),
                _ => (404, "text/plain", b"404: Not Found".to_vec()),
            }
        }
        ("GET", "/object_info") => json_reply(200, object_info(&s)),
        ("GET", "/prompt") => {
            let n = json!(s.queue.len() + s.running);
            json_reply(
                200,
                json!({"exec_info": {"queue_remaining": s.queue_lie.clone().unwrap_or(n)}}),
            )
        }
        ("GET", p) if p.starts_with("/object_info/") => {
            let class = &p["/object_info/".len()..];
            let all = object_info(&s);
            match all.get(class) {
                Some(v) => json_reply(200, json!({ class: v })),
                None => json_reply(200, json!({})),
            }
        }
        _ => (404, "text/plain", b"404: Not Found".to_vec()),
    }
}
