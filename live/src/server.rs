//! The per-performer state of `neft serve`, free of sockets: datagrams in,
//! datagrams out, with every refusal counted.
//!
//! Per performer (one per sender address): the bones as they stand, the incoming
//! frames resampled onto a 25 Hz grid in the sender's time (anchored at its first
//! frame), a history of exactly the frames the predictor needs, and the last
//! prediction. Until the history is full a frame is passed through unchanged;
//! after that each frame at sender time `T` is answered with the pose at
//! `T + ahead`: the root-relative pose interpolated in the prediction (whose frame
//! 0 is the last 25 Hz frame observed), turned into rotations by the exporter's
//! IK, and the root (`/VMC/Ext/Root/Pos`) moved on from its pose at `T` by its
//! velocity over the last 160 ms. Memory per performer is fixed by the history.

use crate::forecast::Forecaster;
use crate::vmc::{self, BoneState, Bones, Datagram, Reason, Transform};
use glam::{DQuat, DVec3};
use motion::fk::Pose;
use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;

/// The model's frame interval (s).
pub const STEP_S: f64 = 0.04;
/// A raw frame this close to a grid time is that grid frame (the sender's
/// `/VMC/Ext/T` is a 32-bit float: 8 µs steps at two minutes).
const ON_GRID_S: f64 = 1e-4;
/// A jump of the sender's clock (back, or forward with nothing between) beyond
/// this restarts the performer.
pub const RESTART_S: f64 = 1.0;
/// Samples the root's velocity is measured over (4 intervals: 160 ms).
const VELOCITY_FRAMES: usize = 5;

/// How far ahead to predict.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Ahead {
    Fixed(f64),
    /// The measured one-way delay (arrival against the bundle's time tag, smoothed),
    /// `fallback` until a sender has stamped a bundle.
    Auto {
        fallback: f64,
    },
}

#[derive(Clone, Copy, Debug)]
pub struct ServerConfig {
    pub ahead: Ahead,
    pub max_performers: usize,
    /// Silence after which a performer is dropped (s).
    pub silence_s: f64,
    /// Frames per second one performer may send (burst: one second's worth).
    pub max_rate_hz: f64,
    /// Predict on every n-th 25 Hz frame, interpolating in the last prediction between.
    pub predict_every: usize,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            ahead: Ahead::Fixed(0.1),
            max_performers: 16,
            silence_s: 2.0,
            max_rate_hz: 500.0,
            predict_every: 1,
        }
    }
}

/// One 25 Hz (or raw) frame: the pose with the root zeroed, and the hips in the world.
#[derive(Clone, Copy, Debug)]
pub struct Sample {
    pub t: f64,
    pub rel: Pose,
    pub hips: Transform,
}

impl Sample {
    /// A frame from the bones as they stand.
    pub fn of(t: f64, state: &BoneState) -> Sample {
        let world = state.world_frame();
        let mut rel = world;
        rel.rotations[0] = DQuat::IDENTITY;
        rel.root_translation = DVec3::ZERO;
        Sample {
            t,
            rel: rel.positions(),
            hips: Transform {
                rotation: world.rotations[0],
                translation: world.root_translation + DVec3::from(motion::skeleton::OFFSETS_MM[0]),
            },
        }
    }

    /// The world positions of this frame.
    pub fn world(&self) -> Pose {
        self.rel.map(|p| self.hips.apply(p))
    }

    fn lerp(a: &Sample, b: &Sample, t: f64) -> Sample {
        let w = ((t - a.t) / (b.t - a.t)).clamp(0.0, 1.0);
        let mut rel = a.rel;
        for (j, p) in rel.iter_mut().enumerate() {
            *p = a.rel[j].lerp(b.rel[j], w);
        }
        Sample {
            t,
            rel,
            hips: Transform {
                rotation: a.hips.rotation.slerp(b.hips.rotation, w),
                translation: a.hips.translation.lerp(b.hips.translation, w),
            },
        }
    }
}

/// A prediction: frame 0 the last observed 25 Hz frame, then the future.
#[derive(Clone, Debug)]
pub struct Prediction {
    pub base_t: f64,
    pub frames: Vec<Pose>,
}

impl Prediction {
    /// The root-relative pose at time `t`, and whether `t` lay beyond the prediction.
    pub fn at(&self, t: f64) -> (Pose, bool) {
        let f = ((t - self.base_t) / STEP_S).max(0.0);
        let last = self.frames.len() - 1;
        if f >= last as f64 {
            return (self.frames[last], f > last as f64 + 1e-6);
        }
        let i = f.floor() as usize;
        let w = f - i as f64;
        let mut p = self.frames[i];
        for (j, q) in p.iter_mut().enumerate() {
            *q = self.frames[i][j].lerp(self.frames[i + 1][j], w);
        }
        (p, false)
    }
}

/// Linear and angular velocity of the hips (mm/s, rad/s as a scaled axis).
fn root_velocity(history: &VecDeque<Sample>) -> (DVec3, DVec3) {
    let n = history.len().min(VELOCITY_FRAMES);
    if n < 2 {
        return (DVec3::ZERO, DVec3::ZERO);
    }
    let (a, b) = (&history[history.len() - n], &history[history.len() - 1]);
    let dt = b.t - a.t;
    if dt <= 0.0 {
        return (DVec3::ZERO, DVec3::ZERO);
    }
    let mut turn = b.hips.rotation * a.hips.rotation.conjugate();
    if turn.w < 0.0 {
        turn = -turn;
    }
    (
        (b.hips.translation - a.hips.translation) / dt,
        turn.to_scaled_axis() / dt,
    )
}

/// The hips `dt` seconds on from `hips`, moving at `velocity`.
pub fn moved_on(hips: &Transform, velocity: (DVec3, DVec3), dt: f64) -> Transform {
    Transform {
        rotation: (DQuat::from_scaled_axis(velocity.1 * dt) * hips.rotation).normalize(),
        translation: hips.translation + velocity.0 * dt,
    }
}

/// Counts of each [`Reason`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts([u64; Reason::ALL.len()]);

impl Counts {
    pub fn add(&mut self, r: Reason) -> u64 {
        let i = r as usize;
        self.0[i] += 1;
        self.0[i]
    }
    pub fn get(&self, r: Reason) -> u64 {
        self.0[r as usize]
    }
    pub fn iter(&self) -> impl Iterator<Item = (Reason, u64)> + '_ {
        Reason::ALL.iter().map(|&r| (r, self.get(r)))
    }
}

/// One performer's state.
pub struct Performer {
    pub addr: SocketAddr,
    bones: BoneState,
    /// Bones merged since the last frame, waiting for a `/VMC/Ext/T`.
    untimed: u32,
    last: Option<Sample>,
    grid_origin: f64,
    history: VecDeque<Sample>,
    grid_frames: u64,
    prediction: Option<Prediction>,
    /// A frame waiting for the next batched forecast ([`Server::flush`]): its
    /// sender time, sample and datagram.
    due: Option<(f64, Sample, Vec<u8>)>,
    velocity: (DVec3, DVec3),
    last_arrival: f64,
    tokens: f64,
    /// Smoothed one-way delay (s), from stamped bundles.
    pub delay_s: Option<f64>,
    pub counts: Counts,
    pub frames: u64,
    pub passed: u64,
    pub predicted: u64,
}

impl Performer {
    fn new(addr: SocketAddr, now: f64, rate: f64) -> Performer {
        Performer {
            addr,
            bones: BoneState::default(),
            untimed: 0,
            last: None,
            grid_origin: 0.0,
            history: VecDeque::new(),
            grid_frames: 0,
            prediction: None,
            due: None,
            velocity: (DVec3::ZERO, DVec3::ZERO),
            last_arrival: now,
            tokens: rate,
            delay_s: None,
            counts: Counts::default(),
            frames: 0,
            passed: 0,
            predicted: 0,
        }
    }

    /// Start over (clock jump or gap): the bones stay, the timeline goes.
    fn restart(&mut self) {
        self.last = None;
        self.history.clear();
        self.grid_frames = 0;
        self.prediction = None;
        self.due = None;
        self.velocity = (DVec3::ZERO, DVec3::ZERO);
    }

    /// The 25 Hz history (oldest first), as the predictor takes it.
    pub fn history(&self) -> Vec<Pose> {
        self.history.iter().map(|s| s.rel).collect()
    }

    /// The latest frame received (after resampling checks).
    pub fn latest(&self) -> Option<&Sample> {
        self.last.as_ref()
    }
}

/// What to send, from which performer's socket.
#[derive(Clone, Debug, PartialEq)]
pub struct Output {
    pub performer: SocketAddr,
    pub bytes: Vec<u8>,
    pub predicted: bool,
}

/// A frame answered with a prediction: what the bench compares with the truth.
#[derive(Clone, Debug)]
pub struct Answer {
    /// The sender's time of the frame answered, and the time the pose is for.
    pub t: f64,
    pub target_t: f64,
    pub rel: Pose,
    pub hips: Transform,
}

/// Everything `neft serve` keeps.
pub struct Server {
    pub cfg: ServerConfig,
    performers: HashMap<SocketAddr, Performer>,
    /// Counts over all performers, and of datagrams from no admitted performer.
    pub counts: Counts,
    pub performers_seen: u64,
    /// The last answer given (for the bench).
    pub last_answer: Option<Answer>,
    /// What a watcher is shown (see [`Server::watch`]).
    watching: bool,
    seen: Vec<(SocketAddr, Seen)>,
}

/// A frame received or an answer given, for a watcher (the live view).
#[derive(Clone, Debug)]
pub enum Seen {
    Frame(Sample),
    Answer(Answer),
}

/// Events kept for a watcher that does not take them, at most.
const SEEN_MAX: usize = 4096;

fn log_reason(counts: &mut Counts, r: Reason, from: SocketAddr, what: &str) {
    let n = counts.add(r);
    // The first of each reason, then at 10, 100, 1000…: a flood is logged, not echoed.
    if n == 10u64.pow(n.ilog10()) {
        tracing::warn!("{from}: {} ({n} so far): {what}", r.name());
    }
}

impl Server {
    pub fn new(cfg: ServerConfig) -> Server {
        Server {
            cfg,
            performers: HashMap::new(),
            counts: Counts::default(),
            performers_seen: 0,
            last_answer: None,
            watching: false,
            seen: Vec::new(),
        }
    }

    /// Keep each frame received and each answer given for [`Server::take_seen`].
    pub fn watch(&mut self) {
        self.watching = true;
    }

    /// The frames and answers since the last call (oldest first; at most the
    /// latest 4096).
    pub fn take_seen(&mut self) -> Vec<(SocketAddr, Seen)> {
        std::mem::take(&mut self.seen)
    }

    fn show(&mut self, from: SocketAddr, what: Seen) {
        if self.watching {
            if self.seen.len() >= SEEN_MAX {
                self.seen.drain(..SEEN_MAX / 2);
            }
            self.seen.push((from, what));
        }
    }

    pub fn performers(&self) -> impl Iterator<Item = &Performer> {
        self.performers.values()
    }

    pub fn performer(&self, addr: &SocketAddr) -> Option<&Performer> {
        self.performers.get(addr)
    }

    fn refuse(&mut self, r: Reason, from: SocketAddr, what: &str) {
        if let Some(p) = self.performers.get_mut(&from) {
            p.counts.add(r);
        }
        log_reason(&mut self.counts, r, from, what);
    }

    /// Drop the performers silent for the drop time; returns their addresses.
    pub fn expire(&mut self, now: f64) -> Vec<SocketAddr> {
        let silence = self.cfg.silence_s;
        let gone: Vec<SocketAddr> = self
            .performers
            .values()
            .filter(|p| now - p.last_arrival >= silence)
            .map(|p| p.addr)
            .collect();
        for a in &gone {
            let p = self.performers.remove(a).expect("listed above");
            self.counts.add(Reason::Dropped);
            tracing::warn!(
                "{a}: performer dropped after {silence:.1} s of silence ({} frames, {} passed through, {} predicted)",
                p.frames,
                p.passed,
                p.predicted
            );
        }
        gone
    }

    /// One datagram from `from`, arriving at `now` (Unix seconds, or the bench's
    /// virtual clock), forecast at once where a new 25 Hz frame needs it.
    /// Returns what to send.
    pub fn receive(
        &mut self,
        from: SocketAddr,
        bytes: &[u8],
        now: f64,
        forecaster: &dyn Forecaster,
    ) -> Option<Output> {
        let out = self.ingest(from, bytes, now, forecaster.history_frames());
        if out.is_some() {
            return out;
        }
        self.flush(forecaster)
            .into_iter()
            .find(|o| o.performer == from)
    }

    /// Performers whose frame waits for a forecast.
    pub fn due(&self) -> usize {
        self.performers.values().filter(|p| p.due.is_some()).count()
    }

    /// One datagram from `from`, arriving at `now`, with `need` 25 Hz frames of
    /// history per forecast. Returns what to send now: a pass-through, or the
    /// answer from the performer's current prediction. A frame that needs a new
    /// forecast waits for [`Server::flush`] (a later frame of the same performer
    /// before the flush takes its place), so that the forecasts of every
    /// performer due are one batched forward pass.
    pub fn ingest(
        &mut self,
        from: SocketAddr,
        bytes: &[u8],
        now: f64,
        need: usize,
    ) -> Option<Output> {
        let d = match vmc::decode(bytes) {
            Ok(d) => d,
            Err((r, what)) => {
                self.refuse(r, from, &what);
                return None;
            }
        };
        if !self.performers.contains_key(&from) {
            if !d.has_bones() && d.time.is_none() {
                return None;
            }
            if self.performers.len() >= self.cfg.max_performers {
                let what = format!(
                    "{} performers already (--max-performers); frames ignored",
                    self.performers.len()
                );
                self.refuse(Reason::PerformerLimit, from, &what);
                return None;
            }
            self.performers
                .insert(from, Performer::new(from, now, self.cfg.max_rate_hz));
            self.performers_seen += 1;
            tracing::info!("{from}: new performer");
        }
        let rate = self.cfg.max_rate_hz;
        let p = self.performers.get_mut(&from).expect("inserted above");
        p.tokens = (p.tokens + (now - p.last_arrival).max(0.0) * rate).min(rate);
        p.last_arrival = now;
        if p.tokens < 1.0 {
            self.refuse(
                Reason::RateLimited,
                from,
                &format!("over {rate} frames/s (--max-rate)"),
            );
            return None;
        }
        p.tokens -= 1.0;
        for (r, what) in &d.refused {
            self.refuse(*r, from, what);
        }
        self.frame(from, &d, bytes, now, need)
    }

    fn frame(
        &mut self,
        from: SocketAddr,
        d: &Datagram,
        bytes: &[u8],
        now: f64,
        need: usize,
    ) -> Option<Output> {
        let p = self.performers.get_mut(&from).expect("admitted");
        p.bones.merge(d);
        let Some(t) = d.time else {
            if d.has_bones() {
                p.untimed += 1;
                if p.untimed > 4 {
                    p.untimed = 0;
                    self.refuse(
                        Reason::NoTime,
                        from,
                        "bones in several datagrams without /VMC/Ext/T",
                    );
                }
            }
            return None;
        };
        p.untimed = 0;
        if let Some(stamp) = d.stamp {
            let sample = (now - stamp).clamp(0.0, 1.0);
            p.delay_s = Some(match p.delay_s {
                Some(e) => e + 0.1 * (sample - e),
                None => sample,
            });
        }
        if let Some(last_t) = p.last.as_ref().map(|l| l.t) {
            let back = last_t - t;
            if back > RESTART_S {
                let what = format!(
                    "the sender's time went back from {last_t:.3} s to {t:.3} s; starting over"
                );
                p.restart();
                self.refuse(Reason::ClockBack, from, &what);
            } else if back >= 0.0 {
                let what = format!("frame at {t:.3} s after one at {last_t:.3} s: ignored");
                self.refuse(Reason::OutOfOrder, from, &what);
                return None;
            } else if -back > RESTART_S {
                let what = format!("nothing between {last_t:.3} s and {t:.3} s; starting over");
                p.restart();
                self.refuse(Reason::Gap, from, &what);
            }
        }
        let p = self.performers.get_mut(&from).expect("admitted");
        p.frames += 1;
        let cur = Sample::of(t, &p.bones);
        let mut new_grid = false;
        if p.last.is_none() {
            p.grid_origin = t;
        }
        loop {
            // Grid times from the origin, so that steps do not accumulate rounding.
            let g = p.grid_origin + p.grid_frames as f64 * STEP_S;
            if g > t + ON_GRID_S {
                break;
            }
            let s = match &p.last {
                _ if (t - g).abs() <= ON_GRID_S => Sample { t: g, ..cur },
                Some(last) => Sample::lerp(last, &cur, g),
                None => Sample { t: g, ..cur },
            };
            p.history.push_back(s);
            while p.history.len() > need {
                p.history.pop_front();
            }
            p.grid_frames += 1;
            new_grid = true;
        }
        p.last = Some(cur);
        self.show(from, Seen::Frame(cur));
        let p = self.performers.get_mut(&from).expect("admitted");
        if p.history.len() < need {
            p.passed += 1;
            return Some(Output {
                performer: from,
                bytes: bytes.to_vec(),
                predicted: false,
            });
        }
        let mut forecast = false;
        if new_grid {
            p.velocity = root_velocity(&p.history);
            let every = self.cfg.predict_every.max(1) as u64;
            forecast = p.prediction.is_none() || p.grid_frames.is_multiple_of(every);
        }
        // A frame that needs a forecast waits for the flush; so does one that
        // comes while a forecast is already due, which the forecast answers
        // instead of the earlier frame.
        if forecast || p.due.is_some() {
            if let Some((was, ..)) = p.due.replace((t, cur, bytes.to_vec())) {
                let what = format!(
                    "frame at {was:.3} s replaced by the one at {t:.3} s before its forecast ran (the server is behind)"
                );
                self.refuse(Reason::Superseded, from, &what);
            }
            return None;
        }
        self.answer(from, t, cur, bytes)
    }

    /// Forecast every performer whose frame waits ([`Server::ingest`]), all in
    /// one call of `forecaster` (one batched forward pass), and answer their
    /// frames; in address order.
    pub fn flush(&mut self, forecaster: &dyn Forecaster) -> Vec<Output> {
        let mut due: Vec<SocketAddr> = self
            .performers
            .values()
            .filter(|p| p.due.is_some())
            .map(|p| p.addr)
            .collect();
        if due.is_empty() {
            return Vec::new();
        }
        due.sort();
        let histories: Vec<Vec<Pose>> = due.iter().map(|a| self.performers[a].history()).collect();
        let refs: Vec<&[Pose]> = histories.iter().map(|h| h.as_slice()).collect();
        let forecasts = forecaster.forecast(&refs);
        let mut outs = Vec::with_capacity(due.len());
        match forecasts {
            Ok(f) if f.len() == due.len() => {
                for ((addr, history), mut future) in due.iter().zip(&histories).zip(f) {
                    let p = self.performers.get_mut(addr).expect("listed above");
                    let (t, cur, bytes) = p.due.take().expect("due");
                    let mut frames = vec![*history.last().expect("history is full")];
                    frames.append(&mut future);
                    p.prediction = Some(Prediction {
                        base_t: p.history.back().expect("full").t,
                        frames,
                    });
                    outs.extend(self.answer(*addr, t, cur, &bytes));
                }
            }
            result => {
                let what = match result {
                    Err(e) => format!("{e:#}"),
                    Ok(f) => format!("{} forecasts for {} performers", f.len(), due.len()),
                };
                for addr in &due {
                    let p = self.performers.get_mut(addr).expect("listed above");
                    let (_, _, bytes) = p.due.take().expect("due");
                    p.prediction = None;
                    p.passed += 1;
                    self.refuse(Reason::PredictionFailed, *addr, &what);
                    outs.push(Output {
                        performer: *addr,
                        bytes,
                        predicted: false,
                    });
                }
            }
        }
        outs
    }

    /// The answer to the frame at sender time `t` from the current prediction.
    fn answer(&mut self, from: SocketAddr, t: f64, cur: Sample, bytes: &[u8]) -> Option<Output> {
        let p = self.performers.get_mut(&from).expect("admitted");
        let ahead = match self.cfg.ahead {
            Ahead::Fixed(a) => a,
            Ahead::Auto { fallback } => p.delay_s.unwrap_or(fallback),
        };
        let target = t + ahead;
        let (rel, beyond, base_t) = match &p.prediction {
            Some(pred) => {
                let (rel, beyond) = pred.at(target);
                (rel, beyond, pred.base_t)
            }
            None => return None,
        };
        let hips = moved_on(&cur.hips, p.velocity, ahead);
        let root_name = p.bones.root_name.clone();
        let out = match export::ik::solve_frame(&rel, "prediction", 0) {
            Ok(frame) => {
                p.predicted += 1;
                let bytes = vmc::encode_frame(
                    &root_name,
                    &hips,
                    &Bones::from_skeletal(&frame),
                    target,
                    None,
                );
                let answer = Answer {
                    t,
                    target_t: target,
                    rel,
                    hips,
                };
                self.show(from, Seen::Answer(answer.clone()));
                self.last_answer = Some(answer);
                Some(Output {
                    performer: from,
                    bytes,
                    predicted: true,
                })
            }
            Err(e) => {
                p.passed += 1;
                self.refuse(Reason::PredictionFailed, from, &e.to_string());
                Some(Output {
                    performer: from,
                    bytes: bytes.to_vec(),
                    predicted: false,
                })
            }
        };
        if beyond {
            let what =
                format!("pose for {target:.3} s lies beyond the prediction from {base_t:.3} s");
            self.refuse(Reason::BeyondHorizon, from, &what);
        }
        out
    }
}
