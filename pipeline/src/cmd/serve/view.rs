//! `neft serve --view ADDR`: a web page drawing each performer as it arrived, as
//! shown without prediction and as predicted (see `live::view`), with the running
//! errors. A small HTTP/1.1 server on threads of its own: `GET /` is the page,
//! `GET /state` the latest snapshot as JSON; anything else is refused. It only reads
//! the snapshot the serving loop leaves, so a slow or hostile browser can delay
//! nothing but itself.

use anyhow::Context;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const PAGE: &str = include_str!("view.html");
/// The most bytes of a request head read.
const MAX_HEAD: usize = 8192;
/// How long one connection may take to send its request head, or to take the
/// answer.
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

/// Connections answered at once; more are closed on arrival.
const MAX_CONNECTIONS: usize = 16;

/// Bind `addr` and accept on a thread of its own, each connection answered on
/// a thread of its own (a browser opens spare connections it may not use for
/// seconds: answered one after another, each would hold up the page's polls
/// for [`IO_TIMEOUT`]); returns the bound address.
pub fn start(addr: SocketAddr, shared: Shared) -> anyhow::Result<SocketAddr> {
    let listener =
        TcpListener::bind(addr).with_context(|| format!("--view {addr}: cannot bind"))?;
    let bound = listener.local_addr()?;
    let open = Arc::new(AtomicUsize::new(0));
    std::thread::Builder::new()
        .name("neft-view".into())
        .spawn(move || {
            for conn in listener.incoming() {
                let stream = match conn {
                    Ok(s) => s,
                    Err(e) => {
                        tracing::debug!("view: accepting: {e}");
                        continue;
                    }
                };
                if open.fetch_add(1, Ordering::AcqRel) >= MAX_CONNECTIONS {
                    open.fetch_sub(1, Ordering::AcqRel);
                    tracing::debug!("view: {MAX_CONNECTIONS} connections open; one closed");
                    continue;
                }
                // Given back when the connection's thread ends, or with the
                // closure if no thread starts.
                let slot = Slot(open.clone());
                let shared = shared.clone();
                let spawned = std::thread::Builder::new()
                    .name("neft-view-conn".into())
                    .spawn(move || {
                        let _slot = slot;
                        if let Err(e) = answer(stream, &shared) {
                            tracing::debug!("view: {e:#}");
                        }
                    });
                if let Err(e) = spawned {
                    tracing::debug!("view: no thread for a connection: {e}");
                }
            }
        })?;
    Ok(bound)
}

/// One of the [`MAX_CONNECTIONS`] taken; given back on drop.
struct Slot(Arc<AtomicUsize>);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Read one request head (at most [`MAX_HEAD`] bytes) and answer it.
fn answer(mut stream: TcpStream, shared: &Shared) -> anyhow::Result<()> {
    stream.set_write_timeout(Some(IO_TIMEOUT))?;
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 1024];
    // The whole head within IO_TIMEOUT, not each read: a byte now and then
    // must not hold a connection (and its slot) for long.
    let started = Instant::now();
    let path = loop {
        let Some(left) = IO_TIMEOUT.checked_sub(started.elapsed()) else {
            return Ok(());
        };
        stream.set_read_timeout(Some(left.max(Duration::from_millis(1))))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn started() -> SocketAddr {
        start("127.0.0.1:0".parse().unwrap(), Shared::default()).unwrap()
    }

    /// Whether the server closed `s` (end of stream) within `wait`.
    fn closed_within(s: &mut TcpStream, wait: Duration) -> bool {
        s.set_read_timeout(Some(wait)).unwrap();
        let mut b = [0u8; 64];
        loop {
            match s.read(&mut b) {
                Ok(0) => return true,
                Ok(_) => continue,
                Err(_) => return false,
            }
        }
    }

    /// A head sent a byte now and then is cut off once the whole head has
    /// taken IO_TIMEOUT, though no single read waits that long.
    #[test]
    fn a_dribbled_head_is_cut_off() {
        let addr = started();
        let mut s = TcpStream::connect(addr).unwrap();
        let t0 = Instant::now();
        let mut closed = false;
        for b in b"GET /state HTTP/1.1\r\nHost: xxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxx" {
            if s.write_all(&[*b]).is_err() || closed_within(&mut s, Duration::from_millis(300)) {
                closed = true;
                break;
            }
        }
        assert!(closed, "still open after {:?} of dribbling", t0.elapsed());
        assert!(
            t0.elapsed() >= IO_TIMEOUT,
            "closed early: {:?}",
            t0.elapsed()
        );
    }

    /// Beyond MAX_CONNECTIONS open at once, a new one is closed on arrival;
    /// once they end, requests are answered again.
    #[test]
    fn connections_beyond_the_limit_are_closed_on_arrival() {
        let addr = started();
        let held: Vec<TcpStream> = (0..MAX_CONNECTIONS)
            .map(|_| TcpStream::connect(addr).unwrap())
            .collect();
        // The accepting thread takes them in order: one more is the 17th.
        std::thread::sleep(Duration::from_millis(200));
        let mut extra = TcpStream::connect(addr).unwrap();
        assert!(
            closed_within(&mut extra, IO_TIMEOUT / 2),
            "a connection beyond {MAX_CONNECTIONS} was kept"
        );
        drop(held);
        let deadline = Instant::now() + 4 * IO_TIMEOUT;
        loop {
            let mut s = TcpStream::connect(addr).unwrap();
            s.write_all(b"GET /state HTTP/1.1\r\nHost: x\r\n\r\n")
                .unwrap();
            s.set_read_timeout(Some(IO_TIMEOUT)).unwrap();
            let mut reply = Vec::new();
            let _ = s.read_to_end(&mut reply);
            if reply.starts_with(b"HTTP/1.1 200 OK") {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "no answer after the held ones ended"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}
