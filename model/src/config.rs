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

/// A checkpoint's `config.json`: a field it does not know is an error (a typo
/// would otherwise silently train or load another model).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    /// Values and output through the DCT (the paper). `false` replaces it by the
    /// identity: frames in, frames out, the same network otherwise (`dct_n` =
    /// M + future). Written only when `false`, so earlier checkpoints read as DCT.
    #[serde(default = "dct_default", skip_serializing_if = "is_dct_default")]
    pub dct: bool,
}

fn dct_default() -> bool {
    true
}

fn is_dct_default(dct: &bool) -> bool {
    *dct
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
            dct: true,
        }
    }
}

/// Multiply-adds of one sample's matrix products ([`ModelConfig::product_count`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ProductCount {
    /// The forward pass (what a prediction costs).
    pub forward: u64,
    /// The backward pass of a training step.
    pub backward: u64,
}

impl ProductCount {
    /// FLOP of one training sample (forward and backward; a multiply-add is 2).
    pub fn training_flop(&self) -> f64 {
        2.0 * (self.forward + self.backward) as f64
    }
    /// FLOP of one prediction.
    pub fn prediction_flop(&self) -> f64 {
        2.0 * self.forward as f64
    }
}

/// First conv kernel 6, second 5: over the 40 key frames they leave 31 positions,
/// one per sliding sub-sequence; over the M = 10 query frames they leave one.
pub const CONV_K1: usize = 6;
pub const CONV_K2: usize = 5;

/// Longest cycle period accepted (25 Hz frames; 40 s, walking takes about 1.5 s).
pub const MAX_PERIOD_25HZ: f64 = 1000.0;
/// Largest model sizes accepted (hidden features, convolution channels, GCN
/// blocks, windows): far above the paper's, low enough that no product overflows.
pub const MAX_WIDTH: usize = 4096;
pub const MAX_STAGES: usize = 256;
pub const MAX_WINDOWS: usize = 16;

/// Check a cycle period (25 Hz frames) before it sizes a history.
pub fn check_period(period_25hz: f64) -> anyhow::Result<()> {
    anyhow::ensure!(
        period_25hz.is_finite() && period_25hz > 0.0 && period_25hz <= MAX_PERIOD_25HZ,
        "cycle period {period_25hz}: must be a finite number of 25 Hz frames above 0 and at most {MAX_PERIOD_25HZ}"
    );
    Ok(())
}

impl ModelConfig {
    pub fn validate(&self) -> anyhow::Result<()> {
        let within = |name: &str, v: usize, lo: usize, hi: usize| {
            anyhow::ensure!(
                (lo..=hi).contains(&v),
                "config: {name} {v} is out of range: from {lo} to {hi}"
            );
            Ok(())
        };
        within("windows", self.windows, 1, MAX_WINDOWS)?;
        within("hidden", self.hidden, 1, MAX_WIDTH)?;
        within("conv_channels", self.conv_channels, 1, MAX_WIDTH)?;
        within("stages", self.stages, 1, MAX_STAGES)?;
        within("history", self.history, 1, 1000)?;
        within("future", self.future, 1, 100)?;
        within("dct_n", self.dct_n, 1, 1000)?;
        within("features", self.features, 3, 3 * 32)?;
        anyhow::ensure!(
            self.offset.abs() <= 1000,
            "config: offset {} is out of range: from -1000 to 1000",
            self.offset
        );
        anyhow::ensure!(
            self.dct || self.dct_n == self.kernel + self.future,
            "config: without the DCT the network sees frames: dct_n {} must be M + future = {}",
            self.dct_n,
            self.kernel + self.future
        );
        anyhow::ensure!(
            self.tau.is_finite(),
            "config: tau must be a finite number, found {}",
            self.tau
        );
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
    /// Multiply-adds of the network's matrix products for one sample: the
    /// graph network's X·W and A·(XW) per layer, and the key and query
    /// convolutions as matrix products (the attention's scores, sums and DCTs,
    /// a fraction of a percent, are left out). See [`ProductCount`].
    pub fn product_count(&self) -> ProductCount {
        let (n, h, fx) = (self.nodes(), self.hidden, 2 * self.dct_n);
        let layer = |fin: usize, fout: usize| (n * fin * fout + n * n * fout) as u64;
        let gcn = layer(fx, h) + 2 * self.stages as u64 * layer(h, h) + layer(h, fx);
        // Keys: one output row per position; queries: the rows the last M
        // frames give (one for M = k1 + k2 − 1). The first convolution
        // computes k2 − 1 more rows than the second.
        let (c, ch) = (self.features, self.conv_channels);
        let conv = |rows: usize| {
            let first = ((rows + CONV_K2 - 1) * CONV_K1 * c * ch) as u64;
            let second = (rows * CONV_K2 * ch * ch) as u64;
            (first, second)
        };
        let stack = self.fusion == Fusion::Stack || self.windows == 1;
        let queries = if stack { self.windows } else { 1 };
        let (k1, k2) = conv(self.positions());
        let (q1, q2) = conv(self.kernel + 2 - CONV_K1 - CONV_K2);
        let (first, second) = (
            self.windows as u64 * k1 + queries as u64 * q1,
            self.windows as u64 * k2 + queries as u64 * q2,
        );
        ProductCount {
            forward: gcn + first + second,
            // Every product's weight gradient and input gradient, except the
            // input gradient of the first convolution, whose input is data.
            backward: 2 * gcn + first + 2 * second,
        }
    }
    /// Window shift in 25 Hz frames for a period: round(p) + offset, at least 1.
    /// The period is rounded half away from zero to whole 25 Hz frames.
    pub fn shift(&self, period_25hz: f64) -> usize {
        // Bounded so that no period sizes an absurd history (callers check with
        // [`check_period`] and report; this only keeps the arithmetic in range).
        let p = if period_25hz.is_finite() {
            period_25hz.clamp(0.0, MAX_PERIOD_25HZ)
        } else {
            0.0
        };
        (p.round() as i64 + self.offset).max(1) as usize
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
        let base = if self.windows == 1 {
            "1w".into()
        } else if self.zero_older && self.fusion == Fusion::Stack {
            format!("{}w-stack-zeroed", self.windows)
        } else {
            format!("{}w-{}", self.windows, self.fusion)
        };
        if self.dct {
            base
        } else {
            base + "-nodct"
        }
    }
}

/// Precision of the matrix products.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 operands (checkpoints written before the choice existed read as f32).
    #[default]
    F32,
    /// bf16 operands, f32 accumulation.
    Bf16,
}

impl std::str::FromStr for Precision {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            _ => anyhow::bail!("unknown precision `{s}` (expected f32 or bf16)"),
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Counted by hand from the layer shapes (66 or 198 nodes, 40 → 256 → … →
    /// 40 features, 24 hidden layers; keys 31 rows, the first convolution 4 more;
    /// queries 1 row).
    #[test]
    fn product_count_of_the_paper_networks() {
        // GCN, 66 nodes: 66·40·256 + 66²·256 + 24·(66·256² + 66²·256) + 66·256·40 + 66²·40.
        let gcn66 = 1_790_976 + 24 * 5_440_512 + 850_080;
        // Key convolution: 35·396·256 and 31·1280·256; query: 5·396·256 and 1·1280·256.
        let (k1, k2, q1, q2) = (3_548_160u64, 10_158_080u64, 506_880u64, 327_680u64);
        let one = ModelConfig::default().product_count();
        assert_eq!(one.forward, gcn66 + k1 + k2 + q1 + q2);
        assert_eq!(one.forward, 147_754_144);
        assert_eq!(one.backward, 2 * gcn66 + k1 + q1 + 2 * (k2 + q2));
        assert!((one.training_flop() / 1e9 - 0.878).abs() < 1e-3);

        let attend = ModelConfig {
            windows: 3,
            fusion: Fusion::Attend,
            ..ModelConfig::default()
        };
        // Three windows' keys, window 0's query, the same 66-node GCN.
        assert_eq!(
            attend.product_count().forward,
            gcn66 + 3 * (k1 + k2) + q1 + q2
        );

        let stack = ModelConfig {
            windows: 3,
            fusion: Fusion::Stack,
            ..ModelConfig::default()
        };
        // 198 nodes: 198·40·256 + 198²·256 + 24·(198·256² + 198²·256) + 198·256·40 + 198²·40.
        let gcn198 = 12_063_744 + 24 * 23_012_352 + 3_595_680;
        let c = stack.product_count();
        assert_eq!(c.forward, gcn198 + 3 * (k1 + k2 + q1 + q2));
        assert_eq!(c.backward, 2 * gcn198 + 3 * (k1 + q1 + 2 * (k2 + q2)));
        assert_eq!(c.prediction_flop(), 2.0 * 611_578_272.0);
    }
}
