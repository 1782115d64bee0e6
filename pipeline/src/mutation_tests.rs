//! Seeded mutation tests of two readers of outside input: the pipeline
//! configuration (TOML) and `neft predict`'s stdin frames. Thousands of mutated
//! inputs each; none may panic, and what is accepted is usable as a whole: an
//! accepted configuration gives every stage parameters its flag parser accepts, an
//! accepted frame holds only finite positions.

use crate::config::Config;
use testkit::tally_mutations;

const CASES: usize = 10_000;

#[test]
fn mutated_configurations_never_panic_and_accepted_ones_parse_as_flags() {
    let base = format!(
        "{}\n[retime]\nstrict = false\n[render]\nsize = 256\nthreads = 2\n",
        crate::config::DEFAULT_CONFIG
    );
    tally_mutations(base.as_bytes(), CASES, 21, |_, m| {
        match Config::parse(&String::from_utf8_lossy(m), "m.toml") {
            Ok(mut cfg) => {
                motion::names::safe_component(&cfg.run.name, "name").unwrap();
                // Every stage's full argument list, as `neft all` would run it.
                cfg.run.data = "synth".into();
                let plans = crate::cmd::all::plan(&cfg, std::path::Path::new("runs/x")).unwrap();
                for p in &plans {
                    // A required flag left out (a deleted `sequence` line) is
                    // reported by `neft all` before any stage runs; anything else
                    // must have been caught by the configuration reader.
                    if let Err(e) = p.stage.command().try_get_matches_from(&p.argv) {
                        if e.kind() != clap::error::ErrorKind::MissingRequiredArgument {
                            panic!(
                                "accepted configuration, but [{}] {:?}: {e}",
                                p.stage, p.argv
                            );
                        }
                    }
                }
                true
            }
            Err(e) => {
                assert!(e.to_string().contains("m.toml"), "{e}");
                false
            }
        }
    })
    .assert_more_than(50, 300);
}

#[test]
fn mutated_predict_frames_never_panic() {
    let expmap: Vec<String> = (0..99)
        .map(|c| format!("{:.7}", 0.2 * (c as f64).sin()))
        .collect();
    let positions: Vec<String> = (0..96)
        .map(|c| format!("{:.3}", 100.0 * (c as f64).cos()))
        .collect();
    let check = |_, m: &[u8]| {
        let text = String::from_utf8_lossy(m);
        match crate::cmd::predict::parse_frame(text.lines().next().unwrap_or(""), 7) {
            Ok(p) => {
                assert!(p.iter().all(|q| q.is_finite()));
                true
            }
            Err(e) => {
                assert!(e.to_string().starts_with("stdin:7:"), "{e}");
                false
            }
        }
    };
    let tally = tally_mutations(expmap.join(",").as_bytes(), CASES / 2, 1, check)
        + tally_mutations(positions.join(" ").as_bytes(), CASES / 2, 2, check);
    tally.assert_more_than(50, 500);
}
