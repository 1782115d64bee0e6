//! `neft stream` → `neft serve` → a receiver here, over loopback UDP with the
//! virtual clock: frames pass through until a performer's history is full, then
//! the pose received for `t + ahead` is `neft predict`'s on the same history put
//! through the same IK (within 1 mm); two performers stay apart; silent
//! performers are dropped; hostile datagrams are counted and never stop it.

use live::vmc::{self, BoneState};
use motion::fk::Pose;
use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn neft() -> Command {
    Command::new(env!("CARGO_BIN_EXE_neft"))
}

fn ok(o: std::process::Output, what: &str) -> String {
    assert!(
        o.status.success(),
        "{what}\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

/// Real Human3.6M data where it is, else the synthetic set (same layout).
fn data() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        if let Some(d) = testkit::h36m_dir() {
            return d;
        }
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("synth-serve");
        ok(
            neft()
                .args(["synth", "--out", dir.to_str().unwrap(), "--seed", "4"])
                .output()
                .unwrap(),
            "synth",
        );
        dir
    })
}

/// A tiny model trained in seconds (its predictions are poor, but they are the
/// model's: the test compares the service with `neft predict`, not with the truth).
fn checkpoint() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("ckpt-serve");
        let _ = std::fs::remove_dir_all(&dir);
        let synth = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("synth-serve-train");
        if !synth.join("anchors.csv").is_file() {
            ok(
                neft()
                    .args(["synth", "--out", synth.to_str().unwrap(), "--seed", "4"])
                    .output()
                    .unwrap(),
                "synth",
            );
        }
        ok(
            neft()
                .args(["train", "--data", synth.to_str().unwrap()])
                .args(["--out", dir.to_str().unwrap(), "--epochs", "1"])
                .args(["--skip", "400", "--val-skip", "400", "--hidden", "8"])
                .args(["--stages", "1", "--conv-channels", "8", "--batch", "16"])
                .arg("--quiet")
                .output()
                .unwrap(),
            "train",
        );
        dir
    })
}

/// A running `neft serve` and the address it listens on.
struct Serve {
    child: Child,
    addr: SocketAddr,
    stderr: std::sync::mpsc::Receiver<String>,
}

impl Serve {
    fn start(send: SocketAddr, extra: &[&str]) -> Serve {
        let mut child = neft()
            .args(["serve", "--checkpoint", checkpoint().to_str().unwrap()])
            .args(["--listen", "127.0.0.1:0", "--send", &send.to_string()])
            .args(extra)
            .env("NEFT_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let err = BufReader::new(child.stderr.take().unwrap());
        std::thread::spawn(move || {
            for line in err.lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let line = rx.recv_timeout(Duration::from_secs(60)).unwrap();
        let addr = line
            .split("listening on ")
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .unwrap_or_else(|| panic!("no address in {line:?}"))
            .parse()
            .unwrap();
        Serve {
            child,
            addr,
            stderr: rx,
        }
    }

    /// Wait for it to stop by itself (--stop-after-idle): its summary and stderr.
    fn finish(mut self) -> (serde_json::Value, String) {
        let status = self.child.wait().unwrap();
        let mut out = String::new();
        std::io::Read::read_to_string(&mut self.child.stdout.take().unwrap(), &mut out).unwrap();
        let err: Vec<String> = self.stderr.try_iter().collect();
        let err = err.join("\n");
        assert!(status.success(), "serve failed: {err}");
        (serde_json::from_str(&out).unwrap(), err)
    }
}

/// Run `neft stream` to the end; returns the address it sent from.
fn stream(to: SocketAddr, sequence: &str, extra: &[&str]) -> std::thread::JoinHandle<SocketAddr> {
    let mut cmd = neft();
    cmd.args(["stream", "--data", data().to_str().unwrap()])
        .args(["--sequence", sequence, "--to", &to.to_string()])
        .args(extra);
    if !extra.contains(&"--clock") {
        cmd.args(["--clock", "virtual", "--gap-us", "2000"]);
    }
    std::thread::spawn(move || {
        let o = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "stream failed: {err}");
        err.split(" from ")
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .unwrap()
            .parse()
            .unwrap()
    })
}

/// Every datagram arriving until `quiet` passes without one (the first may take
/// up to 30 s: a sender starting on a busy machine).
fn receive_all(rx: &UdpSocket, quiet: Duration) -> Vec<(SocketAddr, Vec<u8>)> {
    rx.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut out = Vec::new();
    let mut buf = vec![0u8; 70_000];
    while let Ok((n, from)) = rx.recv_from(&mut buf) {
        out.push((from, buf[..n].to_vec()));
        rx.set_read_timeout(Some(quiet)).unwrap();
    }
    out
}

/// The 25 Hz root-zeroed history `neft predict` reads, from `neft fk`.
fn fk_lines(sequence: &str) -> String {
    let file = data().join(format!("{sequence}.txt"));
    ok(
        neft()
            .args(["fk", file.to_str().unwrap(), "--every", "2"])
            .output()
            .unwrap(),
        "fk",
    )
}

/// `neft predict`'s blocks of 10 poses, one block per full history.
fn predictions(fk: &str, lines: usize) -> Vec<Vec<Pose>> {
    let mut child = neft()
        .args(["predict", "--checkpoint", checkpoint().to_str().unwrap()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let input: String = fk.lines().take(lines).map(|l| format!("{l}\n")).collect();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = ok(child.wait_with_output().unwrap(), "predict");
    out.split("\n\n")
        .filter(|b| !b.trim().is_empty())
        .map(|b| {
            b.lines()
                .map(|l| {
                    let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
                    std::array::from_fn(|j| glam::DVec3::new(v[3 * j], v[3 * j + 1], v[3 * j + 2]))
                })
                .collect()
        })
        .collect()
}

fn worst(a: &Pose, b: &Pose) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x - *y).length())
        .fold(0.0, f64::max)
}

/// The received bones through forward kinematics, the VMC root left out.
fn bone_positions(d: &vmc::Datagram) -> Pose {
    let mut state = BoneState::default();
    let mut d = d.clone();
    d.root = None;
    state.merge(&d);
    state.world_frame().positions()
}

const AHEAD_MS: f64 = 200.0;
/// Raw 50 Hz frames sent per performer: 98 before the history of 50 frames at
/// 25 Hz is full, then 62 predicted.
const FRAMES: usize = 160;
/// Answers with T before this are passed through (the last at 1.94 s); the
/// first predicted one is for 1.96 s + ahead.
const THROUGH_BEFORE_S: f64 = 2.0;

#[test]
fn served_predictions_equal_neft_predict_through_the_same_ik() {
    let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let serve = Serve::start(
        rx.local_addr().unwrap(),
        &[
            "--ahead",
            "200",
            "--max-rate",
            "5000",
            "--threads",
            "1",
            "--stop-after-idle",
            "3",
        ],
    );
    let frames = FRAMES.to_string();
    // Two performers at once: different sequences and clocks.
    let a = stream(serve.addr, "S5/walking_1", &["--frames", &frames]);
    let b = stream(
        serve.addr,
        "S5/walking_2",
        &["--frames", &frames, "--start-time", "100"],
    );
    let got = receive_all(&rx, Duration::from_secs(2));
    let (a, b) = (a.join().unwrap(), b.join().unwrap());
    assert_ne!(a, b);
    let (summary, err) = serve.finish();

    // Outputs by the server socket they came from: one per performer.
    let mut by_source: HashMap<SocketAddr, Vec<vmc::Datagram>> = HashMap::new();
    for (from, bytes) in &got {
        by_source
            .entry(*from)
            .or_default()
            .push(vmc::decode(bytes).unwrap());
    }
    assert_eq!(by_source.len(), 2, "{summary}");
    // A frame waiting for its forecast that the same performer's next frame
    // overtakes (a busy machine) is counted and answered by the later one.
    let superseded = summary["counts"]["superseded"]
        .as_u64()
        .unwrap_or_else(|| panic!("no superseded count: {summary}")) as usize;
    let mut answered = 0;
    for (sequence, start) in [("S5/walking_1", 0.0), ("S5/walking_2", 100.0)] {
        // The source whose frames carry this performer's clock.
        let outs = by_source
            .values()
            .find(|v| (v[0].time.unwrap() - start).abs() < 1.0)
            .unwrap_or_else(|| panic!("no output for {sequence}"));
        assert!(
            outs.iter()
                .all(|d| (d.time.unwrap() - start) > -1e-3 && d.time.unwrap() - start < 5.0),
            "{sequence}: frames of the other performer mixed in"
        );
        answered += outs.len();
        let fk = fk_lines(sequence);
        let truth: Vec<Pose> = fk
            .lines()
            .map(|l| {
                let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
                std::array::from_fn(|j| glam::DVec3::new(v[3 * j], v[3 * j + 1], v[3 * j + 2]))
            })
            .collect();
        let blocks = predictions(&fk, FRAMES / 2);
        let (mut compared, mut passed, mut last) = (0, 0, None);
        for d in outs {
            let t = d.time.unwrap() - start;
            // Which frame this answers: passed through, T is the sender's own
            // time (frames 0–97, T < 1.96 s); predicted, T is the frame's time
            // plus ahead (from 2.16 s on).
            let through = t < THROUGH_BEFORE_S;
            let k = if through {
                t / 0.02
            } else {
                (t - AHEAD_MS / 1e3) / 0.02
            };
            let i = k.round() as usize;
            assert!(
                (k - i as f64).abs() < 1e-3,
                "{sequence}: T {t} is no frame's"
            );
            assert!(
                last.is_none_or(|l| i > l),
                "{sequence} frame {i}: out of order"
            );
            last = Some(i);
            if through {
                assert!(i < 98, "{sequence} frame {i}: passed through");
                passed += 1;
                if i.is_multiple_of(2) {
                    // A body: the right leg's chain (hip, knee, ankle) is a
                    // leg's length whatever its pose (a bent knee brings the
                    // foot nearer the hips, not the chain shorter).
                    let p = bone_positions(d);
                    let leg: f64 = (0..3).map(|j| (p[j + 1] - p[j]).length()).sum();
                    assert!(
                        leg > 800.0,
                        "{sequence} frame {i}: not a body (leg {leg} mm)"
                    );
                }
                continue;
            }
            assert!((98..FRAMES).contains(&i), "{sequence} frame {i}: predicted");
            if !i.is_multiple_of(2) {
                continue;
            }
            // History ends at 25 Hz frame i/2; the first full one ends at 49.
            let block = &blocks[i / 2 - 49];
            let expected = export::ik::solve_frame(&block[4], "predict", 0)
                .unwrap()
                .positions();
            let e = worst(&bone_positions(d), &expected);
            assert!(e < 1.0, "{sequence} frame {i}: {e} mm from neft predict");
            // The model's pose, not the truth it aims at.
            assert!(worst(&expected, &truth[i / 2 + 5]) > 1.0);
            compared += 1;
        }
        // Every frame passed through (none waits for a forecast), and at
        // least half the predicted ones compared even on a busy machine.
        assert_eq!(
            passed, 98,
            "{sequence}: every frame before the history is full"
        );
        assert!(
            compared >= (FRAMES - 98) / 4,
            "{sequence}: {compared} of {} predictions compared ({superseded} superseded)",
            (FRAMES - 98) / 2
        );
    }
    assert_eq!(
        answered + superseded,
        2 * FRAMES,
        "every frame answered or counted superseded: {summary}"
    );
    // Both dropped after 2 s of silence, and said so.
    assert_eq!(summary["performers_seen"], 2, "{summary}");
    assert_eq!(summary["counts"]["dropped"], 2, "{summary}");
    assert_eq!(summary["performers_now"], 0);
    for addr in [a, b] {
        assert!(
            err.contains(&format!("{addr}: performer dropped after 2.0 s of silence")),
            "{err}"
        );
    }
}

/// Datagrams from one address, as fast as the socket takes them.
fn send_all(to: SocketAddr, packets: &[Vec<u8>]) -> SocketAddr {
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    for p in packets {
        s.send_to(p, to).unwrap();
        // The server's socket buffer holds a few dozen datagrams.
        std::thread::sleep(Duration::from_micros(200));
    }
    s.local_addr().unwrap()
}

fn rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .unwrap()
        .parse()
        .unwrap()
}

fn message(addr: &str, args: Vec<rosc::OscType>) -> rosc::OscPacket {
    rosc::OscPacket::Message(rosc::OscMessage {
        addr: addr.into(),
        args,
    })
}

fn bundle(content: Vec<rosc::OscPacket>) -> Vec<u8> {
    rosc::encoder::encode(&rosc::OscPacket::Bundle(rosc::OscBundle {
        timetag: rosc::OscTime {
            seconds: 0,
            fractional: 1,
        },
        content,
    }))
    .unwrap()
}

fn bone(name: &str, v: [f32; 7]) -> rosc::OscPacket {
    let mut args = vec![rosc::OscType::String(name.into())];
    args.extend(v.iter().map(|&x| rosc::OscType::Float(x)));
    message("/VMC/Ext/Bone/Pos", args)
}

fn time(t: f32) -> rosc::OscPacket {
    message("/VMC/Ext/T", vec![rosc::OscType::Float(t)])
}

#[test]
fn hostile_datagrams_are_counted_and_the_service_goes_on() {
    use rosc::OscType::{Float, Int, String as S};
    let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let serve = Serve::start(
        rx.local_addr().unwrap(),
        &[
            "--ahead",
            "100",
            "--stop-after-idle",
            "3",
            "--max-rate",
            "200",
        ],
    );
    let to = serve.addr;
    let pid = serve.child.id();
    let good = bundle(vec![
        time(1.0),
        bone("Hips", [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
    ]);
    // Not OSC, truncated OSC, a bundle whose sizes lie.
    let mut lying = good.clone();
    lying[16..20].copy_from_slice(&1000i32.to_be_bytes());
    send_all(
        to,
        &[
            b"hello".to_vec(),
            good[..good.len() - 5].to_vec(),
            lying,
            vec![],
        ],
    );
    // Unknown bones, NaN and inf, a zero quaternion, a position 1e30 m away,
    // arguments of the wrong type, a time of NaN.
    send_all(
        to,
        &[
            bundle(vec![time(1.0), bone("Tail", [0., 0., 0., 0., 0., 0., 1.])]),
            bundle(vec![
                time(1.1),
                bone("Hips", [f32::NAN, 0., 0., 0., 0., 0., 1.]),
            ]),
            bundle(vec![
                time(1.2),
                bone("Head", [0., 0., 0., f32::INFINITY, 0., 0., 1.]),
            ]),
            bundle(vec![time(1.3), bone("Head", [0.0; 7])]),
            bundle(vec![
                time(1.4),
                bone("Hips", [1e30, 0., 0., 0., 0., 0., 1.]),
            ]),
            bundle(vec![
                time(1.5),
                message("/VMC/Ext/Bone/Pos", vec![Int(3), S("x".into())]),
            ]),
            bundle(vec![time(f32::NAN)]),
        ],
    );
    // The largest datagram UDP carries, packed with 5,000 messages (a bundle of
    // 10⁶ messages does not fit one; the cap of 1,024 refuses it unread).
    let many = bundle((0..5000).map(|_| message("/a", vec![])).collect());
    assert!(many.len() <= 65_507 && many.len() > 50_000);
    // Bundles nested 2,000 deep (a decoder recursing on them would overflow its stack).
    let mut deep = message("/VMC/Ext/OK", vec![Int(1)]);
    for _ in 0..2000 {
        deep = rosc::OscPacket::Bundle(rosc::OscBundle {
            timetag: rosc::OscTime {
                seconds: 0,
                fractional: 1,
            },
            content: vec![deep],
        });
    }
    let deep = rosc::encoder::encode(&deep).unwrap();
    send_all(to, &[many, deep]);
    // A clock that jumps back 50 s, then a repeated frame.
    send_all(
        to,
        &[
            bundle(vec![
                time(100.0),
                bone("Hips", [0., 1., 0., 0., 0., 0., 1.]),
            ]),
            bundle(vec![time(50.0), bone("Hips", [0., 1., 0., 0., 0., 0., 1.])]),
            bundle(vec![time(50.0), bone("Hips", [0., 1., 0., 0., 0., 0., 1.])]),
        ],
    );
    // A flood from one address: 3,000 frames in well under the second that
    // --max-rate 200 allows 200 of (plus its one-second burst).
    let flood: Vec<Vec<u8>> = (0..3000)
        .map(|i| {
            bundle(vec![
                time(i as f32 * 0.04),
                bone("Hips", [0., 1., 0., 0., 0., 0., 1.0f32]),
            ])
        })
        .collect();
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    let t0 = Instant::now();
    for p in &flood {
        s.send_to(p, to).unwrap();
        std::thread::sleep(Duration::from_micros(100));
    }
    let flood_s = t0.elapsed().as_secs_f64();
    // Meanwhile a real performer is still served, predictions included.
    // (At its real pace: --max-rate 200 would refuse a virtual clock's 500 frames/s.)
    // What the flood's admitted frames were answered with, read and set aside.
    receive_all(&rx, Duration::from_millis(500));
    let real = stream(to, "S5/walking_1", &["--frames", "140", "--clock", "real"]);
    let got = receive_all(&rx, Duration::from_secs(1));
    let real_addr = real.join().unwrap();
    let hwm = rss_kib(pid);
    let _ = Float(0.0);
    let (summary, err) = serve.finish();
    let c = &summary["counts"];
    for reason in [
        "malformed",
        "too_large",
        "unknown_bone",
        "not_finite",
        "out_of_range",
        "bad_arguments",
        "clock_back",
        "out_of_order",
        "rate_limited",
        "dropped",
    ] {
        assert!(
            c[reason].as_u64().unwrap() > 0,
            "{reason} not counted: {summary}"
        );
        assert!(err.contains(reason), "{reason} not logged: {err}");
    }
    assert!(c["malformed"].as_u64().unwrap() >= 3, "{summary}");
    assert!(c["too_large"].as_u64().unwrap() >= 2, "{summary}");
    // The flood: about --max-rate per second after a second's burst got in.
    let admitted = 3000 - c["rate_limited"].as_u64().unwrap();
    assert!(
        (admitted as f64) < 200.0 * (flood_s + 1.0) + 50.0,
        "{admitted} of 3000 admitted in {flood_s:.2} s"
    );
    // The real performer: passed through, then predicted.
    let mine: Vec<vmc::Datagram> = got
        .iter()
        .filter_map(|(_, b)| vmc::decode(b).ok())
        .filter(|d| d.bones[vmc::bone_index("LeftHand").unwrap()].is_some())
        .collect();
    let predicted = mine
        .iter()
        .enumerate()
        .filter(|(i, d)| (d.time.unwrap() - *i as f64 * 0.02 - 0.1).abs() < 1e-3)
        .count();
    assert!(
        mine.len() >= 140,
        "{} frames of {real_addr} answered",
        mine.len()
    );
    assert!(predicted >= 40, "{predicted} predicted");
    // Bounded memory: a tiny model, a few performers, whatever was thrown at it.
    assert!(hwm < 400 * 1024, "peak RSS {hwm} KiB");
    // Log lines are bounded too: the flood did not echo one line per datagram.
    assert!(
        err.lines().count() < 200,
        "{} log lines",
        err.lines().count()
    );
}

#[test]
fn bad_flags_are_named_before_anything_listens() {
    for (args, want) in [
        (vec!["--ahead", "500"], "--ahead"),
        (vec!["--ahead", "soon"], "--ahead"),
        (vec!["--max-performers", "0"], "--max-performers"),
        (vec!["--silence", "NaN"], "--silence"),
    ] {
        let o = neft()
            .args(["serve", "--checkpoint", "nowhere", "--send", "127.0.0.1:9"])
            .args(&args)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        assert!(
            String::from_utf8_lossy(&o.stderr).contains(want),
            "{args:?}"
        );
    }
    let o = neft()
        .args(["serve", "--checkpoint", checkpoint().to_str().unwrap()])
        .args(["--send", "no-port-here"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--send no-port-here: expected HOST:PORT"));
    let o = neft()
        .args([
            "stream",
            "--data",
            data().to_str().unwrap(),
            "--sequence",
            "S5/walking_1",
        ])
        .args(["--to", "127.0.0.1:9", "--loss", "1.5"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--loss"));
}

/// One HTTP/1.1 exchange with the live view: the status line and the body.
fn http(addr: SocketAddr, request: &[u8]) -> (String, Vec<u8>) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request).unwrap();
    let mut reply = Vec::new();
    std::io::Read::read_to_end(&mut s, &mut reply).unwrap();
    let split = reply
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("a whole head");
    let head = String::from_utf8_lossy(&reply[..split]).to_string();
    (
        head.lines().next().unwrap_or("").to_string(),
        reply[split + 4..].to_vec(),
    )
}

/// A headless Chromium where one is installed (`scripts/setup.sh` installs
/// Debian's chromium-headless-shell).
fn chromium() -> Option<PathBuf> {
    ["chromium-headless-shell", "chromium", "chromium-browser"]
        .iter()
        .find_map(|name| {
            std::env::var_os("PATH").and_then(|paths| {
                std::env::split_paths(&paths)
                    .map(|d| d.join(name))
                    .find(|p| p.is_file())
            })
        })
}

/// `neft serve --view`: the page and its JSON show each performer as it arrived,
/// as shown without prediction (the frame of T − ahead) and as predicted for T,
/// with the running errors over the last 2 s; bad requests are refused; and a
/// headless Chromium draws the three skeletons, each in its own panel and colour.
/// Without Chromium the drawing is skipped, unless CI=true.
#[test]
fn the_live_view_draws_arrived_delayed_and_predicted_poses() {
    let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut serve = Serve::start(
        rx.local_addr().unwrap(),
        &[
            "--ahead",
            "200",
            "--max-rate",
            "5000",
            "--view",
            "127.0.0.1:0",
        ],
    );
    let line = serve.stderr.recv_timeout(Duration::from_secs(30)).unwrap();
    let view: SocketAddr = line
        .strip_prefix("live view on http://")
        .and_then(|r| r.strip_suffix('/'))
        .unwrap_or_else(|| panic!("no view address in {line:?}"))
        .parse()
        .unwrap();
    // A connection that sends nothing (as a browser's spare one) holds up no
    // other: the request below is answered while it is still open.
    let idle = std::net::TcpStream::connect(view).unwrap();
    // Before any performer: an empty list.
    let (status, body) = http(view, b"GET /state HTTP/1.1\r\nHost: x\r\n\r\n");
    idle.set_nonblocking(true).unwrap();
    let still_open = std::io::Read::read(&mut &idle, &mut [0u8; 1]);
    assert!(
        matches!(&still_open, Err(e) if e.kind() == std::io::ErrorKind::WouldBlock),
        "the idle connection was closed before another was answered: {still_open:?}"
    );
    drop(idle);
    assert_eq!(status, "HTTP/1.1 200 OK");
    let empty: serde_json::Value = serde_json::from_slice(&body)
        .unwrap_or_else(|e| panic!("no JSON before any performer ({e}): {body:?}"));
    assert_eq!(empty["performers"], serde_json::json!([]), "{empty}");
    assert_eq!(empty["parents"].as_array().map(|p| p.len()), Some(32));

    let sender = stream(serve.addr, "S5/walking_1", &["--frames", "300"])
        .join()
        .unwrap();
    let _ = receive_all(&rx, Duration::from_secs(1));
    // The snapshot is renewed every 40 ms: wait for the last frame (5.98 s).
    let deadline = Instant::now() + Duration::from_secs(20);
    let state = loop {
        let (_, body) = http(view, b"GET /state HTTP/1.1\r\nHost: x\r\n\r\n");
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap_or_default();
        if v["performers"][0]["t"].as_f64().is_some_and(|t| t > 5.9) {
            break v;
        }
        assert!(Instant::now() < deadline, "no full snapshot: {v}");
        std::thread::sleep(Duration::from_millis(50));
    };
    let parents = state["parents"].as_array().unwrap();
    assert_eq!(parents.len(), 32);
    assert_eq!(parents[0], -1);
    let perf = &state["performers"][0];
    assert_eq!(perf["performer"], sender.to_string());
    assert!(
        (perf["ahead_s"].as_f64().unwrap() - 0.2).abs() < 1e-9,
        "{perf}"
    );
    let pose = |k: &str| -> Vec<[f64; 3]> {
        perf[k]
            .as_array()
            .unwrap_or_else(|| panic!("no {k} pose: {perf}"))
            .iter()
            .map(|p| {
                let c: Vec<f64> = p
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                [c[0], c[1], c[2]]
            })
            .collect()
    };
    let (arrived, delayed, predicted) = (pose("arrived"), pose("delayed"), pose("predicted"));
    for p in [&arrived, &delayed, &predicted] {
        assert_eq!(p.len(), 32);
        assert!(p.iter().flatten().all(|v| v.is_finite()));
    }
    // Upright (y up, the head well above the feet), and three different poses.
    let head = arrived[15][1];
    let feet = arrived.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min);
    assert!(head - feet > 1000.0, "head {head}, feet {feet}");
    let gap = |a: &[[f64; 3]], b: &[[f64; 3]]| {
        a.iter()
            .zip(b)
            .map(|(p, q)| {
                ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
            })
            .sum::<f64>()
            / 32.0
    };
    assert!(gap(&arrived, &delayed) > 1.0 && gap(&arrived, &predicted) > 1.0);
    // Two seconds of frames at 50 Hz in the running errors.
    let n = perf["error_frames"].as_u64().unwrap();
    assert!((95..=101).contains(&n), "{n} frames in the running error");
    for k in ["error_predicted_mm", "error_delayed_mm"] {
        let e = perf[k].as_f64().unwrap();
        assert!(e > 1.0 && e < 500.0, "{k} {e}");
    }

    // The page, and what is refused.
    let (status, page) = http(view, b"GET / HTTP/1.1\r\nHost: x\r\n\r\n");
    assert_eq!(status, "HTTP/1.1 200 OK");
    assert!(String::from_utf8_lossy(&page).contains("<canvas"));
    assert_eq!(
        http(view, b"GET /nope HTTP/1.1\r\n\r\n").0,
        "HTTP/1.1 404 Not Found"
    );
    assert_eq!(
        http(view, b"POST /state HTTP/1.1\r\nContent-Length: 0\r\n\r\n").0,
        "HTTP/1.1 405 Method Not Allowed"
    );
    let mut long = b"GET / HTTP/1.1\r\nX: ".to_vec();
    long.extend(std::iter::repeat_n(b'a', 20_000));
    assert_eq!(
        http(view, &long).0,
        "HTTP/1.1 431 Request Header Fields Too Large"
    );
    assert_eq!(
        http(view, b"\x00\x01 garbage\r\n\r\n").0,
        "HTTP/1.1 400 Bad Request"
    );

    // Drawn by a real browser: each panel's skeleton in its colour.
    match chromium() {
        None => {
            let ci = std::env::var("CI").is_ok_and(|v| v == "true" || v == "1");
            assert!(
                !ci,
                "CI=true but no headless Chromium (scripts/setup.sh installs it)"
            );
            eprintln!("skipping the browser: no headless Chromium");
        }
        Some(browser) => {
            let dir = tempfile::tempdir().unwrap();
            let shot = dir.path().join("view.png");
            let o = Command::new(&browser)
                .args(["--no-sandbox", "--disable-gpu", "--window-size=960,420"])
                .arg("--virtual-time-budget=3000")
                .arg(format!("--screenshot={}", shot.display()))
                .arg(format!("http://{view}/"))
                .output()
                .unwrap();
            assert!(shot.is_file(), "{}", String::from_utf8_lossy(&o.stderr));
            let img = image::open(&shot).unwrap().into_rgb8();
            let third = img.width() / 3;
            let count = |panel: u32, want: fn(&image::Rgb<u8>) -> bool| {
                img.enumerate_pixels()
                    .filter(|(x, _, p)| x / third == panel && want(p))
                    .count()
            };
            let green = count(0, |p| p[1] > 150 && p[0] < 120 && p[2] < 140);
            let orange = count(1, |p| {
                p[0] > 180 && (110..=200).contains(&p[1]) && p[2] < 90
            });
            let red = count(2, |p| p[0] > 180 && p[1] < 90 && p[2] < 90);
            assert!(
                green > 300 && orange > 300 && red > 300,
                "pixels: {green} green, {orange} orange, {red} red"
            );
        }
    }
    let _ = serve.child.kill();
    let _ = serve.child.wait();
}
