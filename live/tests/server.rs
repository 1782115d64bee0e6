//! The server's state machine with dead reckoning standing in for the model (the
//! same code paths, no checkpoint needed): pass-through until the history is full,
//! performers kept apart, silence, clock jumps, floods, limits, bounded memory and
//! mutated datagrams.

use export::skeletal::from_motion;
use live::forecast::DeadReckoning;
use live::server::{Ahead, Server, ServerConfig};
use live::vmc::{self, Bones, Reason, Transform};
use std::net::SocketAddr;

const DR: DeadReckoning = DeadReckoning {
    history: 50,
    future: 10,
};

fn addr(port: u16) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], port))
}

/// 50 Hz frames of a walk (real data where present, else a synthetic sway).
fn frames(n: usize) -> Vec<export::skeletal::SkeletalFrame> {
    if let Some(dir) = testkit::h36m_dir() {
        let m = motion::format::read_motion(&dir.join("S5/walking_1.txt")).unwrap();
        return from_motion(&m, 1, true).frames[..n].to_vec();
    }
    (0..n)
        .map(|i| {
            let mut f = export::skeletal::SkeletalFrame::REST;
            f.root_translation = glam::DVec3::new(0.0, 900.0, i as f64 * 25.0);
            f.rotations[2] = glam::DQuat::from_rotation_x((i as f64 * 0.1).sin());
            f
        })
        .collect()
}

fn packet(f: &export::skeletal::SkeletalFrame, t: f64) -> Vec<u8> {
    vmc::encode_frame(
        "root",
        &Transform::IDENTITY,
        &Bones::from_skeletal(f),
        t,
        None,
    )
}

fn cfg(ahead: f64) -> ServerConfig {
    ServerConfig {
        ahead: Ahead::Fixed(ahead),
        ..ServerConfig::default()
    }
}

#[test]
fn passes_through_until_the_history_is_full_then_predicts_at_t_plus_ahead() {
    let fs = frames(140);
    let mut s = Server::new(cfg(0.12));
    for (i, f) in fs.iter().enumerate() {
        let t = i as f64 * 0.02;
        let bytes = packet(f, t);
        let out = s
            .receive(addr(1), &bytes, t, &DR)
            .expect("every frame answered");
        let d = vmc::decode(&out.bytes).unwrap();
        // 50 frames at 25 Hz are 98 frames at 50 Hz plus the one that completes them.
        if i < 98 {
            assert!(!out.predicted, "frame {i}");
            assert_eq!(out.bytes, bytes, "frame {i} passed through unchanged");
        } else {
            assert!(out.predicted, "frame {i}");
            assert!((d.time.unwrap() - (t + 0.12)).abs() < 1e-4);
        }
    }
    let p = s.performer(&addr(1)).unwrap();
    assert_eq!((p.passed, p.predicted), (98, 42));
}

#[test]
fn two_performers_are_kept_apart() {
    let fs = frames(120);
    let mut s = Server::new(cfg(0.1));
    for (i, f) in fs.iter().enumerate() {
        let t = i as f64 * 0.02;
        s.receive(addr(1), &packet(f, t), t, &DR);
        // The other performer stands still at rest, on its own clock.
        let rest = export::skeletal::SkeletalFrame::REST;
        s.receive(addr(2), &packet(&rest, 500.0 + t), t, &DR);
    }
    let (a, b) = (
        s.performer(&addr(1)).unwrap(),
        s.performer(&addr(2)).unwrap(),
    );
    assert_eq!(a.frames, 120);
    assert_eq!(b.frames, 120);
    let still = b.history();
    let rest = export::skeletal::SkeletalFrame::REST.positions();
    assert!(still.iter().all(|p| p == &still[0]));
    assert!((still[0][19] - rest[19]).length() < 1e-3);
    let moving = a.history();
    assert!((moving[0][3] - moving[40][3]).length() > 10.0);
    assert!(a.latest().unwrap().t < 10.0 && b.latest().unwrap().t > 500.0);
}

#[test]
fn silent_performers_are_dropped_and_start_over() {
    let fs = frames(120);
    let mut s = Server::new(cfg(0.1));
    for (i, f) in fs.iter().enumerate() {
        s.receive(
            addr(1),
            &packet(f, i as f64 * 0.02),
            10.0 + i as f64 * 0.02,
            &DR,
        );
    }
    let last = 10.0 + 119.0 * 0.02;
    assert!(s.expire(last + 1.9).is_empty());
    assert_eq!(s.expire(last + 2.0), vec![addr(1)]);
    assert_eq!(s.counts.get(Reason::Dropped), 1);
    assert!(s.performer(&addr(1)).is_none());
    // Back again: a new performer, passed through.
    let out = s
        .receive(addr(1), &packet(&fs[0], 0.0), last + 3.0, &DR)
        .unwrap();
    assert!(!out.predicted);
}

#[test]
fn clock_jumps_restart_and_repeats_are_ignored() {
    let fs = frames(130);
    let mut s = Server::new(cfg(0.1));
    for (i, f) in fs.iter().enumerate().take(110) {
        s.receive(
            addr(1),
            &packet(f, 50.0 + i as f64 * 0.02),
            i as f64 * 0.02,
            &DR,
        );
    }
    assert!(s.performer(&addr(1)).unwrap().predicted > 0);
    // Repeated and slightly older frames: ignored.
    assert!(s
        .receive(addr(1), &packet(&fs[109], 50.0 + 109.0 * 0.02), 2.3, &DR)
        .is_none());
    assert!(s
        .receive(addr(1), &packet(&fs[100], 50.0 + 100.0 * 0.02), 2.31, &DR)
        .is_none());
    assert_eq!(s.counts.get(Reason::OutOfOrder), 2);
    // The clock back by 40 s: the performer starts over (passed through again).
    let out = s
        .receive(addr(1), &packet(&fs[110], 10.0), 2.32, &DR)
        .unwrap();
    assert!(!out.predicted);
    assert_eq!(s.counts.get(Reason::ClockBack), 1);
    assert_eq!(s.performer(&addr(1)).unwrap().history().len(), 1);
    // Forward by 30 s with nothing between: starts over too.
    let out = s
        .receive(addr(1), &packet(&fs[111], 40.0), 2.34, &DR)
        .unwrap();
    assert!(!out.predicted);
    assert_eq!(s.counts.get(Reason::Gap), 1);
}

#[test]
fn floods_are_rate_limited_and_performers_capped() {
    let fs = frames(2);
    let mut s = Server::new(ServerConfig {
        max_rate_hz: 100.0,
        max_performers: 3,
        ..cfg(0.1)
    });
    // 10,000 frames in one second from one address: the burst and the rate get in.
    for i in 0..10_000 {
        let t = i as f64 * 1e-4;
        s.receive(addr(1), &packet(&fs[i % 2], t * 400.0), t, &DR);
    }
    let p = s.performer(&addr(1)).unwrap();
    assert!(p.frames <= 201, "{} admitted", p.frames);
    assert!(s.counts.get(Reason::RateLimited) >= 9_799);
    // Memory per performer is fixed by the history, whatever came in.
    assert!(p.history().len() <= 50);
    for port in 2..10 {
        s.receive(addr(port), &packet(&fs[0], 0.0), 1.0, &DR);
    }
    assert_eq!(s.performers().count(), 3);
    assert_eq!(s.counts.get(Reason::PerformerLimit), 6);
}

#[test]
fn asking_beyond_the_prediction_is_counted_and_clamped() {
    let fs = frames(110);
    // 400 ms ahead of a frame 20 ms past the grid: beyond the 10 predicted frames.
    let mut s = Server::new(cfg(0.4));
    for (i, f) in fs.iter().enumerate() {
        s.receive(addr(1), &packet(f, i as f64 * 0.02), i as f64 * 0.02, &DR);
    }
    assert!(s.counts.get(Reason::BeyondHorizon) > 0);
    assert!(s.performer(&addr(1)).unwrap().predicted > 0);
}

#[test]
fn mutated_datagrams_never_panic() {
    let fs = frames(120);
    let base = packet(&fs[60], 1.2);
    let mut s = Server::new(cfg(0.1));
    for (i, f) in fs.iter().enumerate() {
        s.receive(addr(1), &packet(f, i as f64 * 0.02), i as f64 * 0.02, &DR);
    }
    let mut accepted = 0;
    for (k, m) in testkit::mutations(&base, 10_000, 11).iter().enumerate() {
        if let Ok(d) = vmc::decode(m) {
            accepted += 1;
            // Whatever was accepted is finite and normalised.
            for q in d.bones.iter().flatten() {
                assert!(q.is_finite() && (q.length() - 1.0).abs() < 1e-9);
            }
            assert!(d.time.is_none_or(f64::is_finite));
        }
        // Through the server too, from a performer mid-stream.
        if let Some(out) = s.receive(addr(1), m, 2.4 + k as f64 * 1e-3, &DR) {
            assert!(vmc::decode(&out.bytes).is_ok() || !out.predicted);
        }
    }
    assert!(accepted > 100, "{accepted} of 10000 decoded");
}

#[test]
fn ahead_auto_follows_the_measured_delay_of_stamped_bundles() {
    let fs = frames(130);
    let mut s = Server::new(ServerConfig {
        ahead: Ahead::Auto { fallback: 0.1 },
        ..ServerConfig::default()
    });
    let clock0 = 1.7e9;
    let mut last = None;
    for (i, f) in fs.iter().enumerate() {
        let t = i as f64 * 0.02;
        // Stamped with the sender's wall clock; each arrives 150 ms later.
        let bytes = vmc::encode_frame(
            "root",
            &Transform::IDENTITY,
            &Bones::from_skeletal(f),
            t,
            Some(clock0 + t),
        );
        last = s
            .receive(addr(1), &bytes, clock0 + t + 0.15, &DR)
            .map(|o| (t, o));
    }
    let p = s.performer(&addr(1)).unwrap();
    assert!((p.delay_s.unwrap() - 0.15).abs() < 1e-3, "{:?}", p.delay_s);
    let (t, out) = last.unwrap();
    assert!(out.predicted);
    let d = vmc::decode(&out.bytes).unwrap();
    assert!((d.time.unwrap() - (t + 0.15)).abs() < 1e-3, "{:?}", d.time);
    // Unstamped bundles fall back to the configured ahead.
    let mut s = Server::new(ServerConfig {
        ahead: Ahead::Auto { fallback: 0.1 },
        ..ServerConfig::default()
    });
    let mut last = None;
    for (i, f) in fs.iter().enumerate() {
        let t = i as f64 * 0.02;
        last = s
            .receive(addr(1), &packet(f, t), t + 0.15, &DR)
            .map(|o| (t, o));
    }
    let (t, out) = last.unwrap();
    assert!((vmc::decode(&out.bytes).unwrap().time.unwrap() - (t + 0.1)).abs() < 1e-3);
}

/// A forecaster that counts its calls and the histories in each.
struct Counting<'a> {
    inner: &'a DeadReckoning,
    calls: std::cell::RefCell<Vec<usize>>,
}

impl live::forecast::Forecaster for Counting<'_> {
    fn history_frames(&self) -> usize {
        live::forecast::Forecaster::history_frames(self.inner)
    }
    fn future_frames(&self) -> usize {
        live::forecast::Forecaster::future_frames(self.inner)
    }
    fn forecast(&self, h: &[&[motion::fk::Pose]]) -> anyhow::Result<Vec<Vec<motion::fk::Pose>>> {
        self.calls.borrow_mut().push(h.len());
        self.inner.forecast(h)
    }
}

/// Several performers' frames taken together (`ingest`) and forecast in one
/// batched call (`flush`) are answered exactly as one at a time (`receive`):
/// the same datagrams out, in address order, and one forecast call per round.
#[test]
fn batched_forecasts_answer_as_one_at_a_time() {
    use live::forecast::Forecaster;
    let fs = frames(160);
    let performers = 5u16;
    let (mut one, mut batched) = (Server::new(cfg(0.1)), Server::new(cfg(0.1)));
    let counting = Counting {
        inner: &DR,
        calls: Default::default(),
    };
    let need = DR.history_frames();
    let (mut answered, mut rounds) = (0, 0);
    for (i, f) in fs.iter().enumerate() {
        let t = i as f64 * 0.02;
        let mut want = Vec::new();
        let mut got = Vec::new();
        for k in 0..performers {
            // Each performer on its own clock and its own part of the walk.
            let g = &fs[(i + 7 * k as usize) % fs.len()];
            let bytes = packet(if k == 0 { f } else { g }, t + k as f64);
            want.extend(one.receive(addr(10 + k), &bytes, t, &DR));
            got.extend(batched.ingest(addr(10 + k), &bytes, t, need));
        }
        if batched.due() > 0 {
            assert_eq!(batched.due(), performers as usize);
            rounds += 1;
        }
        got.extend(batched.flush(&counting));
        want.sort_by_key(|o| o.performer);
        got.sort_by_key(|o| o.performer);
        assert_eq!(got, want, "frame {i}");
        answered += got.iter().filter(|o| o.predicted).count();
    }
    assert!(
        answered > 100 && rounds > 20,
        "{answered} answered in {rounds} rounds"
    );
    let calls = counting.calls.borrow();
    assert_eq!(calls.len(), rounds, "one forecast call per round");
    assert!(calls.iter().all(|&n| n == performers as usize), "{calls:?}");
}
