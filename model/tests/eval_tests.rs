mod common;

use common::*;
use model::eval::{self, Protocol};
use model::net::Net;
use model::Fusion;

#[test]
fn evaluation_is_deterministic_and_complete() {
    let seqs = synth_subject(5, 420);
    let cfg = tiny(3, Fusion::Attend);
    let net = Net::new(&cfg, 2).unwrap();
    let a = eval::evaluate(&net, &seqs, Protocol::Srnn256).unwrap();
    let b = eval::evaluate(&net, &seqs, Protocol::Srnn256).unwrap();
    assert_eq!(a.report, b.report);
    assert_eq!(a.points.len(), 512);
    assert_eq!(a.report.samples_per_action["walking"], 256);
    assert_eq!(
        a.report.frames_ms,
        (1..=10).map(|k| 40.0 * k as f64).collect::<Vec<_>>()
    );
    assert!(a.report.average.iter().all(|x| x.is_finite() && *x > 0.0));
    // Early draws need history before frame 0 for the older windows (clamped).
    assert!(a
        .points
        .iter()
        .any(|p| p.sample.start < cfg.history_frames(40.0) - cfg.history));
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval");
    eval::write_evaluation(&out, &a, &Recorder).unwrap();
    let r = eval::read_report(&out).unwrap();
    // JSON keeps ~16 significant digits.
    for (x, y) in r.average.iter().zip(&a.report.average) {
        assert!((x - y).abs() < 1e-9 * y.abs());
    }
    assert_eq!(r.actions.len(), 2);
    let csv = std::fs::read_to_string(out.join("predictions.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 512 * 10 * 32);
    assert!(
        out.join("mpjpe.csv").is_file()
            && out.join("mpjpe.md").is_file()
            && out.join("mpjpe.png").is_file()
    );
    // The figure is drawn into the staging folder and appears with the rest,
    // from the report's own series.
    assert_eq!(
        std::fs::read_to_string(out.join("mpjpe.png")).unwrap(),
        format!("{} {:?}", a.report.model, a.report.average)
    );
    let table = eval::compare_table(&[("x".into(), r.clone()), ("y".into(), r)]);
    assert_eq!(table.lines().count(), 4);
    let dense = eval::evaluate(&net, &seqs, Protocol::Dense { step: 10 }).unwrap();
    assert_eq!(dense.points.len(), 4 * ((420 - 60) / 10 + 1));
}

#[test]
fn ground_truth_future_scores_zero() {
    // fill_poses of the true future gives MPJPE 0: checks the frame alignment.
    let seqs = synth_subject(5, 300);
    let s = &seqs[0];
    let start = 30;
    let mut frames = Vec::new();
    for t in (start + 40)..(start + 60) {
        frames.extend_from_slice(&s.frames[t * 66..(t + 1) * 66]);
    }
    let poses = eval::fill_poses(&frames, 10, 10, &s.poses[start + 49]);
    for (k, p) in poses.iter().enumerate() {
        assert!(eval::pose_error(p, &s.poses[start + 50 + k]) < 1e-3);
    }
}

#[test]
fn bad_inputs_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    // missing checkpoint
    let e = model::Predictor::load(&dir.path().join("nope"))
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("does not exist"), "{e:#}");
    // corrupt weights
    let net = Net::new(&tiny(1, Fusion::Stack), 1).unwrap();
    let ck = dir.path().join("ck");
    model::checkpoint::save_model(&ck, &net).unwrap();
    std::fs::write(ck.join("model.safetensors"), b"not a tensor file").unwrap();
    let e = model::Predictor::load(&ck).err().unwrap();
    assert!(
        format!("{e:#}").contains("not a valid safetensors"),
        "{e:#}"
    );
    // config mismatch: weights of a 1-window model under a 3-window stack config
    model::checkpoint::save_model(&ck, &net).unwrap();
    let mut cfg = tiny(3, Fusion::Stack);
    cfg.hidden = 16;
    std::fs::write(ck.join("config.json"), serde_json::to_string(&cfg).unwrap()).unwrap();
    let e = model::Predictor::load(&ck).err().unwrap();
    assert!(format!("{e:#}").contains("weights do not match"), "{e:#}");
    // corrupt config
    std::fs::write(ck.join("config.json"), "{\"windows\": 2,").unwrap();
    let e = model::Predictor::load(&ck).err().unwrap();
    assert!(format!("{e:#}").contains("config.json"), "{e:#}");
    // data folder without the test subject
    let data = dir.path().join("data");
    std::fs::create_dir_all(data.join("S1")).unwrap();
    std::fs::write(
        data.join("S1").join("walking_1.txt"),
        "0,".repeat(98) + "0\n",
    )
    .unwrap();
    let e = model::data::load(&data, &[5], &model::data::PeriodSource::None)
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("S5"), "{e:#}");
    // sequences too short for the history
    let seqs = synth_subject(5, 40);
    let e = eval::evaluate(&net, &seqs, Protocol::Srnn256)
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("too short"), "{e:#}");
    let seqs = synth_subject(5, 150);
    let e = eval::evaluate(&net, &seqs, Protocol::Srnn256)
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("too short"), "{e:#}");
    // multi-window model without a period
    let mut seqs = synth_subject(5, 400);
    seqs.iter_mut().for_each(|s| s.period_25hz = None);
    let net3 = Net::new(&tiny(2, Fusion::Attend), 1).unwrap();
    let e = eval::evaluate(&net3, &seqs, Protocol::Srnn256)
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("period"), "{e:#}");
}

/// On the real data: 25 Hz frames, 66 values, the anchor CSV's periods, 256 test points per action.
#[test]
fn real_data_samples() {
    let Some(dir) = testkit::h36m_dir() else {
        return;
    };
    let Some(csv) = testkit::anchors_csv() else {
        return;
    };
    let periods = model::data::PeriodSource::for_folder(&dir, Some(&csv)).unwrap();
    let seqs = model::data::load(&dir, &[5], &periods).unwrap();
    assert_eq!(seqs.len(), 4);
    for s in &seqs {
        let raw = motion::format::read_motion(&s.path).unwrap();
        assert_eq!(s.len(), raw.len().div_ceil(2));
        assert_eq!(s.frames.len(), s.len() * 66);
        assert!(
            s.poses.iter().all(|p| p[0].length() < 1e-9),
            "root not zeroed"
        );
        let p = s.period_25hz.unwrap();
        assert!((25.0..60.0).contains(&p), "{}: period {p}", s.id);
    }
    let cfg = tiny(3, Fusion::Stack);
    let pts = eval::test_points(&seqs, Protocol::Srnn256, 10, 50).unwrap();
    assert_eq!(pts.len(), 512);
    let _ = cfg;
}

#[test]
fn forward_is_bitwise_repeatable() {
    let seqs = synth_subject(5, 420);
    for cfg in [tiny(1, Fusion::Stack), tiny(3, Fusion::Attend)] {
        let net = Net::new(&cfg, 2).unwrap();
        let samples: Vec<_> = (0..64)
            .map(|i| model::data::Sample {
                seq: i % 4,
                start: 100 + i,
            })
            .collect();
        let (w, _) = model::data::gather(&seqs, &samples, &cfg, false).unwrap();
        let first = net
            .forward_with(&w, model::Mode::Eval, true)
            .unwrap()
            .frames
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for _ in 0..10 {
            let again = net
                .forward_with(&w, model::Mode::Eval, true)
                .unwrap()
                .frames
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(first, again, "{}", cfg.name());
        }
    }
}
