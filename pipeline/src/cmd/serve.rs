//! `neft serve`: receive performers over the VMC protocol, predict each one ahead
//! of the network delay and send the predicted pose on (see `live::server`).
//!
//! Each performer's output leaves from a socket of its own, so that a receiver
//! tells performers apart by source address exactly as this server does.
//! `--view ADDR` serves a web page of each performer (see [`view`]).

mod view;

use crate::cmd::stream::{resolve, sender_socket};
use crate::stats::percentile;
use anyhow::Context;
use live::forecast::{Forecaster, ModelForecaster};
use live::server::{Ahead, Server, ServerConfig};
use live::vmc::{Reason, MAX_DATAGRAM};
use std::collections::HashMap;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

#[derive(clap::Args, Clone, Debug)]
pub struct ServeArgs {
    /// Checkpoint folder (config.json + model.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Address to listen on (loopback unless told otherwise).
    #[arg(long, default_value = "127.0.0.1:39539")]
    pub listen: String,
    /// Where to send the predicted frames: HOST:PORT.
    #[arg(long)]
    pub send: String,
    /// How far ahead to predict: milliseconds (0 to 400), or `auto` (the measured
    /// one-way delay of senders that stamp their bundles' time tags).
    #[arg(long, default_value = "100", value_parser = parse_ahead)]
    pub ahead: Ahead,
    /// Most performers served at once (1 to 1024).
    #[arg(long, default_value_t = 16, value_parser = crate::limits::count(1, 1024))]
    pub max_performers: usize,
    /// Most frames per second accepted from one performer (above 0, at most 1e6).
    #[arg(long, default_value_t = 500.0, value_parser = crate::limits::positive(1e6))]
    pub max_rate: f64,
    /// Predict on every n-th 25 Hz frame, interpolating in the last prediction between (1 to 10).
    #[arg(long, default_value_t = 1, value_parser = crate::limits::count(1, 10))]
    pub predict_every: usize,
    /// Seconds of silence after which a performer is dropped (above 0, at most 3600).
    #[arg(long, default_value_t = 2.0, value_parser = crate::limits::positive(3600.0))]
    pub silence: f64,
    /// Cycle period in 25 Hz frames (multi-window models; above 0, at most 1000).
    #[arg(long, value_parser = crate::limits::positive(model::config::MAX_PERIOD_25HZ))]
    pub period: Option<f64>,
    /// Threads of one prediction (1 to 1024).
    #[arg(long, default_value_t = 1, value_parser = crate::limits::count(1, 1024))]
    pub threads: usize,
    /// Precision of the matrix products (default: the checkpoint's).
    #[arg(long)]
    pub precision: Option<model::Precision>,
    /// Serve a live view on this address (HOST:PORT, e.g. 127.0.0.1:8080): a web
    /// page drawing each performer as it arrived, as shown without prediction and
    /// as predicted, with the running errors.
    #[arg(long)]
    pub view: Option<String>,
    /// Stop after this many seconds with no datagram, printing a JSON summary
    /// (above 0, at most 1e6; default: run until interrupted).
    #[arg(long, value_parser = crate::limits::positive(1e6))]
    pub stop_after_idle: Option<f64>,
}

fn parse_ahead(s: &str) -> Result<Ahead, String> {
    if s == "auto" {
        return Ok(Ahead::Auto { fallback: 0.1 });
    }
    let v = crate::limits::non_negative(400.0)(s)
        .map_err(|e| format!("{e} (milliseconds, or `auto`)"))?;
    Ok(Ahead::Fixed(v / 1e3))
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// The model with the checkpoint's settings, as `neft predict` loads it.
pub fn load_predictor(
    checkpoint: &std::path::Path,
    threads: usize,
    precision: Option<model::Precision>,
    period: Option<f64>,
) -> anyhow::Result<(model::Predictor, f64)> {
    model::runtime::configure_threads();
    let pred = model::Predictor::load(checkpoint)?;
    pred.net().set_eval_threads(threads);
    pred.net()
        .set_precision(crate::cmd::predict::checkpoint_precision(
            checkpoint, precision,
        )?);
    let period = match period {
        Some(p) => {
            model::config::check_period(p)?;
            p
        }
        None if pred.config().windows == 1 => 0.0,
        None => anyhow::bail!(
            "{}: a {}-window model needs --period (cycle period in 25 Hz frames)",
            checkpoint.display(),
            pred.config().windows
        ),
    };
    Ok((pred, period))
}

/// How often the live view's snapshot is renewed.
const VIEW_EVERY: Duration = Duration::from_millis(40);

/// Datagrams taken before the forecasts due are run, at most: the wait a
/// performer's answer may have behind others'.
const MAX_DRAIN: usize = 256;

/// Send `out` from its performer's own socket (made on first use).
fn send_out(
    outs: &mut HashMap<SocketAddr, UdpSocket>,
    send: &SocketAddr,
    out: &live::server::Output,
) -> anyhow::Result<()> {
    let sock = match outs.entry(out.performer) {
        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
        std::collections::hash_map::Entry::Vacant(e) => e.insert(sender_socket(send, None)?),
    };
    // A receiver that is not there is not the performer's fault.
    if let Err(e) = sock.send_to(&out.bytes, send) {
        tracing::debug!("sending to {send}: {e}");
    }
    Ok(())
}

pub fn run(a: &ServeArgs) -> anyhow::Result<()> {
    let listen = resolve("--listen", &a.listen)?;
    let send = resolve("--send", &a.send)?;
    let (pred, period) = load_predictor(&a.checkpoint, a.threads, a.precision, a.period)?;
    let forecaster = ModelForecaster {
        predictor: &pred,
        period_25hz: period,
    };
    let socket =
        UdpSocket::bind(listen).with_context(|| format!("--listen {listen}: cannot bind"))?;
    socket.set_read_timeout(Some(Duration::from_millis(50)))?;
    let mut server = Server::new(ServerConfig {
        ahead: a.ahead,
        max_performers: a.max_performers,
        silence_s: a.silence,
        max_rate_hz: a.max_rate,
        predict_every: a.predict_every,
    });
    eprintln!(
        "{}: listening on {} (VMC), sending to {send}, ahead {}",
        pred.config().name(),
        socket.local_addr()?,
        match a.ahead {
            Ahead::Fixed(s) => format!("{:.0} ms", s * 1e3),
            Ahead::Auto { .. } => "auto".into(),
        }
    );
    // The live view: the loop hands it what the server saw, and a snapshot at
    // most every VIEW_EVERY for the page's thread to serve.
    let mut live_view = match &a.view {
        Some(addr) => {
            let addr = resolve("--view", addr)?;
            let v = live::view::View::default();
            // The page has JSON to read before the first performer arrives.
            let shared = view::Shared::default();
            shared.set(serde_json::to_string(&v.snapshot())?);
            let bound = view::start(addr, shared.clone())?;
            server.watch();
            eprintln!("live view on http://{bound}/");
            Some((v, shared, Instant::now()))
        }
        None => None,
    };
    let mut outs: HashMap<SocketAddr, UdpSocket> = HashMap::new();
    // One byte more than a datagram may hold, so that an oversized one is seen.
    let mut buf = vec![0u8; MAX_DATAGRAM + 1];
    let mut costs: Vec<f64> = Vec::new();
    let mut last_datagram = Instant::now();
    let mut datagrams = 0u64;
    // Datagrams are taken as they come until none is waiting (at most
    // MAX_DRAIN), then the forecasts of every performer due run as one batched
    // forward pass and the answers go out.
    let mut drained = 0usize;
    let mut cycle_start: Option<Instant> = None;
    let mut nonblocking = false;
    loop {
        let received = socket.recv_from(&mut buf);
        let mut idle = false;
        match received {
            Ok((n, from)) => {
                datagrams += 1;
                last_datagram = Instant::now();
                cycle_start.get_or_insert_with(Instant::now);
                drained += 1;
                let need = forecaster.history_frames();
                let t0 = Instant::now();
                if let Some(out) = server.ingest(from, &buf[..n], unix_now(), need) {
                    send_out(&mut outs, &send, &out)?;
                    if out.predicted {
                        // Answered from the performer's current prediction.
                        costs.push(t0.elapsed().as_secs_f64() * 1e3);
                    }
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                idle = true
            }
            // ICMP errors of earlier sends surface here on some systems.
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {}
            Err(e) => return Err(e).context(format!("receiving on {listen}")),
        }
        if server.due() > 0 && (idle || drained >= MAX_DRAIN) {
            let flushed = server.flush(&forecaster);
            let ms = cycle_start
                .take()
                .map_or(0.0, |t| t.elapsed().as_secs_f64() * 1e3);
            for out in &flushed {
                send_out(&mut outs, &send, out)?;
                if out.predicted {
                    costs.push(ms);
                }
            }
            // Bounded: the latest million costs.
            if costs.len() > 1_000_000 {
                costs.drain(..500_000);
            }
            drained = 0;
        } else if idle {
            cycle_start = None;
            drained = 0;
        }
        // Waiting for the next datagram only when nothing is due (the mode
        // changed only when that does).
        let due = server.due() > 0;
        if due != nonblocking {
            socket.set_nonblocking(due)?;
            nonblocking = due;
        }
        let gone = server.expire(unix_now());
        for g in &gone {
            outs.remove(g);
        }
        if let Some((v, shared, last)) = live_view.as_mut() {
            for (from, seen) in server.take_seen() {
                match seen {
                    live::server::Seen::Frame(s) => v.received(from, &s),
                    live::server::Seen::Answer(a) => v.answered(from, &a),
                }
            }
            for g in &gone {
                v.forget(g);
            }
            if last.elapsed() >= VIEW_EVERY || !gone.is_empty() {
                shared.set(serde_json::to_string(&v.snapshot())?);
                *last = Instant::now();
            }
        }
        if let Some(idle) = a.stop_after_idle {
            if last_datagram.elapsed().as_secs_f64() >= idle {
                break;
            }
        }
    }
    costs.sort_by(f64::total_cmp);
    let refused: serde_json::Map<String, serde_json::Value> = Reason::ALL
        .iter()
        .map(|&r| (r.name().to_string(), server.counts.get(r).into()))
        .collect();
    let summary = serde_json::json!({
        "datagrams": datagrams,
        "performers_seen": server.performers_seen,
        "performers_now": server.performers().count(),
        "predicted_frames": costs.len(),
        "processing_ms": {
            "p50": percentile(&costs, 0.5),
            "p99": percentile(&costs, 0.99),
            "max": costs.last().copied().unwrap_or(f64::NAN),
        },
        "counts": refused,
    });
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
