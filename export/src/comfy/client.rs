//! A blocking client for a ComfyUI server over http or https (`ureq` with rustls):
//! `POST /upload/image`, `POST /prompt`, `GET /prompt` (the queue's length),
//! `GET /history/<id>`, `GET /view`, `GET /object_info`. Every request has a
//! deadline, every reply a size cap, and a whole submit can carry its own deadline
//! on top ([`Client::set_deadline`]). Text from the server is made printable
//! ([`super::printable`]) where it is read.

use anyhow::{bail, Context};
use serde_json::{json, Value};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::printable;

/// Limits and trust of a client.
#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// Deadline of one request, from connecting to the last byte of the reply.
    pub request_timeout: Duration,
    /// Deadline of connecting (name lookup, TCP and TLS).
    pub connect_timeout: Duration,
    /// The largest reply body read into memory.
    pub max_reply_bytes: u64,
    /// Extra PEM certificate(s) to trust for https (a self-signed server); when
    /// given, only these are trusted.
    pub ca_cert: Option<std::path::PathBuf>,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            request_timeout: Duration::from_secs(60),
            connect_timeout: Duration::from_secs(10),
            max_reply_bytes: 64 << 20,
            ca_cert: None,
        }
    }
}

/// The most output images one prompt may list in `/history` (a batch of 64 is far
/// beyond a sheet's use; a server listing thousands would fill the disk).
pub const MAX_IMAGES_PER_PROMPT: usize = 64;

/// A request that got no answer from the server (refused, reset, timed out, cut
/// off): the server is gone or unwell, unlike an answer that refuses something.
#[derive(Debug)]
pub struct TransportError(pub String);

impl std::fmt::Display for TransportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for TransportError {}

/// The whole submit's deadline passed ([`Client::set_deadline`]).
#[derive(Debug)]
pub struct DeadlineError(pub String);

impl std::fmt::Display for DeadlineError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for DeadlineError {}

/// Whether an error (anywhere in its chain) is a [`DeadlineError`].
pub fn is_deadline(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.is::<DeadlineError>())
}

/// Whether an error (anywhere in its chain) is a [`TransportError`].
pub fn is_transport(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.is::<TransportError>())
}

/// One output image as ComfyUI names it in `/history`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImageRef {
    pub node: String,
    pub filename: String,
    pub subfolder: String,
    #[serde(rename = "type")]
    pub kind: String,
}

/// How a prompt ended, read from `/history/<id>`.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    Success(Vec<ImageRef>),
    /// ComfyUI's `execution_error` (or another failure): node id, node type, message.
    Failed {
        node: String,
        node_type: String,
        message: String,
    },
}

/// The model files a server offers (`/object_info`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Models {
    pub checkpoints: Vec<String>,
    pub controlnets: Vec<String>,
}

/// A ComfyUI server.
pub struct Client {
    /// The server address without a trailing slash, e.g. `https://gpu:8188/comfy`.
    pub url: String,
    agent: ureq::Agent,
    opts: ClientOptions,
    deadline: Option<(Instant, Duration)>,
}

/// A `http://` or `https://` URL with a host; returns it without a trailing slash.
pub fn check_url(url: &str) -> anyhow::Result<String> {
    let rest = url
        .strip_prefix("http://")
        .or_else(|| url.strip_prefix("https://"))
        .with_context(|| {
            format!("ComfyUI server URL {url:?}: expected http://HOST:PORT or https://HOST:PORT")
        })?;
    let hostport = rest.split('/').next().unwrap_or("");
    let host = match hostport.rsplit_once(':') {
        Some((h, p)) => {
            p.parse::<u16>()
                .ok()
                .filter(|p| *p != 0)
                .with_context(|| format!("ComfyUI server URL {url:?}: bad port {p:?}"))?;
            h
        }
        None => hostport,
    };
    anyhow::ensure!(
        !host.is_empty() && !rest.contains(['?', '#', ' ']),
        "ComfyUI server URL {url:?}: expected http://HOST:PORT or https://HOST:PORT"
    );
    Ok(url.trim_end_matches('/').to_string())
}

/// Percent-encode a query value (RFC 3986 unreserved characters stay).
pub(crate) fn encode_query(s: &str) -> String {
    let mut out = String::new();
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

impl Client {
    pub fn new(url: &str, opts: &ClientOptions) -> anyhow::Result<Client> {
        let url = check_url(url)?;
        anyhow::ensure!(
            opts.max_reply_bytes > 0,
            "the reply-size cap must be above 0"
        );
        anyhow::ensure!(
            !opts.request_timeout.is_zero(),
            "the request deadline must be above 0"
        );
        // ring rather than aws-lc (no cmake, no large C build); it lacks only the
        // post-quantum key exchanges, which ComfyUI servers do not need.
        #[allow(deprecated)]
        let provider = rustls::crypto::ring::default_provider();
        let mut tls =
            ureq::tls::TlsConfig::builder().unversioned_rustls_crypto_provider(Arc::new(provider));
        if let Some(ca) = &opts.ca_cert {
            let pem = super::read_small_file(ca, super::MAX_CA_CERT_BYTES, "the CA certificate")?;
            let certs: Vec<ureq::tls::Certificate<'static>> = ureq::tls::parse_pem(&pem)
                .filter_map(|item| match item {
                    Ok(ureq::tls::PemItem::Certificate(c)) => Some(Ok(c)),
                    Ok(_) => None,
                    Err(e) => Some(Err(e)),
                })
                .collect::<Result<_, _>>()
                .map_err(|e| anyhow::anyhow!("{}: not a PEM certificate: {e}", ca.display()))?;
            anyhow::ensure!(
                !certs.is_empty(),
                "{}: no PEM certificate in the file",
                ca.display()
            );
            tls = tls.root_certs(ureq::tls::RootCerts::new_with_certs(&certs));
        }
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .max_redirects(0)
            .timeout_global(Some(opts.request_timeout))
            .timeout_connect(Some(opts.connect_timeout))
            .tls_config(tls.build())
            .user_agent(concat!("neft/", env!("CARGO_PKG_VERSION")))
            .build()
            .into();
        Ok(Client {
            url,
            agent,
            opts: opts.clone(),
            deadline: None,
        })
    }

    /// A deadline for everything this client still does (a whole submit): no request
    /// starts after it, and a running one is cut off at it.
    pub fn set_deadline(&mut self, total: Duration) {
        self.deadline = Some((Instant::now() + total, total));
    }

    /// Time left before the submit deadline (an error once it passed).
    pub fn time_left(&self) -> anyhow::Result<Option<Duration>> {
        match self.deadline {
            None => Ok(None),
            Some((at, total)) => {
                let left = at.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    return Err(anyhow::Error::new(DeadlineError(format!(
                        "the submit deadline of {} s passed (--deadline-s)",
                        total.as_secs_f64()
                    ))));
                }
                Ok(Some(left))
            }
        }
    }

    fn describe(&self, path: &str, e: ureq::Error, timeout: Duration) -> anyhow::Error {
        let at = format!("{}{path}", self.url);
        let msg = match e {
            ureq::Error::Timeout(_) => anyhow::anyhow!(
                "{at}: no complete reply within {:.1} s (the deadline of one request, --request-timeout-s, or what was left of --deadline-s)",
                timeout.as_secs_f64()
            ),
            ureq::Error::BodyExceedsLimit(n) => anyhow::anyhow!(
                "{at}: the reply is larger than the cap of {n} bytes (--max-reply-mb)"
            ),
            ureq::Error::Io(ref io)
                if matches!(
                    io.kind(),
                    std::io::ErrorKind::ConnectionRefused
                        | std::io::ErrorKind::ConnectionReset
                        | std::io::ErrorKind::NotConnected
                ) =>
            {
                anyhow::anyhow!(
                    "cannot reach the ComfyUI server at {}: {e} (is it running?)",
                    self.url
                )
            }
            ureq::Error::ConnectionFailed | ureq::Error::HostNotFound => anyhow::anyhow!(
                "cannot reach the ComfyUI server at {}: {e} (is it running?)",
                self.url
            ),
            other => anyhow::anyhow!("{at}: {other}"),
        };
        anyhow::Error::new(TransportError(printable(&msg.to_string())))
    }

    /// One request; returns (status, body). A reply above the cap is an error, not
    /// a truncated body.
    fn exchange(
        &self,
        method: &str,
        path: &str,
        body: Option<(&str, &[u8])>,
    ) -> anyhow::Result<(u16, Vec<u8>)> {
        let mut timeout = self.opts.request_timeout;
        if let Some(left) = self.time_left()? {
            timeout = timeout.min(left);
        }
        let url = format!("{}{path}", self.url);
        let result = match (method, body) {
            ("GET", None) => self
                .agent
                .get(&url)
                .header("Accept", "application/json, image/*")
                .config()
                .timeout_global(Some(timeout))
                .build()
                .call(),
            ("POST", Some((ctype, bytes))) => self
                .agent
                .post(&url)
                .header("Content-Type", ctype)
                .header("Accept", "application/json")
                .config()
                .timeout_global(Some(timeout))
                .build()
                .send(bytes),
            _ => bail!("unsupported request {method} {path}"),
        };
        let mut reply = result.map_err(|e| self.describe(path, e, timeout))?;
        let status = reply.status().as_u16();
        let bytes = reply
            .body_mut()
            .with_config()
            .limit(self.opts.max_reply_bytes)
            .read_to_vec()
            .map_err(|e| self.describe(path, e, timeout))?;
        Ok((status, bytes))
    }

    fn json_of(&self, path: &str, status: u16, body: &[u8]) -> anyhow::Result<Value> {
        let text = String::from_utf8_lossy(body);
        anyhow::ensure!(
            status == 200,
            "{}{path}: HTTP {status}: {}",
            self.url,
            excerpt(&text)
        );
        serde_json::from_slice(body).with_context(|| {
            format!(
                "{}{path}: the reply is not JSON: {}",
                self.url,
                excerpt(&text)
            )
        })
    }

    /// Upload `file` into ComfyUI's input folder as `name`, replacing a file of that
    /// name (so a rerun adds nothing); returns the name `LoadImage` loads it by.
    pub fn upload_image(&self, file: &Path, name: &str) -> anyhow::Result<String> {
        anyhow::ensure!(
            !name.is_empty() && !name.contains(['/', '\\', '"', '\r', '\n']) && name != "..",
            "{name:?}: an upload name is one file name"
        );
        let bytes = motion::format::read_input(file)
            .with_context(|| format!("reading {}", file.display()))?;
        let boundary = format!("neft-boundary-{:016x}", motion::hash::fnv1a(&bytes));
        let mut body = Vec::with_capacity(bytes.len() + 512);
        body.extend_from_slice(
            format!(
                "--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"{name}\"\r\n\
                 Content-Type: image/png\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend_from_slice(&bytes);
        for (field, value) in [("overwrite", "true"), ("type", "input")] {
            body.extend_from_slice(
                format!(
                    "\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"{field}\"\r\n\r\n{value}"
                )
                .as_bytes(),
            );
        }
        body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
        let path = "/upload/image";
        let (status, reply) = self.exchange(
            "POST",
            path,
            Some((&format!("multipart/form-data; boundary={boundary}"), &body)),
        )?;
        let v = self
            .json_of(path, status, &reply)
            .with_context(|| format!("uploading {}", file.display()))?;
        let uploaded = v.get("name").and_then(Value::as_str).with_context(|| {
            format!(
                "{}{path}: the reply has no \"name\": {}",
                self.url,
                excerpt(&v.to_string())
            )
        })?;
        Ok(match v.get("subfolder").and_then(Value::as_str) {
            Some(sub) if !sub.is_empty() => format!("{sub}/{uploaded}"),
            _ => uploaded.to_string(),
        })
    }

    /// Queue a workflow; returns ComfyUI's prompt id, or its refusal (HTTP 400 with
    /// `error` and `node_errors`).
    pub fn queue_prompt(&self, workflow: &Value, client_id: &str) -> anyhow::Result<String> {
        let body = serde_json::to_vec(&json!({"prompt": workflow, "client_id": client_id}))?;
        let path = "/prompt";
        let (status, reply) = self.exchange("POST", path, Some(("application/json", &body)))?;
        let text = String::from_utf8_lossy(&reply).into_owned();
        let v: Option<Value> = serde_json::from_slice(&reply).ok();
        if status != 200 {
            bail!(
                "ComfyUI rejected the workflow (HTTP {status}): {}",
                describe_error(v.as_ref(), &text)
            );
        }
        let v = v.with_context(|| format!("ComfyUI's reply is not JSON: {}", excerpt(&text)))?;
        if let Some(errs) = v.get("node_errors").and_then(Value::as_object) {
            if !errs.is_empty() {
                bail!(
                    "ComfyUI reported node errors: {}",
                    describe_error(Some(&v), &text)
                );
            }
        }
        let id = v
            .get("prompt_id")
            .and_then(Value::as_str)
            .with_context(|| format!("ComfyUI's reply has no prompt_id: {}", excerpt(&text)))?;
        check_prompt_id(id)?;
        Ok(id.to_string())
    }

    /// How many prompts wait or run on the server (`GET /prompt`:
    /// `{"exec_info": {"queue_remaining": N}}`); a reply that is no whole number
    /// from 0 to 10^6 is an error, not a queue length.
    pub fn queue_remaining(&self) -> anyhow::Result<u64> {
        let path = "/prompt";
        let (status, reply) = self.exchange("GET", path, None)?;
        let v = self.json_of(path, status, &reply)?;
        let n = v.pointer("/exec_info/queue_remaining");
        n.and_then(Value::as_u64)
            .filter(|n| *n <= 1_000_000)
            .with_context(|| {
                format!(
                    "{}{path}: exec_info.queue_remaining is {}, not a queue length (0 to 1000000)",
                    self.url,
                    excerpt(&n.map(Value::to_string).unwrap_or_else(|| "missing".into()))
                )
            })
    }

    /// The server's node types (`GET /object_info`): what each takes and gives.
    pub fn object_info(&self) -> anyhow::Result<Value> {
        let path = "/object_info";
        let (status, reply) = self.exchange("GET", path, None)?;
        let v = self.json_of(path, status, &reply)?;
        anyhow::ensure!(
            v.is_object(),
            "{}{path}: the reply is not an object of node types",
            self.url
        );
        Ok(v)
    }

    /// The outcome of a prompt, or `None` while it is queued or running.
    pub fn history(&self, prompt_id: &str) -> anyhow::Result<Option<Outcome>> {
        check_prompt_id(prompt_id)?;
        let path = format!("/history/{}", encode_query(prompt_id));
        let (status, reply) = self.exchange("GET", &path, None)?;
        let v = self.json_of(&path, status, &reply)?;
        let Some(entry) = v.get(prompt_id) else {
            return Ok(None);
        };
        parse_history_entry(entry)
            .with_context(|| format!("{}{path}: prompt {prompt_id}", self.url))
    }

    /// Download one output image.
    pub fn view(&self, image: &ImageRef) -> anyhow::Result<Vec<u8>> {
        let path = format!(
            "/view?filename={}&subfolder={}&type={}",
            encode_query(&image.filename),
            encode_query(&image.subfolder),
            encode_query(&image.kind)
        );
        let (status, reply) = self.exchange("GET", &path, None)?;
        anyhow::ensure!(
            status == 200,
            "{}{path}: HTTP {status}: {}",
            self.url,
            excerpt(&String::from_utf8_lossy(&reply))
        );
        Ok(reply)
    }

    /// The checkpoints and ControlNets the server can load.
    pub fn models(&self) -> anyhow::Result<Models> {
        let info = self.object_info()?;
        models_of(&info).with_context(|| format!("{}/object_info", self.url))
    }
}

/// The checkpoints and ControlNets in an `/object_info` reply (an empty list
/// where the server lacks the loader).
pub fn models_of(info: &Value) -> anyhow::Result<Models> {
    let mut out = Models::default();
    for (class, input, list) in [
        ("CheckpointLoaderSimple", "ckpt_name", &mut out.checkpoints),
        ("ControlNetLoader", "control_net_name", &mut out.controlnets),
    ] {
        if info.get(class).is_some() {
            *list = combo_options(info, class, input)?;
        }
    }
    Ok(out)
}

/// A prompt id as ComfyUI makes them (a UUID): letters, digits, `-` and `_`,
/// 1 to 100 of them; anything else from a server is refused before it is used in
/// a path or printed.
pub fn check_prompt_id(id: &str) -> anyhow::Result<()> {
    anyhow::ensure!(
        !id.is_empty()
            && id.len() <= 100
            && id
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_'),
        "the server gave the prompt id {:?}: not a prompt id (1 to 100 letters, digits, - or _)",
        printable(&id.chars().take(120).collect::<String>())
    );
    Ok(())
}

/// A downloaded output image that must be whole: its name claims PNG (the only
/// format saved) and its bytes decode as one.
pub fn check_png(bytes: &[u8], image: &ImageRef) -> anyhow::Result<()> {
    let lower = image.filename.to_ascii_lowercase();
    anyhow::ensure!(
        lower.ends_with(".png"),
        "output {:?} (subfolder {:?}) is not a PNG file; only PNG output is saved (use SaveImage)",
        image.filename,
        image.subfolder
    );
    image::load_from_memory_with_format(bytes, image::ImageFormat::Png).map_err(|e| {
        anyhow::anyhow!(
            "output {:?} (subfolder {:?}): {} bytes that do not decode as a PNG image: {e}",
            image.filename,
            image.subfolder,
            bytes.len()
        )
    })?;
    Ok(())
}

/// The choices of a combo input in an `/object_info` reply:
/// `{class: {"input": {"required": {input: [[choices…], {…}]}}}}`, or the newer
/// `[“COMBO”, {"options": [choices…]}]`.
pub(crate) fn combo_options(info: &Value, class: &str, input: &str) -> anyhow::Result<Vec<String>> {
    let spec = info
        .get(class)
        .with_context(|| format!("the server has no node type {class}"))?
        .pointer(&format!("/input/required/{input}"))
        .with_context(|| format!("{class} has no required input {input}"))?;
    let list = match spec.get(0) {
        Some(Value::Array(a)) => a,
        Some(Value::String(s)) if s == "COMBO" => spec
            .pointer("/1/options")
            .and_then(Value::as_array)
            .with_context(|| format!("{class}.{input}: a COMBO without options"))?,
        _ => bail!("{class}.{input}: not a list of choices"),
    };
    list.iter()
        .map(|x| {
            x.as_str()
                .map(printable)
                .with_context(|| format!("{class}.{input}: a choice that is not a name: {x}"))
        })
        .collect()
}

/// One `/history` entry: `{"status": {"status_str", "completed", "messages": [[type, {…}], …]},
/// "outputs": {node: {"images": [{filename, subfolder, type}]}}}`.
pub(crate) fn parse_history_entry(entry: &Value) -> anyhow::Result<Option<Outcome>> {
    let status = entry.get("status");
    let status_str = status
        .and_then(|s| s.get("status_str"))
        .and_then(Value::as_str);
    let messages = status
        .and_then(|s| s.get("messages"))
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    let failure = messages.iter().find_map(|m| {
        let kind = m.get(0)?.as_str()?;
        let data = m.get(1)?;
        let text = |k: &str| printable(data.get(k).and_then(Value::as_str).unwrap_or("").trim());
        match kind {
            "execution_error" => Some(Outcome::Failed {
                node: printable(
                    &data
                        .get("node_id")
                        .map(|v| v.as_str().map(str::to_string).unwrap_or(v.to_string()))
                        .unwrap_or_default(),
                ),
                node_type: text("node_type"),
                message: {
                    let m = text("exception_message");
                    let t = text("exception_type");
                    match (t.is_empty(), m.trim().is_empty()) {
                        (false, false) => format!("{t}: {}", m.trim()),
                        (true, false) => m.trim().to_string(),
                        (false, true) => t,
                        (true, true) => "execution error without a message".into(),
                    }
                },
            }),
            "execution_interrupted" => Some(Outcome::Failed {
                node: text("node_id"),
                node_type: text("node_type"),
                message: "execution interrupted".into(),
            }),
            _ => None,
        }
    });
    if let Some(f) = failure {
        return Ok(Some(f));
    }
    match status_str {
        Some("error") => {
            return Ok(Some(Outcome::Failed {
                node: String::new(),
                node_type: String::new(),
                message: "ComfyUI reports an error without an execution_error message".into(),
            }))
        }
        Some("success") | None => {}
        Some(other) => bail!("unknown status_str {:?}", printable(other)),
    }
    let completed = status
        .and_then(|s| s.get("completed"))
        .and_then(Value::as_bool)
        .unwrap_or(true);
    if !completed {
        return Ok(None);
    }
    let mut images = Vec::new();
    if let Some(outputs) = entry.get("outputs").and_then(Value::as_object) {
        for (node, out) in outputs {
            let Some(list) = out.get("images").and_then(Value::as_array) else {
                continue;
            };
            for img in list {
                anyhow::ensure!(
                    images.len() < MAX_IMAGES_PER_PROMPT,
                    "the prompt lists more than {MAX_IMAGES_PER_PROMPT} output images, the most \
                     downloaded for one prompt"
                );
                let field = |k: &str| -> anyhow::Result<String> {
                    img.get(k)
                        .and_then(Value::as_str)
                        .map(str::to_string)
                        .with_context(|| {
                            format!("outputs.{}.images: an image without {k:?}", printable(node))
                        })
                };
                images.push(ImageRef {
                    node: node.clone(),
                    filename: field("filename")?,
                    subfolder: img
                        .get("subfolder")
                        .and_then(Value::as_str)
                        .unwrap_or("")
                        .to_string(),
                    kind: img
                        .get("type")
                        .and_then(Value::as_str)
                        .unwrap_or("output")
                        .to_string(),
                });
            }
        }
    }
    Ok(Some(Outcome::Success(images)))
}

/// ComfyUI's `{"error": {"type", "message", "details"}, "node_errors": {…}}`, readable.
pub(crate) fn describe_error(v: Option<&Value>, raw: &str) -> String {
    let Some(v) = v else {
        return excerpt(raw);
    };
    let mut parts = Vec::new();
    match v.get("error") {
        Some(Value::String(s)) => parts.push(s.clone()),
        Some(e) => {
            let msg = e.get("message").and_then(Value::as_str).unwrap_or("");
            let details = e.get("details").and_then(Value::as_str).unwrap_or("");
            parts.push(if details.is_empty() {
                msg.to_string()
            } else {
                format!("{msg}: {details}")
            });
        }
        None => {}
    }
    if let Some(ne) = v.get("node_errors").and_then(Value::as_object) {
        for (node, e) in ne {
            let class = e.get("class_type").and_then(Value::as_str).unwrap_or("?");
            let msgs: Vec<String> = e
                .get("errors")
                .and_then(Value::as_array)
                .map(|a| {
                    a.iter()
                        .map(|x| {
                            let m = x.get("message").and_then(Value::as_str).unwrap_or("");
                            let d = x.get("details").and_then(Value::as_str).unwrap_or("");
                            format!("{m} {d}").trim().to_string()
                        })
                        .collect()
                })
                .unwrap_or_default();
            parts.push(format!("node {node} ({class}): {}", msgs.join("; ")));
        }
    }
    if parts.is_empty() {
        excerpt(raw)
    } else {
        clip(&parts.join("; "), 2000)
    }
}

/// At most 300 characters of a reply, printable, for an error message.
fn excerpt(s: &str) -> String {
    clip(s, 300)
}

/// At most `n` characters of `s`, trimmed and printable.
fn clip(s: &str, n: usize) -> String {
    let t = s.trim();
    match t.char_indices().nth(n) {
        Some((i, _)) => format!("{}…", printable(&t[..i])),
        None => printable(t),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checks_server_urls() {
        assert_eq!(
            check_url("http://127.0.0.1:8188/").unwrap(),
            "http://127.0.0.1:8188"
        );
        assert!(check_url("https://gpu.example:443/comfy").is_ok());
        assert!(check_url("ftp://x").is_err());
        assert!(check_url("http://x:notaport").is_err());
        assert!(check_url("http://:80").is_err());
    }

    #[test]
    fn reads_history_failures_and_images() {
        let failed = json!({"status": {"status_str": "error", "completed": false, "messages": [
            ["execution_start", {"prompt_id": "p"}],
            ["execution_error", {"prompt_id": "p", "node_id": "1", "node_type": "CheckpointLoaderSimple",
             "exception_message": "Error while deserializing header\n", "exception_type": "SafetensorError"}]]},
            "outputs": {}});
        assert_eq!(
            parse_history_entry(&failed).unwrap(),
            Some(Outcome::Failed {
                node: "1".into(),
                node_type: "CheckpointLoaderSimple".into(),
                message: "SafetensorError: Error while deserializing header".into()
            })
        );
        let ok = json!({"status": {"status_str": "success", "completed": true, "messages": []},
            "outputs": {"10": {"images": [{"filename": "a_00001_.png", "subfolder": "neft", "type": "output"}]}}});
        let Some(Outcome::Success(imgs)) = parse_history_entry(&ok).unwrap() else {
            panic!()
        };
        assert_eq!(imgs[0].filename, "a_00001_.png");
        assert_eq!(imgs[0].subfolder, "neft");
    }

    #[test]
    fn reads_both_combo_shapes() {
        let old = json!({"CheckpointLoaderSimple": {"input": {"required": {"ckpt_name": [["a.safetensors", "b.ckpt"], {}]}}}});
        assert_eq!(
            combo_options(&old, "CheckpointLoaderSimple", "ckpt_name").unwrap(),
            ["a.safetensors", "b.ckpt"]
        );
        let new = json!({"ControlNetLoader": {"input": {"required": {"control_net_name": ["COMBO", {"options": ["d.pth"]}]}}}});
        assert_eq!(
            combo_options(&new, "ControlNetLoader", "control_net_name").unwrap(),
            ["d.pth"]
        );
    }

    #[test]
    fn encodes_query_values() {
        assert_eq!(encode_query("a b/ü&.png"), "a%20b%2F%C3%BC%26.png");
    }
}

#[cfg(test)]
mod mutation_tests {
    use super::*;

    /// No control character (ESC, CR, BEL…) reaches the terminal from a server.
    fn printable_only(s: &str) -> bool {
        !s.chars().any(char::is_control)
    }

    /// A server's replies mutated 10,000 times each (a `/history` entry of
    /// ComfyUI's shape, and a refused prompt's error reply): none panics; what
    /// is accepted is bounded (at most the images a prompt may list) and every
    /// text that reaches a message is printable and bounded.
    #[test]
    fn mutated_server_replies_never_panic() {
        let history = r#"{"prompt": [3, "x", {}, {}, ["9"]], "outputs": {"9": {"images": [{"filename": "neft_S5_walking_1_sheet_0000_seed1_00001_.png", "subfolder": "", "type": "output"}, {"filename": "b.png", "subfolder": "sub", "type": "temp"}]}}, "status": {"status_str": "success", "completed": true, "messages": [["execution_start", {"prompt_id": "x", "timestamp": 1}], ["execution_cached", {"nodes": [], "prompt_id": "x", "timestamp": 2}], ["execution_error", {"prompt_id": "x", "node_id": "3", "node_type": "KSampler", "exception_message": "out of memory", "exception_type": "torch.OutOfMemoryError"}], ["execution_success", {"prompt_id": "x", "timestamp": 3}]]}}"#;
        let error = r#"{"error": {"type": "prompt_outputs_failed_validation", "message": "Prompt outputs failed validation", "details": "", "extra_info": {}}, "node_errors": {"4": {"errors": [{"type": "value_not_in_list", "message": "Value not in list", "details": "ckpt_name: 'x.safetensors' not in []", "extra_info": {}}], "dependent_outputs": ["9"], "class_type": "CheckpointLoaderSimple"}}}"#;
        let (mut parsed, mut outcomes) = (0, 0);
        for (k, m) in testkit::mutations(history.as_bytes(), 10_000, 41)
            .into_iter()
            .enumerate()
        {
            let text = String::from_utf8_lossy(&m).into_owned();
            let r = std::panic::catch_unwind(|| {
                let Ok(v) = serde_json::from_str::<Value>(&text) else {
                    return (0, 0);
                };
                match parse_history_entry(&v) {
                    Ok(Some(Outcome::Success(images))) => {
                        assert!(images.len() <= MAX_IMAGES_PER_PROMPT);
                        (1, 1)
                    }
                    Ok(Some(Outcome::Failed {
                        node,
                        node_type,
                        message,
                    })) => {
                        for s in [&node, &node_type, &message] {
                            assert!(printable_only(s), "{s:?}");
                        }
                        (1, 1)
                    }
                    Ok(None) => (1, 0),
                    Err(e) => {
                        assert!(printable_only(&format!("{e:#}")), "{e:#}");
                        (1, 0)
                    }
                }
            });
            match r {
                Ok((p, o)) => {
                    parsed += p;
                    outcomes += o;
                }
                Err(_) => panic!("history case {k} panicked on {text:?}"),
            }
        }
        assert!(
            parsed > 1000 && outcomes > 500,
            "{parsed} parsed, {outcomes} outcomes"
        );
        for (k, m) in testkit::mutations(error.as_bytes(), 10_000, 42)
            .into_iter()
            .enumerate()
        {
            let text = String::from_utf8_lossy(&m).into_owned();
            let r = std::panic::catch_unwind(|| {
                let v = serde_json::from_str::<Value>(&text).ok();
                let d = describe_error(v.as_ref(), &text);
                assert!(printable_only(&d), "{d:?}");
                // 2000 characters, each escaped to at most 10 (`\u{10ffff}`), and the ellipsis.
                assert!(
                    d.chars().count() <= 20_001,
                    "{} characters",
                    d.chars().count()
                );
            });
            if r.is_err() {
                panic!("error case {k} panicked on {text:?}");
            }
        }
    }
}
