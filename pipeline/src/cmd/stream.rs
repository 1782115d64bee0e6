//! `neft stream`: play a sequence as a VMC performer over UDP, through an
//! emulated network link (delay, jitter, loss, reordering; seeded).
//!
//! With `--clock real` frame `i` leaves at `i / rate` seconds after the start and
//! is delivered when the link says; each bundle's time tag is the sender's wall
//! clock when the frame was made, which lets `neft serve --ahead auto` measure the
//! delay. With `--clock virtual` nothing waits on the sequence's time: packets go
//! out in the link's arrival order, `--gap-us` apart (a loopback receiver's
//! socket buffer holds only a few dozen frames), and `/VMC/Ext/T` carries the
//! sequence time as always.

use anyhow::Context;
use export::skeletal::{SkeletalFrame, SkeletalMotion};
use live::link::{Link, LinkConfig};
use live::vmc::{self, Bones, Transform};
use motion::dataset::SequenceId;
use std::collections::BinaryHeap;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

#[derive(clap::Args, Clone, Debug)]
pub struct StreamArgs {
    /// Data folder (Human3.6M layout) holding --sequence.
    #[arg(long, requires = "sequence", conflicts_with = "bvh")]
    pub data: Option<PathBuf>,
    /// The sequence to play, e.g. S5/walking_1.
    #[arg(long, requires = "data")]
    pub sequence: Option<SequenceId>,
    /// A BVH on the Human3.6M skeleton in mm (as `neft export` writes), instead of --data.
    #[arg(long, required_unless_present = "data")]
    pub bvh: Option<PathBuf>,
    /// Where to send: HOST:PORT.
    #[arg(long)]
    pub to: String,
    /// Frames per second sent (1 to 1000; the sequence is resampled).
    #[arg(long, default_value_t = 50.0, value_parser = crate::limits::positive(1000.0))]
    pub rate: f64,
    /// One-way delay of the emulated link (ms, 0 to 10000).
    #[arg(long, default_value_t = 0.0, value_parser = crate::limits::non_negative(10_000.0))]
    pub delay: f64,
    /// Jitter: each packet's delay is --delay ± this, uniform (ms, 0 to 10000).
    #[arg(long, default_value_t = 0.0, value_parser = crate::limits::non_negative(10_000.0))]
    pub jitter: f64,
    /// Probability that a packet is lost (0 to 1).
    #[arg(long, default_value_t = 0.0, value_parser = crate::limits::non_negative(1.0))]
    pub loss: f64,
    /// Probability that a packet is held back behind later ones (0 to 1).
    #[arg(long, default_value_t = 0.0, value_parser = crate::limits::non_negative(1.0))]
    pub reorder: f64,
    /// Seed of the link's draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// real: frames leave at the sequence's pace; virtual: as fast as --gap-us allows.
    #[arg(long, default_value = "real", value_parser = ["real", "virtual"])]
    pub clock: String,
    /// Gap between packets under --clock virtual (µs, 0 to 1000000).
    #[arg(long, default_value_t = 1000, value_parser = crate::limits::count(0, 1_000_000))]
    pub gap_us: usize,
    /// Send at most this many frames (1 to 100000000; default: the whole sequence).
    #[arg(long, value_parser = crate::limits::count(1, 100_000_000))]
    pub frames: Option<usize>,
    /// Local address to send from (default: an ephemeral port on loopback for a
    /// loopback target, else on every interface).
    #[arg(long)]
    pub bind: Option<String>,
    /// Sender time of the first frame (s, 0 to 1e6).
    #[arg(long, default_value_t = 0.0, value_parser = crate::limits::non_negative(1e6))]
    pub start_time: f64,
}

/// `HOST:PORT` resolved, naming the flag in errors.
pub fn resolve(flag: &str, s: &str) -> anyhow::Result<SocketAddr> {
    s.to_socket_addrs()
        .with_context(|| format!("{flag} {s}: expected HOST:PORT"))?
        .next()
        .ok_or_else(|| anyhow::anyhow!("{flag} {s}: the name resolves to no address"))
}

/// A socket to send to `to` from: `bind`, else an ephemeral port on loopback for
/// a loopback target (nothing else can reach it), else on every interface.
pub fn sender_socket(to: &SocketAddr, bind: Option<SocketAddr>) -> anyhow::Result<UdpSocket> {
    let local = bind.unwrap_or_else(|| match (to.is_ipv4(), to.ip().is_loopback()) {
        (true, true) => "127.0.0.1:0".parse().expect("an address"),
        (true, false) => "0.0.0.0:0".parse().expect("an address"),
        (false, true) => "[::1]:0".parse().expect("an address"),
        (false, false) => "[::]:0".parse().expect("an address"),
    });
    UdpSocket::bind(local).with_context(|| format!("cannot bind a UDP socket on {local}"))
}

/// The motion to play, at its own rate, root kept.
fn load(a: &StreamArgs) -> anyhow::Result<(String, SkeletalMotion)> {
    if let (Some(data), Some(seq)) = (&a.data, &a.sequence) {
        let path = seq.path_in(data);
        let m = motion::format::read_motion(&path)?;
        anyhow::ensure!(!m.is_empty(), "{}: no frames", path.display());
        return Ok((seq.to_string(), export::skeletal::from_motion(&m, 1, true)));
    }
    let path = a.bvh.as_ref().expect("clap requires --data or --bvh");
    let bvh = export::bvh_reader::Bvh::read(path)?;
    let poses = bvh.h36m_positions()?;
    let rate = bvh.rate_hz();
    let motion = export::ik::solve(&poses, 1.0 / rate, &path.display().to_string())?;
    Ok((path.display().to_string(), motion))
}

/// The frame at `t` seconds: rotations slerped, the root lerped.
pub fn frame_at(m: &SkeletalMotion, t: f64) -> SkeletalFrame {
    let f = (t / m.frame_time).max(0.0);
    let i = (f.floor() as usize).min(m.len() - 1);
    let j = (i + 1).min(m.len() - 1);
    let w = (f - i as f64).clamp(0.0, 1.0);
    if w < 1e-9 || i == j {
        return m.frames[i];
    }
    let (a, b) = (&m.frames[i], &m.frames[j]);
    let mut out = *a;
    for (k, r) in out.rotations.iter_mut().enumerate() {
        *r = a.rotations[k].slerp(b.rotations[k], w);
    }
    out.root_translation = a.root_translation.lerp(b.root_translation, w);
    out
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// A packet waiting in the emulated link, earliest arrival first.
struct InFlight {
    arrival: f64,
    index: usize,
    bytes: Vec<u8>,
}
impl PartialEq for InFlight {
    fn eq(&self, o: &Self) -> bool {
        self.arrival == o.arrival && self.index == o.index
    }
}
impl Eq for InFlight {}
impl PartialOrd for InFlight {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for InFlight {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        o.arrival
            .total_cmp(&self.arrival)
            .then(o.index.cmp(&self.index))
    }
}

pub fn run(a: &StreamArgs) -> anyhow::Result<()> {
    let to = resolve("--to", &a.to)?;
    let bind = a
        .bind
        .as_deref()
        .map(|b| resolve("--bind", b))
        .transpose()?;
    let (name, motion) = load(a)?;
    let duration = (motion.len() - 1) as f64 * motion.frame_time;
    let interval = 1.0 / a.rate;
    let mut count = (duration * a.rate + 1e-9).floor() as usize + 1;
    if let Some(n) = a.frames {
        count = count.min(n);
    }
    let socket = sender_socket(&to, bind)?;
    let virtual_clock = a.clock == "virtual";
    let mut link = Link::new(LinkConfig {
        delay_s: a.delay / 1e3,
        jitter_s: a.jitter / 1e3,
        loss: a.loss,
        reorder: a.reorder,
        seed: a.seed,
    });
    eprintln!(
        "{name}: {count} frames at {} Hz to {to} from {} ({} clock)",
        a.rate,
        socket.local_addr()?,
        a.clock
    );
    let start = Instant::now();
    let start_unix = unix_now();
    let mut heap = BinaryHeap::new();
    let (mut sent, mut lost) = (0usize, 0usize);
    let send = |p: InFlight, sent: &mut usize| -> anyhow::Result<()> {
        if !virtual_clock {
            let due = Duration::from_secs_f64(p.arrival.max(0.0));
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
        } else if a.gap_us > 0 {
            std::thread::sleep(Duration::from_micros(a.gap_us as u64));
        }
        socket
            .send_to(&p.bytes, to)
            .with_context(|| format!("sending to {to}"))?;
        *sent += 1;
        Ok(())
    };
    for i in 0..count {
        let t = i as f64 * interval;
        // Everything due before this frame leaves goes first.
        while heap.peek().is_some_and(|p: &InFlight| p.arrival <= t) {
            send(heap.pop().expect("peeked"), &mut sent)?;
        }
        if !virtual_clock {
            let due = Duration::from_secs_f64(t);
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        let frame = frame_at(&motion, t);
        let stamp = (!virtual_clock).then_some(start_unix + t);
        let bytes = vmc::encode_frame(
            "root",
            &Transform::IDENTITY,
            &Bones::from_skeletal(&frame),
            a.start_time + t,
            stamp,
        );
        match link.arrival(t, interval) {
            Some(arrival) => heap.push(InFlight {
                arrival,
                index: i,
                bytes,
            }),
            None => lost += 1,
        }
    }
    while let Some(p) = heap.pop() {
        send(p, &mut sent)?;
    }
    eprintln!("{name}: {sent} frames sent, {lost} lost on the emulated link");
    Ok(())
}
