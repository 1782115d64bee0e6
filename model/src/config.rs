//! The one configuration of a predictor, serialised as `config.json` beside its weights.

use serde::{Deserialize, Serialize};

/// How several windows are fused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fusion {
    /// Windows concatenated on the node axis (GCN over 66·N nodes), older windows gated.
    Stack,
    /// The query attends within each window; per-window results mixed by learnable α.
    Attend,
}

impl std::str::FromStr for Fusion {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "stack" => Ok(Fusion::Stack),
            "attend" => Ok(Fusion::Attend),
            _ => anyhow::bail!("unknown fusion `{s}` (expected stack or attend)"),
        }
    }
}

impl std::fmt::Display for Fusion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Fusion::Stack => "stack",
            Fusion::Attend => "attend",
        })
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Number of windows N (1 = History Repeats Itself).
    pub windows: usize,
    pub fusion: Fusion,
    /// Extra shift of each older window (25 Hz frames): window i starts i·(p + offset) earlier.
    pub offset: i64,
    /// Gate scale τ (mm) of `stack`: older windows weighted by exp(−‖Δ‖/τ).
    pub tau: f64,
    /// `stack` control: older windows replaced by zeros.
    pub zero_older: bool,
    /// Observed frames per window (50).
    pub history: usize,
    /// Predicted frames (10).
    pub future: usize,
    /// Sub-sequence length M (10).
    pub kernel: usize,
    /// DCT coefficients kept (20).
    pub dct_n: usize,
    /// Channels of the key/query convolutions (256).
    pub conv_channels: usize,
    /// GCN hidden features (256).
    pub hidden: usize,
    /// Residual GCN blocks (12).
    pub stages: usize,
    pub dropout: f64,
    /// Joints predicted (22) × 3.
    pub features: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            windows: 1,
            fusion: Fusion::Stack,
            offset: 0,
            tau: 1.0,
            zero_older: false,
            history: 50,
            future: 10,
            kernel: 10,
            dct_n: 20,
            conv_channels: 256,
            hidden: 256,
            stages: 12,
            dropout: 0.3,
            features: 66,
        }
    }
}

/// First conv kernel 6, second 5: over the 40 key frames they leave 31 positions,
/// one per sliding sub-sequence; over the M = 10 query frames they leave one.
pub const CONV_K1: usize = 6;
pub const CONV_K2: usize = 5;

impl ModelConfig {
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.windows >= 1, "config: windows must be >= 1");
        anyhow::ensure!(
            self.features.is_multiple_of(3) && self.features > 0,
            "config: features must be 3 × joints"
        );
        anyhow::ensure!(
            self.kernel == CONV_K1 + CONV_K2 - 1,
            "config: kernel (M) must be {} for the two convolutions (k{CONV_K1}, k{CONV_K2})",
            CONV_K1 + CONV_K2 - 1
        );
        anyhow::ensure!(
            self.history > self.kernel + self.future,
            "config: history {} too short for M={} and future={}",
            self.history,
            self.kernel,
            self.future
        );
        anyhow::ensure!(
            self.dct_n <= self.kernel + self.future,
            "config: dct_n {} exceeds M + future = {}",
            self.dct_n,
            self.kernel + self.future
        );
        anyhow::ensure!(self.tau > 0.0, "config: tau must be > 0");
        anyhow::ensure!(
            (0.0..1.0).contains(&self.dropout),
            "config: dropout must be in [0, 1)"
        );
        Ok(())
    }
    /// Frames of one sliding sub-sequence (M + future).
    pub fn subseq(&self) -> usize {
        self.kernel + self.future
    }
    /// Number of sliding sub-sequences (values/keys): history − M − future + 1 (31).
    pub fn positions(&self) -> usize {
        self.history - self.kernel - self.future + 1
    }
    /// GCN nodes: 66, or 66·N for `stack`.
    pub fn nodes(&self) -> usize {
        if self.windows > 1 && self.fusion == Fusion::Stack {
            self.features * self.windows
        } else {
            self.features
        }
    }
    /// Window shift in 25 Hz frames for a period: round(p) + offset, at least 1.
    /// The period is rounded half away from zero to whole 25 Hz frames.
    pub fn shift(&self, period_25hz: f64) -> usize {
        (period_25hz.round() as i64 + self.offset).max(1) as usize
    }
    /// 25 Hz frames of history needed, including older windows.
    pub fn history_frames(&self, period_25hz: f64) -> usize {
        self.history + (self.windows - 1) * self.shift(period_25hz)
    }
    /// Stack weights of older windows: 0.95, 0.8, 0.65, … (never below 0.05).
    pub fn stack_weight(i: usize) -> f64 {
        if i == 0 {
            1.0
        } else {
            (0.95 - 0.15 * (i as f64 - 1.0)).max(0.05)
        }
    }
    /// A short name: `1w`, `3w-stack`, `3w-attend`, `3w-stack-zeroed`.
    pub fn name(&self) -> String {
        if self.windows == 1 {
            "1w".into()
        } else if self.zero_older && self.fusion == Fusion::Stack {
            format!("{}w-stack-zeroed", self.windows)
        } else {
            format!("{}w-{}", self.windows, self.fusion)
        }
    }
}
