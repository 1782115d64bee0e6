//! `neft serve --view ADDR`: a web page drawing each performer as it arrived, as
//! shown without prediction and as predicted (see `live::view`), with the running
//! errors. A small HTTP/1.1 server on its own thread: `GET /` is the page, `GET
//! /state` the latest snapshot as JSON; anything else is refused. It only reads
//! the snapshot the serving loop leaves, so a slow or hostile browser can delay
//! nothing but itself.

use anyhow::Context;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const PAGE: &str = include_str!("view.html");
/// The most bytes of a request head read.
const MAX_HEAD: usize = 8192;
/// How long one connection may take to send its request or take the answer.
const IO_TIMEOUT: Duration = Duration::from_secs(2);
/// After a reply, how long and how much unread input is taken before closing.
const LINGER: Duration = Duration::from_millis(200);
const MAX_LINGER_BYTES: usize = 64 * 1024;

/// The latest snapshot (JSON), shared with the serving loop.
#[derive(Clone, Default)]
pub struct Shared(Arc<Mutex<String>>);

impl Shared {
    pub fn set(&self, json: String) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = json;
    }
    fn get(&self) -> String {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

/// Bind `addr` and answer on a thread of its own; returns the bound address.
pub fn start(addr: SocketAddr, shared: Shared) -> anyhow::Result<SocketAddr> {
    let listener =
        TcpListener::bind(addr).with_context(|| format!("--view {addr}: cannot bind"))?;
    let bound = listener.local_addr()?;
    std::thread::Builder::new()
        .name("neft-view".into())
        .spawn(move || {
            for conn in listener.incoming() {
                match conn {
                    Ok(stream) => {
                        if let Err(e) = answer(stream, &shared) {
                            tracing::debug!("view: {e:#}");
                        }
                    }
                    Err(e) => tracing::debug!("view: accepting: {e}"),
                }
            }
        })?;
    Ok(bound)
}

/// Read one request head (at most [`MAX_HEAD`] bytes) and answer it.
fn answer(mut stream: TcpStream, shared: &Shared) -> anyhow::Result<()> {
    stream.set_read_timeout(Some(IO_TIMEOUT))?;
    stream.set_write_timeout(Some(IO_TIMEOUT))?;
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 1024];
    let path = loop {
        let n = stream.read(&mut buf)?;
        if n == 0 {
            return Ok(());
        }
        head.extend_from_slice(&buf[..n]);
        let mut headers = [httparse::EMPTY_HEADER; 32];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&head) {
            Ok(httparse::Status::Complete(_)) => {
                if req.method != Some("GET") {
                    return reply(
                        &mut stream,
                        "405 Method Not Allowed",
                        "text/plain",
                        b"GET only\n",
                    );
                }
                break req.path.unwrap_or("/").to_string();
            }
            Ok(httparse::Status::Partial) if head.len() < MAX_HEAD => continue,
            Ok(httparse::Status::Partial) => {
                return reply(
                    &mut stream,
                    "431 Request Header Fields Too Large",
                    "text/plain",
                    b"too long\n",
                )
            }
            Err(_) => {
                return reply(
                    &mut stream,
                    "400 Bad Request",
                    "text/plain",
                    b"bad request\n",
                )
            }
        }
    };
    match path.split('?').next().unwrap_or("") {
        "/" | "/index.html" => reply(
            &mut stream,
            "200 OK",
            "text/html; charset=utf-8",
            PAGE.as_bytes(),
        ),
        "/state" => reply(
            &mut stream,
            "200 OK",
            "application/json",
            shared.get().as_bytes(),
        ),
        _ => reply(&mut stream, "404 Not Found", "text/plain", b"not found\n"),
    }
}

fn reply(stream: &mut TcpStream, status: &str, kind: &str, body: &[u8]) -> anyhow::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes())?;
    stream.write_all(body)?;
    // A close with unread input resets the connection, and the client may lose
    // the reply: say the reply is done, then take (and drop) a little more input.
    stream.shutdown(std::net::Shutdown::Write)?;
    stream.set_read_timeout(Some(LINGER))?;
    let mut rest = [0u8; 4096];
    let mut taken = 0;
    while taken < MAX_LINGER_BYTES {
        match stream.read(&mut rest) {
            Ok(n) if n > 0 => taken += n,
            _ => break,
        }
    }
    Ok(())
}
