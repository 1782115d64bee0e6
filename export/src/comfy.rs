//! ComfyUI workflows: templates in ComfyUI's API format with `{{name}}`
//! placeholders, their filling and structural check, and a small blocking HTTP
//! client that uploads a sheet and queues a workflow on a ComfyUI server
//! (`POST /upload/image`, `POST /prompt` with `{"prompt": …, "client_id": …}`).
//!
//! API format: a JSON object mapping node ids to `{"class_type": …, "inputs": {…}}`;
//! an input is either a literal or a link `[node_id, output_slot]`.

use anyhow::{bail, Context};
use serde_json::{json, Map, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The placeholders a template may use.
pub const PLACEHOLDERS: [&str; 14] = [
    "sheet",
    "seed",
    "width",
    "height",
    "positive",
    "negative",
    "checkpoint",
    "controlnet",
    "strength",
    "steps",
    "cfg",
    "sampler",
    "scheduler",
    "prefix",
];

/// The minimal prompt of the paper's sheets.
pub const POSITIVE_PROMPT: &str = "person walking forward, side view, consistent lighting";
pub const NEGATIVE_PROMPT: &str =
    "blurry, deformed, extra limbs, missing limbs, duplicate, text, watermark, inconsistent lighting";

/// Output types of the node types we know, and their required link inputs with
/// the type each expects; literal inputs are listed with `None`.
const NODE_TYPES: &[(&str, &[&str], Inputs)] = &[
    (
        "CheckpointLoaderSimple",
        &["MODEL", "CLIP", "VAE"],
        &[("ckpt_name", None)],
    ),
    (
        "ControlNetLoader",
        &["CONTROL_NET"],
        &[("control_net_name", None)],
    ),
    ("LoadImage", &["IMAGE", "MASK"], &[("image", None)]),
    (
        "CLIPTextEncode",
        &["CONDITIONING"],
        &[("text", None), ("clip", Some("CLIP"))],
    ),
    (
        "ControlNetApplyAdvanced",
        &["CONDITIONING", "CONDITIONING"],
        &[
            ("positive", Some("CONDITIONING")),
            ("negative", Some("CONDITIONING")),
            ("control_net", Some("CONTROL_NET")),
            ("image", Some("IMAGE")),
            ("strength", None),
            ("start_percent", None),
            ("end_percent", None),
        ],
    ),
    (
        "EmptyLatentImage",
        &["LATENT"],
        &[("width", None), ("height", None), ("batch_size", None)],
    ),
    (
        "KSampler",
        &["LATENT"],
        &[
            ("model", Some("MODEL")),
            ("seed", None),
            ("steps", None),
            ("cfg", None),
            ("sampler_name", None),
            ("scheduler", None),
            ("positive", Some("CONDITIONING")),
            ("negative", Some("CONDITIONING")),
            ("latent_image", Some("LATENT")),
            ("denoise", None),
        ],
    ),
    (
        "VAEDecode",
        &["IMAGE"],
        &[("samples", Some("LATENT")), ("vae", Some("VAE"))],
    ),
    (
        "SaveImage",
        &[],
        &[("images", Some("IMAGE")), ("filename_prefix", None)],
    ),
];

/// Optional link inputs (name, expected type) of known node types.
const OPTIONAL_LINKS: &[(&str, &str, &str)] = &[("ControlNetApplyAdvanced", "vae", "VAE")];

/// Inputs of a node type: (name, expected link type or `None` for a literal).
type Inputs = &'static [(&'static str, Option<&'static str>)];

fn node_type(class: &str) -> Option<(&'static [&'static str], Inputs)> {
    NODE_TYPES
        .iter()
        .find(|(c, _, _)| *c == class)
        .map(|(_, o, i)| (*o, *i))
}

/// The output types of a known node type.
pub fn output_types(class: &str) -> Option<&'static [&'static str]> {
    node_type(class).map(|(o, _)| o)
}

/// A link input `[node_id, slot]`.
fn as_link(v: &Value) -> Option<(&str, u64)> {
    let a = v.as_array()?;
    if a.len() != 2 {
        return None;
    }
    Some((a[0].as_str()?, a[1].as_u64()?))
}

/// Check the structure of an API-format workflow: every node has a known
/// `class_type` and its required inputs; every link names an existing node and
/// an output slot that node's type has, of the type the input expects.
pub fn validate_workflow(wf: &Value) -> anyhow::Result<()> {
    let nodes = wf
        .as_object()
        .context("a workflow in API format is a JSON object of nodes")?;
    anyhow::ensure!(!nodes.is_empty(), "the workflow has no nodes");
    for (id, node) in nodes {
        let class = node
            .get("class_type")
            .and_then(Value::as_str)
            .with_context(|| format!("node {id}: no class_type"))?;
        let inputs = node
            .get("inputs")
            .and_then(Value::as_object)
            .with_context(|| format!("node {id} ({class}): no inputs object"))?;
        let Some((_, required)) = node_type(class) else {
            let known: Vec<&str> = NODE_TYPES.iter().map(|t| t.0).collect();
            bail!(
                "node {id}: unknown node type {class:?} (known: {})",
                known.join(", ")
            );
        };
        for (name, _) in required {
            anyhow::ensure!(
                inputs.contains_key(*name),
                "node {id} ({class}): required input {name:?} is missing"
            );
        }
        for (name, value) in inputs {
            let expected = required
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, t)| *t)
                .or_else(|| {
                    OPTIONAL_LINKS
                        .iter()
                        .find(|(c, n, _)| *c == class && n == name)
                        .map(|(_, _, t)| Some(*t))
                });
            let Some(expected) = expected else {
                bail!("node {id} ({class}): unknown input {name:?}");
            };
            match (as_link(value), expected) {
                (Some((src, slot)), Some(want)) => {
                    let src_node = nodes.get(src).with_context(|| {
                        format!("node {id} ({class}) input {name:?} links to node {src:?}, which does not exist")
                    })?;
                    let src_class = src_node
                        .get("class_type")
                        .and_then(Value::as_str)
                        .with_context(|| format!("node {src}: no class_type"))?;
                    let outs = output_types(src_class)
                        .with_context(|| format!("node {src}: unknown node type {src_class:?}"))?;
                    let Some(got) = outs.get(slot as usize) else {
                        bail!(
                            "node {id} ({class}) input {name:?} links to output {slot} of node {src} \
                             ({src_class}), which has {} output(s)",
                            outs.len()
                        );
                    };
                    anyhow::ensure!(
                        *got == want,
                        "node {id} ({class}) input {name:?} expects {want} but output {slot} of node {src} \
                         ({src_class}) is {got}"
                    );
                }
                (None, Some(want)) => {
                    bail!("node {id} ({class}) input {name:?} must be a link [node_id, slot] to a {want} output")
                }
                (Some(_), None) => {
                    bail!("node {id} ({class}) input {name:?} takes a value, not a link")
                }
                (None, None) => {}
            }
        }
    }
    Ok(())
}

/// A workflow template read from a file.
#[derive(Clone, Debug)]
pub struct Template {
    pub path: PathBuf,
    pub text: String,
    pub value: Value,
}

/// Where a placeholder that is a whole input value was substituted.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Substitution {
    pub placeholder: String,
    pub node: String,
    pub input: String,
}

/// A filled workflow.
#[derive(Clone, Debug)]
pub struct Filled {
    pub workflow: Value,
    pub substitutions: Vec<Substitution>,
}

impl Filled {
    /// The (node, input) pairs that received `placeholder` as their whole value.
    pub fn inputs_of(&self, placeholder: &str) -> Vec<(String, String)> {
        self.substitutions
            .iter()
            .filter(|s| s.placeholder == placeholder)
            .map(|s| (s.node.clone(), s.input.clone()))
            .collect()
    }
}

/// Every `{{name}}` in `s`, with its byte offset.
fn placeholders_in(s: &str) -> Vec<(usize, &str)> {
    let mut out = Vec::new();
    let mut rest = 0;
    while let Some(a) = s[rest..].find("{{") {
        let start = rest + a;
        let Some(b) = s[start + 2..].find("}}") else {
            break;
        };
        out.push((start, s[start + 2..start + 2 + b].trim()));
        rest = start + 2 + b + 2;
    }
    out
}

impl Template {
    pub fn load(path: &Path) -> anyhow::Result<Template> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the workflow template", path.display()))?;
        let value: Value = serde_json::from_str(&text).map_err(|e| {
            anyhow::anyhow!(
                "{}:{}:{}: not valid JSON: {e}",
                path.display(),
                e.line(),
                e.column()
            )
        })?;
        let t = Template {
            path: path.to_path_buf(),
            text,
            value,
        };
        t.check_placeholders()?;
        Ok(t)
    }

    /// 1-based line of the first occurrence of `needle` in the template text.
    fn line_of(&self, needle: &str) -> usize {
        self.text
            .find(needle)
            .map(|i| self.text[..i].matches('\n').count() + 1)
            .unwrap_or(0)
    }

    /// Unknown placeholders are errors naming the file, line, node and input.
    pub fn check_placeholders(&self) -> anyhow::Result<()> {
        let mut bad = Vec::new();
        walk_strings(&self.value, &mut Vec::new(), &mut |path, s| {
            for (_, name) in placeholders_in(s) {
                if !PLACEHOLDERS.contains(&name) {
                    bad.push((path.join("."), name.to_string()));
                }
            }
        });
        if let Some((at, name)) = bad.first() {
            bail!(
                "{}:{}: unknown placeholder {{{{{name}}}}} in {at} (known: {})",
                self.path.display(),
                self.line_of(&format!("{{{{{name}")),
                PLACEHOLDERS.join(", ")
            );
        }
        Ok(())
    }

    /// Substitute `values`. A string that is exactly one placeholder takes the
    /// value as is (numbers stay numbers); placeholders inside longer strings are
    /// replaced by the value's text. The result must pass [`validate_workflow`].
    pub fn fill(&self, values: &BTreeMap<String, Value>) -> anyhow::Result<Filled> {
        self.check_placeholders()?;
        let mut subs = Vec::new();
        let mut missing = BTreeSet::new();
        let wf = fill_value(
            &self.value,
            values,
            &mut Vec::new(),
            &mut subs,
            &mut missing,
        );
        if let Some(m) = missing.first() {
            bail!(
                "{}:{}: no value for placeholder {{{{{m}}}}}",
                self.path.display(),
                self.line_of(&format!("{{{{{m}"))
            );
        }
        validate_workflow(&wf)
            .with_context(|| format!("{}: invalid workflow", self.path.display()))?;
        Ok(Filled {
            workflow: wf,
            substitutions: subs,
        })
    }
}

fn walk_strings(v: &Value, path: &mut Vec<String>, f: &mut impl FnMut(&[String], &str)) {
    match v {
        Value::String(s) => f(path, s),
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                path.push(i.to_string());
                walk_strings(x, path, f);
                path.pop();
            }
        }
        Value::Object(o) => {
            for (k, x) in o {
                path.push(k.clone());
                walk_strings(x, path, f);
                path.pop();
            }
        }
        _ => {}
    }
}

fn fill_value(
    v: &Value,
    values: &BTreeMap<String, Value>,
    path: &mut Vec<String>,
    subs: &mut Vec<Substitution>,
    missing: &mut BTreeSet<String>,
) -> Value {
    match v {
        Value::String(s) => {
            let found = placeholders_in(s);
            if found.is_empty() {
                return v.clone();
            }
            let whole = found.len() == 1 && s.trim().starts_with("{{") && s.trim().ends_with("}}");
            if whole {
                let name = found[0].1;
                let Some(val) = values.get(name) else {
                    missing.insert(name.to_string());
                    return v.clone();
                };
                // Path: [node, "inputs", input]
                if path.len() == 3 && path[1] == "inputs" {
                    subs.push(Substitution {
                        placeholder: name.to_string(),
                        node: path[0].clone(),
                        input: path[2].clone(),
                    });
                }
                return val.clone();
            }
            let mut out = s.clone();
            for (_, name) in found {
                match values.get(name) {
                    Some(Value::String(t)) => out = out.replace(&format!("{{{{{name}}}}}"), t),
                    Some(other) => {
                        out = out.replace(&format!("{{{{{name}}}}}"), &other.to_string())
                    }
                    None => {
                        missing.insert(name.to_string());
                    }
                }
            }
            Value::String(out)
        }
        Value::Array(a) => Value::Array(
            a.iter()
                .enumerate()
                .map(|(i, x)| {
                    path.push(i.to_string());
                    let r = fill_value(x, values, path, subs, missing);
                    path.pop();
                    r
                })
                .collect(),
        ),
        Value::Object(o) => {
            let mut m = Map::new();
            for (k, x) in o {
                path.push(k.clone());
                m.insert(k.clone(), fill_value(x, values, path, subs, missing));
                path.pop();
            }
            Value::Object(m)
        }
        _ => v.clone(),
    }
}

/// Set `input` of `node` in a workflow (used to vary the seed and the image name).
pub fn set_input(wf: &mut Value, node: &str, input: &str, value: Value) -> anyhow::Result<()> {
    let slot = wf
        .get_mut(node)
        .and_then(|n| n.get_mut("inputs"))
        .and_then(|i| i.as_object_mut())
        .with_context(|| format!("the workflow has no node {node:?} with inputs"))?;
    slot.insert(input.to_string(), value);
    Ok(())
}

// ---------------------------------------------------------------------------
// HTTP client

/// A ComfyUI server address `http://host:port[/base]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Server {
    pub host: String,
    pub port: u16,
    pub base: String,
    pub url: String,
}

impl Server {
    pub fn parse(url: &str) -> anyhow::Result<Server> {
        let rest = url.strip_prefix("http://").with_context(|| {
            format!("ComfyUI server URL {url:?}: only http://HOST:PORT addresses are supported")
        })?;
        let (hostport, base) = match rest.find('/') {
            Some(i) => (&rest[..i], rest[i..].trim_end_matches('/').to_string()),
            None => (rest, String::new()),
        };
        let (host, port) = match hostport.rsplit_once(':') {
            Some((h, p)) => (
                h.to_string(),
                p.parse::<u16>()
                    .with_context(|| format!("ComfyUI server URL {url:?}: bad port {p:?}"))?,
            ),
            None => (hostport.to_string(), 80),
        };
        anyhow::ensure!(!host.is_empty(), "ComfyUI server URL {url:?}: no host");
        Ok(Server {
            host,
            port,
            base,
            url: url.trim_end_matches('/').to_string(),
        })
    }

    fn connect(&self) -> anyhow::Result<TcpStream> {
        let addrs: Vec<_> = (self.host.as_str(), self.port)
            .to_socket_addrs()
            .with_context(|| format!("cannot resolve the ComfyUI server {}", self.url))?
            .collect();
        let mut last = None;
        for a in addrs {
            match TcpStream::connect_timeout(&a, Duration::from_secs(5)) {
                Ok(s) => {
                    s.set_read_timeout(Some(Duration::from_secs(120)))?;
                    s.set_write_timeout(Some(Duration::from_secs(60)))?;
                    return Ok(s);
                }
                Err(e) => last = Some(e),
            }
        }
        match last {
            Some(e) => bail!(
                "cannot reach the ComfyUI server at {}: {e} (is it running?)",
                self.url
            ),
            None => bail!(
                "cannot reach the ComfyUI server at {}: no address",
                self.url
            ),
        }
    }

    /// One request; returns (status, body). HTTP/1.0 with a length, so the reply
    /// ends with the connection.
    pub fn request(
        &self,
        method: &str,
        path: &str,
        content_type: &str,
        body: &[u8],
    ) -> anyhow::Result<(u16, Vec<u8>)> {
        let mut s = self.connect()?;
        let head = format!(
            "{method} {}{path} HTTP/1.0\r\nHost: {}:{}\r\nContent-Type: {content_type}\r\n\
             Content-Length: {}\r\nAccept: application/json\r\nConnection: close\r\n\r\n",
            self.base,
            self.host,
            self.port,
            body.len()
        );
        s.write_all(head.as_bytes())?;
        s.write_all(body)?;
        s.flush()?;
        let mut raw = Vec::new();
        s.read_to_end(&mut raw)
            .with_context(|| format!("reading the reply of {}{path}", self.url))?;
        parse_response(&raw).with_context(|| format!("the reply of {}{path}", self.url))
    }

    /// Upload an image into ComfyUI's input folder; returns the name to use in
    /// `LoadImage` (with its subfolder, if any).
    pub fn upload_image(&self, file: &Path) -> anyhow::Result<String> {
        let bytes = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
        let name = file
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "sheet.png".into());
        let boundary = format!("neft-{:016x}", fxhash(&bytes));
        let mut body = Vec::new();
        write!(
            body,
            "--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"{name}\"\r\n\
             Content-Type: image/png\r\n\r\n"
        )?;
        body.extend_from_slice(&bytes);
        write!(
            body,
            "\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"overwrite\"\r\n\r\ntrue\r\n--{boundary}--\r\n"
        )?;
        let (status, reply) = self.request(
            "POST",
            "/upload/image",
            &format!("multipart/form-data; boundary={boundary}"),
            &body,
        )?;
        let text = String::from_utf8_lossy(&reply);
        anyhow::ensure!(
            status == 200,
            "ComfyUI refused the upload of {} (HTTP {status}): {}",
            file.display(),
            text.trim()
        );
        let v: Value = serde_json::from_slice(&reply)
            .with_context(|| format!("ComfyUI's upload reply is not JSON: {}", text.trim()))?;
        let uploaded = v
            .get("name")
            .and_then(Value::as_str)
            .with_context(|| format!("ComfyUI's upload reply has no name: {}", text.trim()))?;
        Ok(match v.get("subfolder").and_then(Value::as_str) {
            Some(sub) if !sub.is_empty() => format!("{sub}/{uploaded}"),
            _ => uploaded.to_string(),
        })
    }

    /// Queue a workflow; returns ComfyUI's prompt id, or its error.
    pub fn queue_prompt(&self, workflow: &Value, client_id: &str) -> anyhow::Result<String> {
        let body = serde_json::to_vec(&json!({"prompt": workflow, "client_id": client_id}))?;
        let (status, reply) = self.request("POST", "/prompt", "application/json", &body)?;
        let text = String::from_utf8_lossy(&reply).into_owned();
        let v: Option<Value> = serde_json::from_slice(&reply).ok();
        if status != 200 {
            bail!(
                "ComfyUI rejected the workflow (HTTP {status}): {}",
                describe_error(v.as_ref(), &text)
            );
        }
        let v = v.with_context(|| format!("ComfyUI's reply is not JSON: {}", text.trim()))?;
        if let Some(errs) = v.get("node_errors").and_then(Value::as_object) {
            if !errs.is_empty() {
                bail!(
                    "ComfyUI reported node errors: {}",
                    describe_error(Some(&v), &text)
                );
            }
        }
        v.get("prompt_id")
            .and_then(Value::as_str)
            .map(str::to_string)
            .with_context(|| format!("ComfyUI's reply has no prompt_id: {}", text.trim()))
    }
}

/// ComfyUI's `{"error": {"type", "message", "details"}, "node_errors": {…}}`, readable.
fn describe_error(v: Option<&Value>, raw: &str) -> String {
    let Some(v) = v else {
        return raw.trim().to_string();
    };
    let mut parts = Vec::new();
    match v.get("error") {
        Some(Value::String(s)) => parts.push(s.clone()),
        Some(e) => {
            let msg = e.get("message").and_then(Value::as_str).unwrap_or("");
            let details = e.get("details").and_then(Value::as_str).unwrap_or("");
            parts.push(format!(
                "{msg}{}",
                if details.is_empty() {
                    String::new()
                } else {
                    format!(": {details}")
                }
            ));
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
        raw.trim().to_string()
    } else {
        parts.join("; ")
    }
}

fn fxhash(bytes: &[u8]) -> u64 {
    // FNV-1a: only to make a multipart boundary that does not occur in the data.
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// Split an HTTP response into status and body (handles chunked bodies).
pub fn parse_response(raw: &[u8]) -> anyhow::Result<(u16, Vec<u8>)> {
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .context("no end of headers in the HTTP reply")?;
    let head = String::from_utf8_lossy(&raw[..split]);
    let mut lines = head.split("\r\n");
    let status_line = lines.next().unwrap_or("");
    let status: u16 = status_line
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .with_context(|| format!("bad HTTP status line {status_line:?}"))?;
    let chunked = lines.any(|l| {
        let l = l.to_ascii_lowercase();
        l.starts_with("transfer-encoding:") && l.contains("chunked")
    });
    let body = &raw[split + 4..];
    if !chunked {
        return Ok((status, body.to_vec()));
    }
    let mut out = Vec::new();
    let mut rest = body;
    loop {
        let eol = rest
            .windows(2)
            .position(|w| w == b"\r\n")
            .context("truncated chunked body")?;
        let size_txt = String::from_utf8_lossy(&rest[..eol]);
        let size = usize::from_str_radix(size_txt.split(';').next().unwrap_or("").trim(), 16)
            .with_context(|| format!("bad chunk size {size_txt:?}"))?;
        rest = &rest[eol + 2..];
        if size == 0 {
            break;
        }
        anyhow::ensure!(rest.len() >= size, "truncated chunk");
        out.extend_from_slice(&rest[..size]);
        rest = &rest[(size + 2).min(rest.len())..];
    }
    Ok((status, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_placeholders() {
        let p = placeholders_in("a {{seed}} b {{ width }}");
        assert_eq!(
            p.iter().map(|x| x.1).collect::<Vec<_>>(),
            vec!["seed", "width"]
        );
    }

    #[test]
    fn parses_server_urls() {
        let s = Server::parse("http://127.0.0.1:8188/").unwrap();
        assert_eq!(
            (s.host.as_str(), s.port, s.base.as_str()),
            ("127.0.0.1", 8188, "")
        );
        assert!(Server::parse("https://x").is_err());
        assert!(Server::parse("http://x:notaport").is_err());
    }

    #[test]
    fn decodes_chunked_replies() {
        let raw = b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n4\r\nabcd\r\n2\r\nef\r\n0\r\n\r\n";
        assert_eq!(parse_response(raw).unwrap(), (200, b"abcdef".to_vec()));
    }
}
