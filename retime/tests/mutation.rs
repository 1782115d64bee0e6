//! Seeded mutation tests of the readers that take outside input: the expmap text
//! format and the anchor CSV. Thousands of mutated inputs each (bytes flipped,
//! inserted, deleted, truncation, huge and non-finite numbers): none may panic, an
//! accepted input holds only values in range, and retiming what was accepted never
//! panics nor yields a non-finite frame.

use motion::dataset::SequenceId;
use motion::format::{format_motion, parse_motion, Motion, MAX_ABS_VALUE};
use motion::skeleton::COLUMNS;
use retime::anchors::{parse_csv, MAX_FRAME, MAX_PERIOD};
use retime::warp::{retime_sequence, AnchorSource, RetimeOptions};
use std::path::Path;
use testkit::tally_mutations;

const CASES: usize = 10_000;

/// A short walking-like motion: every joint swinging, the root moving forward.
fn motion(frames: usize) -> Motion {
    Motion {
        frames: (0..frames)
            .map(|t| {
                let mut f = [0.0; COLUMNS];
                for (c, v) in f.iter_mut().enumerate() {
                    *v = 0.3 * ((t as f64) * 0.17 + c as f64).sin();
                }
                f[0] = 2.0;
                f
            })
            .collect(),
    }
}

#[test]
fn mutated_expmap_files_never_panic() {
    let base = format_motion(&motion(4));
    let path = Path::new("m.txt");
    tally_mutations(base.as_bytes(), CASES, 12, |_, m| {
        let parsed = parse_motion(m, path);
        if let Ok(mo) = &parsed {
            for f in &mo.frames {
                assert!(f.iter().all(|v| v.is_finite() && v.abs() <= MAX_ABS_VALUE));
            }
            // What was accepted goes through forward kinematics and detection.
            let p = motion::fk::positions(
                mo,
                motion::fk::FkOptions {
                    every: 1,
                    keep_root: true,
                },
            );
            assert!(p.iter().all(|q| q.iter().all(|x| x.is_finite())));
            let _ = retime::anchors::detect(mo, Default::default());
        }
        parsed.is_ok()
    })
    .assert_more_than(50, 500);
}

#[test]
fn mutated_anchor_csvs_never_panic_and_retime_in_bounds() {
    let base = "Dataset,Period,OurDualWindowDCT,HisRepFixedDCT,Start Frame\n\
                walking1_s5.txt,40,mp4,mp4,0,10,50,90,130,\n\
                walking2_s5.txt,41.5,mp4,mp4,0,5,47,88,,\n";
    let path = Path::new("a.csv");
    let mo = motion(200);
    let bytes = format_motion(&mo).into_bytes();
    let opts = RetimeOptions {
        anchors: AnchorSource::Csv(path.to_path_buf()),
        ..Default::default()
    };
    tally_mutations(base.as_bytes(), CASES, 7, |_, m| {
        let Ok(table) = parse_csv(&String::from_utf8_lossy(m), path) else {
            return false;
        };
        for e in &table.entries {
            assert!(e.period.is_finite() && e.period > 0.0 && e.period <= MAX_PERIOD);
            assert!(e.start <= MAX_FRAME && e.anchors.iter().all(|&a| a <= MAX_FRAME));
            let id = SequenceId::new(5, "walking", 1);
            if let Ok((_, out)) =
                retime_sequence(&id, Path::new("m.txt"), &bytes, &mo, Some((e, path)), &opts)
            {
                assert!(!out.is_empty() && out.len() <= 10 * mo.len() + 10_000);
                assert!(out.frames.iter().all(|f| f.iter().all(|v| v.is_finite())));
            }
        }
        true
    })
    .assert_more_than(50, 200);
}

/// The retime manifest, which `neft train`, `eval` and `export` read for the
/// periods: a real one (synthetic data retimed by the stage) mutated 10,000
/// times. None may panic; an error names the file; an accepted manifest has
/// every period usable (finite, within the stage's bounds) and each sequence once.
#[test]
fn mutated_retime_manifests_never_panic() {
    use retime::manifest::{RetimeManifest, MAX_PERIOD, MIN_PERIOD};
    let dir = tempfile::tempdir().unwrap();
    let (syn, ret) = (dir.path().join("syn"), dir.path().join("ret"));
    retime::synth::write_dataset(
        &syn,
        &retime::synth::SynthOptions {
            subjects: vec![5],
            ..Default::default()
        },
    )
    .unwrap();
    let opts = RetimeOptions {
        anchors: AnchorSource::Csv(syn.join("anchors.csv")),
        ..Default::default()
    };
    retime::warp::retime_dataset(&syn, &ret, &opts, &|_| {}).unwrap();
    let base = std::fs::read(ret.join("manifest.json")).unwrap();
    RetimeManifest::parse(std::str::from_utf8(&base).unwrap(), Path::new("m.json")).unwrap();
    let path = Path::new("m.json");
    tally_mutations(&base, CASES, 33, |_, m| {
        match RetimeManifest::parse(&String::from_utf8_lossy(m), path) {
            Ok(man) => {
                let mut ids = std::collections::HashSet::new();
                for s in &man.sequences {
                    assert!(s.period.is_finite() && (MIN_PERIOD..=MAX_PERIOD).contains(&s.period));
                    assert!(s.period_25hz().is_finite() && s.period_25hz() > 0.0);
                    assert!(ids.insert(s.id.clone()), "{} twice", s.id);
                    assert!(man.sequence(&s.id).is_some());
                }
                true
            }
            Err(e) => {
                assert!(e.to_string().contains("m.json"), "{e}");
                false
            }
        }
    })
    .assert_more_than(100, 1000);
}
