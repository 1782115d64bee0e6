//! What a live view shows of each performer (`neft serve --view`), in hindsight:
//! the server cannot know a performer's pose now, only once its frame arrives a
//! delay later. So for the latest frame received (sender time T) the view sets
//! side by side the pose **as it arrived** (the truth for T), the pose a viewer
//! without prediction **showed** while T was happening (the frame of T − ahead),
//! and the pose the server **predicted** for T ahead of time, with the running
//! error of the last two against the first (root-relative MPJPE, mm).
//!
//! Memory is bounded per performer: a few seconds of frames and answers.

use crate::server::{Answer, Sample};
use motion::fk::Pose;
use motion::skeleton::PARENTS;
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;

/// Seconds of received frames and answers kept per performer (the longest
/// `--ahead` is 0.4 s).
const KEEP_S: f64 = 3.0;
/// Entries kept per performer at most, whatever the sender's rate.
const KEEP_MAX: usize = 2048;
/// Seconds the running error is taken over.
const ERROR_WINDOW_S: f64 = 2.0;
/// An answer counts as the prediction for T when its target lies this close (s).
const MATCH_S: f64 = 0.011;

/// One performer's recent frames and answers.
#[derive(Default)]
struct Track {
    /// (sender time, root-relative pose) of each frame received.
    received: VecDeque<(f64, Pose)>,
    /// (target time, root-relative pose, ahead) of each predicted answer.
    answered: VecDeque<(f64, Pose, f64)>,
    /// (sender time, error of the prediction, error of the delayed pose) (mm).
    errors: VecDeque<(f64, f64, f64)>,
}

impl Track {
    /// How far ahead the latest answer predicted (s).
    fn ahead(&self) -> Option<f64> {
        self.answered.back().map(|a| a.2)
    }

    /// The answer predicted for time `t`.
    fn predicted_for(&self, t: f64) -> Option<Pose> {
        nearest(&self.answered, t, MATCH_S, |e| e.0).map(|e| e.1)
    }

    /// What a viewer without prediction showed while `t` happened: the frame of
    /// `t − ahead`, or the last one before it.
    fn shown_at(&self, t: f64) -> Option<Pose> {
        let a = self.ahead()?;
        self.received
            .iter()
            .rev()
            .find(|(u, _)| *u <= t - a + 1e-9)
            .map(|e| e.1)
    }
}

fn trim<T>(q: &mut VecDeque<T>, newest: f64, time: impl Fn(&T) -> f64) {
    while q.len() > KEEP_MAX || q.front().is_some_and(|e| newest - time(e) > KEEP_S) {
        q.pop_front();
    }
}

fn mpjpe(a: &Pose, b: &Pose) -> f64 {
    a.iter().zip(b).map(|(p, q)| p.distance(*q)).sum::<f64>() / a.len() as f64
}

/// Every performer's track.
#[derive(Default)]
pub struct View {
    tracks: BTreeMap<SocketAddr, Track>,
}

/// The view of one performer, as the page draws it (positions in mm, root-relative,
/// the Human3.6M joints in order).
#[derive(Clone, Debug, Serialize)]
pub struct PerformerView {
    pub performer: String,
    /// Sender time of the latest frame received (s).
    pub t: f64,
    /// How far ahead the server predicts this performer (s), from its answers.
    pub ahead_s: Option<f64>,
    /// The pose for T as it arrived.
    pub arrived: Vec<[f64; 3]>,
    /// The pose a viewer without prediction showed while T happened (T − ahead).
    pub delayed: Option<Vec<[f64; 3]>>,
    /// The pose predicted for T ahead of time.
    pub predicted: Option<Vec<[f64; 3]>>,
    /// Running means over the last two seconds (mm), and how many frames they cover.
    pub error_predicted_mm: Option<f64>,
    pub error_delayed_mm: Option<f64>,
    pub error_frames: usize,
}

/// Everything the page needs.
#[derive(Clone, Debug, Serialize)]
pub struct Snapshot {
    /// Each joint's parent (`-1` for the root), to draw the bones.
    pub parents: Vec<i64>,
    pub performers: Vec<PerformerView>,
}

fn points(p: &Pose) -> Vec<[f64; 3]> {
    p.iter().map(|v| [v.x, v.y, v.z]).collect()
}

/// The entry of `q` whose time is nearest `t`, within `tol` seconds.
fn nearest<T>(q: &VecDeque<T>, t: f64, tol: f64, time: impl Fn(&T) -> f64) -> Option<&T> {
    q.iter()
        .filter(|e| (time(e) - t).abs() <= tol)
        .min_by(|a, b| (time(a) - t).abs().total_cmp(&(time(b) - t).abs()))
}

impl View {
    /// A frame received from `from` (after the server's checks).
    pub fn received(&mut self, from: SocketAddr, s: &Sample) {
        let tr = self.tracks.entry(from).or_default();
        // The server passes frames in order: one older than the last is the
        // performer's clock starting over (the server started it over too).
        if tr.received.back().is_some_and(|(t, _)| s.t <= *t) {
            *tr = Track::default();
        }
        tr.received.push_back((s.t, s.rel));
        trim(&mut tr.received, s.t, |e| e.0);
        // The prediction made for this moment, and the delayed pose shown then.
        if let (Some(p), Some(d)) = (tr.predicted_for(s.t), tr.shown_at(s.t)) {
            tr.errors
                .push_back((s.t, mpjpe(&p, &s.rel), mpjpe(&d, &s.rel)));
        }
        while tr
            .errors
            .front()
            .is_some_and(|e| s.t - e.0 > ERROR_WINDOW_S + 1e-9)
            || tr.errors.len() > KEEP_MAX
        {
            tr.errors.pop_front();
        }
    }

    /// A predicted answer sent for `from`.
    pub fn answered(&mut self, from: SocketAddr, a: &Answer) {
        let tr = self.tracks.entry(from).or_default();
        tr.answered.push_back((a.target_t, a.rel, a.target_t - a.t));
        trim(&mut tr.answered, a.target_t, |e| e.0);
    }

    /// A performer dropped by the server.
    pub fn forget(&mut self, from: &SocketAddr) {
        self.tracks.remove(from);
    }

    pub fn snapshot(&self) -> Snapshot {
        let performers = self
            .tracks
            .iter()
            .filter_map(|(addr, tr)| {
                let (t, arrived) = tr.received.back()?;
                let ahead = tr.ahead();
                let predicted = tr.predicted_for(*t).map(|p| points(&p));
                let delayed = tr.shown_at(*t).map(|p| points(&p));
                let n = tr.errors.len();
                let mean = |k: usize| {
                    (n > 0).then(|| {
                        tr.errors
                            .iter()
                            .map(|e| if k == 0 { e.1 } else { e.2 })
                            .sum::<f64>()
                            / n as f64
                    })
                };
                Some(PerformerView {
                    performer: addr.to_string(),
                    t: *t,
                    ahead_s: ahead,
                    arrived: points(arrived),
                    delayed,
                    predicted,
                    error_predicted_mm: mean(0),
                    error_delayed_mm: mean(1),
                    error_frames: n,
                })
            })
            .collect();
        Snapshot {
            parents: PARENTS.iter().map(|p| p.map_or(-1, |p| p as i64)).collect(),
            performers,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vmc::Transform;
    use glam::DVec3;

    /// A pose whose every joint stands at (x, 0, 0).
    fn pose(x: f64) -> Pose {
        [DVec3::new(x, 0.0, 0.0); motion::skeleton::NUM_JOINTS]
    }

    fn sample(t: f64, x: f64) -> Sample {
        Sample {
            t,
            rel: pose(x),
            hips: Transform::IDENTITY,
        }
    }

    /// Frames at 50 Hz whose pose is 1000·t; answers (sent with each frame)
    /// predicting for t + 0.2 a pose 5 mm off the truth. For the latest T the
    /// view shows the frame of T − 0.2 as the delayed pose (200 mm off) and the
    /// answer for T as the prediction (5 mm off), and the running errors say so.
    #[test]
    fn the_view_sets_the_truth_beside_what_was_shown_and_predicted() {
        let who: SocketAddr = "127.0.0.1:9".parse().unwrap();
        let mut v = View::default();
        for k in 0..300 {
            let t = k as f64 * 0.02;
            v.received(who, &sample(t, 1000.0 * t));
            v.answered(
                who,
                &Answer {
                    t,
                    target_t: t + 0.2,
                    rel: pose(1000.0 * (t + 0.2) + 5.0),
                    hips: Transform::IDENTITY,
                },
            );
        }
        let s = v.snapshot();
        assert_eq!(s.parents.len(), motion::skeleton::NUM_JOINTS);
        let p = &s.performers[0];
        let t = 299.0 * 0.02;
        assert!((p.t - t).abs() < 1e-9);
        assert!((p.arrived[0][0] - 1000.0 * t).abs() < 1e-6);
        let delayed = p.delayed.as_ref().unwrap()[0][0];
        assert!((delayed - 1000.0 * (t - 0.2)).abs() < 1e-6, "{delayed}");
        let predicted = p.predicted.as_ref().unwrap()[0][0];
        assert!((predicted - (1000.0 * t + 5.0)).abs() < 1e-6, "{predicted}");
        assert!((p.error_predicted_mm.unwrap() - 5.0).abs() < 1e-6);
        assert!((p.error_delayed_mm.unwrap() - 200.0).abs() < 1e-6);
        // Two seconds of frames at 50 Hz (both ends in).
        assert_eq!(p.error_frames, 101);
        // A clock that starts over starts the track over; a forgotten performer
        // is gone.
        v.received(who, &sample(1.0, 0.0));
        let again = &v.snapshot().performers[0];
        assert_eq!(again.t, 1.0);
        assert!(again.predicted.is_none() && again.delayed.is_none());
        assert_eq!(again.error_frames, 0);
        v.forget(&who);
        assert!(v.snapshot().performers.is_empty());
    }

    /// Memory per performer stays bounded whatever the sender's rate.
    #[test]
    fn a_flood_keeps_the_view_bounded() {
        let who: SocketAddr = "127.0.0.1:9".parse().unwrap();
        let mut v = View::default();
        for k in 0..100_000 {
            let t = k as f64 * 1e-5;
            v.received(who, &sample(t, 0.0));
            v.answered(
                who,
                &Answer {
                    t,
                    target_t: t,
                    rel: pose(1.0),
                    hips: Transform::IDENTITY,
                },
            );
        }
        let tr = &v.tracks[&who];
        assert!(tr.received.len() <= KEEP_MAX && tr.answered.len() <= KEEP_MAX);
        assert!(tr.errors.len() <= KEEP_MAX);
    }
}
