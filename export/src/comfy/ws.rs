//! ComfyUI's live events over its WebSocket (`GET /ws?clientId=…`, framing by
//! `tungstenite`): a thread per server reads the text messages and sends each one
//! it understands, checked, as an [`Event`] down a channel shared by all servers.
//!
//! ComfyUI sends a prompt's events only to the client id that queued it, so the
//! socket must be opened with the `client_id` given to `POST /prompt`. Plain
//! `http://` servers only: for `https://` the caller polls `/history`.

use super::client::check_prompt_id;
use super::printable;
use anyhow::Context;
use serde_json::Value;
use std::io::ErrorKind;
use std::net::{TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::time::Duration;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::Message;

/// The largest WebSocket message read (ComfyUI's binary previews are a few
/// hundred KB; its text messages far smaller).
pub const MAX_WS_MESSAGE_BYTES: usize = 16 << 20;
/// The most steps a `progress` message may claim (a sampler runs tens to
/// thousands); a larger `max` is a server's mistake, not progress.
pub const MAX_PROGRESS_STEPS: u64 = 1_000_000;

/// One event of ComfyUI's WebSocket, its prompt id checked.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// `status`: how many prompts wait or run on the server.
    Queue(u64),
    /// `executing` with a node: the prompt runs that node.
    Executing { prompt_id: String, node: String },
    /// `progress`: a sampler's step `value` of `max` (value ≤ max checked).
    Progress {
        prompt_id: String,
        value: u64,
        max: u64,
    },
    /// `execution_success`, or `executing` with no node: the prompt ended well;
    /// its outputs are in `/history`.
    Finished { prompt_id: String },
    /// `execution_error` or `execution_interrupted`: the prompt failed; the
    /// details are in `/history`.
    Failed { prompt_id: String, message: String },
    /// A message that did not fit the protocol (said once, then ignored).
    Ignored(String),
    /// The socket ended (the server closed it, or it broke): the caller polls.
    Closed(String),
}

/// A running reader; dropping it stops the thread within a read timeout.
pub struct Listener {
    stop: Arc<AtomicBool>,
}

impl Drop for Listener {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// `ws://host:port/prefix/ws?clientId=…` for a server `http://host:port/prefix`;
/// `None` for https.
pub fn ws_url(server: &str, client_id: &str) -> Option<String> {
    let rest = server.strip_prefix("http://")?;
    Some(format!(
        "ws://{}/ws?clientId={}",
        rest.trim_end_matches('/'),
        super::client::encode_query(client_id)
    ))
}

/// Open the WebSocket of `server` (an `http://` URL, checked) and start its
/// reader; events go to `tx` tagged with `tag`. An error when the socket cannot be
/// opened (refused, not a WebSocket, https): the caller polls instead.
pub fn listen(
    server: &str,
    client_id: &str,
    timeout: Duration,
    tag: usize,
    tx: Sender<(usize, Event)>,
) -> anyhow::Result<Listener> {
    let url = ws_url(server, client_id).with_context(|| {
        format!("{server}: live events only over http:// (this server is polled)")
    })?;
    let hostport = server
        .strip_prefix("http://")
        .and_then(|r| r.split('/').next())
        .unwrap_or("");
    let hostport = if hostport.contains(':') {
        hostport.to_string()
    } else {
        format!("{hostport}:80")
    };
    let addr = hostport
        .to_socket_addrs()
        .with_context(|| format!("{server}: cannot resolve {hostport}"))?
        .next()
        .with_context(|| format!("{server}: no address for {hostport}"))?;
    let tcp = TcpStream::connect_timeout(&addr, timeout)
        .with_context(|| format!("{url}: cannot connect"))?;
    tcp.set_read_timeout(Some(timeout))?;
    tcp.set_write_timeout(Some(timeout))?;
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_WS_MESSAGE_BYTES))
        .max_frame_size(Some(MAX_WS_MESSAGE_BYTES));
    let (mut socket, _) = tungstenite::client::client_with_config(url.as_str(), tcp, Some(config))
        .map_err(|e| {
            anyhow::anyhow!(
                "{url}: the WebSocket handshake failed: {}",
                printable(&e.to_string())
            )
        })?;
    // Short reads, so that the thread sees a stop request soon.
    socket
        .get_ref()
        .set_read_timeout(Some(Duration::from_millis(200)))?;
    let stop = Arc::new(AtomicBool::new(false));
    let halt = stop.clone();
    std::thread::spawn(move || {
        let end = |tx: &Sender<(usize, Event)>, why: String| {
            let _ = tx.send((tag, Event::Closed(why)));
        };
        loop {
            if halt.load(Ordering::Relaxed) {
                let _ = socket.close(None);
                return;
            }
            match socket.read() {
                Ok(Message::Text(t)) => {
                    if let Some(ev) = parse_event(t.as_str()) {
                        if tx.send((tag, ev)).is_err() {
                            return;
                        }
                    }
                }
                Ok(Message::Close(_)) => return end(&tx, "the server closed the WebSocket".into()),
                Ok(_) => {}
                Err(tungstenite::Error::Io(e))
                    if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
                Err(e) => {
                    return end(
                        &tx,
                        format!("the WebSocket broke: {}", printable(&e.to_string())),
                    )
                }
            }
        }
    });
    Ok(Listener { stop })
}

/// One text message `{"type": …, "data": {…}}`; `None` for the types that carry
/// nothing the submit uses.
pub fn parse_event(text: &str) -> Option<Event> {
    let Ok(v) = serde_json::from_str::<Value>(text) else {
        return Some(Event::Ignored("a message that is not JSON".into()));
    };
    let kind = v.get("type").and_then(Value::as_str)?;
    let data = v.get("data")?;
    let id = || -> Result<String, Event> {
        let id = data
            .get("prompt_id")
            .and_then(Value::as_str)
            .ok_or_else(|| Event::Ignored(format!("a {kind:?} message without a prompt_id")))?;
        check_prompt_id(id).map_err(|e| Event::Ignored(format!("{e}")))?;
        Ok(id.to_string())
    };
    let ev = match kind {
        "status" => {
            let n = data.pointer("/status/exec_info/queue_remaining")?;
            match n.as_u64().filter(|n| *n <= 1_000_000) {
                Some(n) => Ok(Event::Queue(n)),
                None => Err(Event::Ignored(format!(
                    "a queue length of {} in a status message",
                    printable(&n.to_string().chars().take(40).collect::<String>())
                ))),
            }
        }
        "executing" => id().map(|prompt_id| match data.get("node").and_then(Value::as_str) {
            Some(node) => Event::Executing {
                prompt_id,
                node: printable(node),
            },
            None => Event::Finished { prompt_id },
        }),
        "execution_success" => id().map(|prompt_id| Event::Finished { prompt_id }),
        "execution_error" | "execution_interrupted" => id().map(|prompt_id| Event::Failed {
            prompt_id,
            message: printable(
                data.get("exception_message")
                    .and_then(Value::as_str)
                    .unwrap_or(kind),
            ),
        }),
        "progress" => id().and_then(|prompt_id| {
            let value = data.get("value").and_then(Value::as_u64);
            let max = data.get("max").and_then(Value::as_u64);
            match (value, max) {
                (Some(value), Some(max))
                    if value <= max && max > 0 && max <= MAX_PROGRESS_STEPS =>
                {
                    Ok(Event::Progress {
                        prompt_id,
                        value,
                        max,
                    })
                }
                _ => Err(Event::Ignored(format!(
                    "progress {}/{} (expected 0 ≤ value ≤ max ≤ {MAX_PROGRESS_STEPS})",
                    printable(&data.get("value").map(Value::to_string).unwrap_or_default()),
                    printable(&data.get("max").map(Value::to_string).unwrap_or_default())
                ))),
            }
        }),
        _ => return None,
    };
    Some(ev.unwrap_or_else(|e| e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_comfyui_messages_and_refuses_lies() {
        let id = "0a1b2c3d-5b0d-4c1e-9a2f-000000000001";
        assert_eq!(
            parse_event(
                r#"{"type": "status", "data": {"status": {"exec_info": {"queue_remaining": 3}}, "sid": "x"}}"#
            ),
            Some(Event::Queue(3))
        );
        assert_eq!(
            parse_event(&format!(
                r#"{{"type": "progress", "data": {{"value": 4, "max": 20, "prompt_id": "{id}", "node": "8"}}}}"#
            )),
            Some(Event::Progress {
                prompt_id: id.into(),
                value: 4,
                max: 20
            })
        );
        assert_eq!(
            parse_event(&format!(
                r#"{{"type": "executing", "data": {{"node": null, "prompt_id": "{id}"}}}}"#
            )),
            Some(Event::Finished {
                prompt_id: id.into()
            })
        );
        assert_eq!(
            parse_event(r#"{"type": "crystools.monitor", "data": {}}"#),
            None
        );
        for lie in [
            r#"{"type": "status", "data": {"status": {"exec_info": {"queue_remaining": -1}}}}"#
                .to_string(),
            format!(
                r#"{{"type": "progress", "data": {{"value": 30, "max": 20, "prompt_id": "{id}"}}}}"#
            ),
            r#"{"type": "progress", "data": {"value": 1, "max": 2, "prompt_id": "../\u001b[2J"}}"#
                .to_string(),
            "not json".to_string(),
        ] {
            assert!(
                matches!(parse_event(&lie), Some(Event::Ignored(_))),
                "{lie}"
            );
        }
        let Some(Event::Ignored(m)) = parse_event(
            r#"{"type": "progress", "data": {"value": 1, "max": 2, "prompt_id": "\u001b[2J"}}"#,
        ) else {
            panic!()
        };
        assert!(!m.contains('\u{1b}'), "{m}");
    }

    #[test]
    fn ws_urls() {
        assert_eq!(
            ws_url("http://127.0.0.1:8188/comfy", "neft 1").as_deref(),
            Some("ws://127.0.0.1:8188/comfy/ws?clientId=neft%201")
        );
        assert_eq!(ws_url("https://gpu:443", "c"), None);
    }
}
