//! Seeded mutation test of the checkpoint `config.json` reader: thousands of
//! mutated files (bytes flipped, inserted, deleted, truncation, huge and
//! non-finite numbers) never panic, and a configuration that is accepted is within
//! its bounds, so sizing a model or a history from it cannot overflow.

use model::checkpoint::parse_config;
use model::config::{MAX_STAGES, MAX_WIDTH, MAX_WINDOWS};
use model::ModelConfig;
use std::path::Path;

#[test]
fn mutated_checkpoint_configs_never_panic() {
    let cfg = ModelConfig {
        windows: 3,
        ..Default::default()
    };
    let base = serde_json::to_string_pretty(&cfg).unwrap();
    let path = Path::new("ckpt/config.json");
    testkit::tally_mutations(base.as_bytes(), 10_000, 3, |_, m| {
        match parse_config(&String::from_utf8_lossy(m), path) {
            Ok(c) => {
                assert!((1..=MAX_WINDOWS).contains(&c.windows));
                assert!((1..=MAX_WIDTH).contains(&c.hidden));
                assert!((1..=MAX_WIDTH).contains(&c.conv_channels));
                assert!((1..=MAX_STAGES).contains(&c.stages));
                assert!(c.tau.is_finite() && c.tau > 0.0);
                for p in [0.0, 1.0, 40.0, 1e30, f64::NAN, f64::INFINITY, -5.0] {
                    let h = c.history_frames(p);
                    assert!(h >= c.history && h < 100_000, "{p}: {h}");
                }
                let _ = (c.positions(), c.nodes(), c.name());
                true
            }
            Err(e) => {
                assert!(e.to_string().contains("config.json"), "{e}");
                false
            }
        }
    })
    .assert_more_than(20, 500);
}
