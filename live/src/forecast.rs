//! What predicts a performer's next 400 ms from its 25 Hz history: the model, or
//! constant-velocity extrapolation (dead reckoning) to compare it with.

use model::Predictor;
use motion::fk::Pose;

/// A predictor of future 25 Hz root-relative poses.
pub trait Forecaster {
    /// 25 Hz frames of history one forecast needs.
    fn history_frames(&self) -> usize;
    /// 25 Hz frames each forecast returns.
    fn future_frames(&self) -> usize;
    /// One forecast per history (oldest frame first, at least `history_frames`
    /// long), each `future_frames` poses.
    fn forecast(&self, histories: &[&[Pose]]) -> anyhow::Result<Vec<Vec<Pose>>>;
}

/// The trained model.
pub struct ModelForecaster<'a> {
    pub predictor: &'a Predictor,
    /// Cycle period in 25 Hz frames (multi-window models; 0 for one window).
    pub period_25hz: f64,
}

impl Forecaster for ModelForecaster<'_> {
    fn history_frames(&self) -> usize {
        self.predictor.history_frames(self.period_25hz)
    }
    fn future_frames(&self) -> usize {
        self.predictor.future_frames()
    }
    fn forecast(&self, histories: &[&[Pose]]) -> anyhow::Result<Vec<Vec<Pose>>> {
        if histories.len() == 1 {
            return Ok(vec![self
                .predictor
                .predict(histories[0], self.period_25hz)?]);
        }
        self.predictor.predict_batch(histories, self.period_25hz)
    }
}

/// Every joint moves on at its last velocity (from the last two 25 Hz frames).
pub struct DeadReckoning {
    pub history: usize,
    pub future: usize,
}

impl Forecaster for DeadReckoning {
    fn history_frames(&self) -> usize {
        self.history.max(2)
    }
    fn future_frames(&self) -> usize {
        self.future
    }
    fn forecast(&self, histories: &[&[Pose]]) -> anyhow::Result<Vec<Vec<Pose>>> {
        Ok(histories
            .iter()
            .map(|h| {
                let (a, b) = (&h[h.len() - 2], &h[h.len() - 1]);
                (1..=self.future)
                    .map(|k| {
                        let mut p = *b;
                        for j in 0..p.len() {
                            p[j] = b[j] + (b[j] - a[j]) * k as f64;
                        }
                        p
                    })
                    .collect()
            })
            .collect())
    }
}
