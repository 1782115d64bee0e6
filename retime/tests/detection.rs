//! Automatic right-foot placements against the authors' annotations (real data).

use retime::anchors::{detect, matched, read_csv, strip_end_marker, DetectOptions};

#[test]
fn detection_matches_most_annotated_anchors() {
    let (Some(dir), Some(csv)) = (testkit::h36m_dir(), testkit::anchors_csv()) else {
        return;
    };
    let table = read_csv(&csv).unwrap();
    assert_eq!(table.entries.len(), 28);
    let (mut hit, mut total) = (0, 0);
    for e in &table.entries {
        let m = motion::format::read_motion(&e.id.path_in(&dir)).unwrap();
        let d = detect(&m, DetectOptions::default());
        // Every annotated placement counts, annotation errors included; only an end
        // marker (the sequence's last frame) is not a placement.
        let (row, _) = strip_end_marker(e, m.len());
        let truth = row.anchors;
        let k = matched(&truth, &d, 3);
        eprintln!(
            "{:<24} {:>3}/{:<3} detected {}",
            e.id.to_string(),
            k,
            truth.len(),
            d.len()
        );
        hit += k;
        total += truth.len();
    }
    let rate = hit as f64 / total as f64;
    eprintln!("total {hit}/{total} = {:.1}%", 100.0 * rate);
    // The goal is 90 %; the detector reaches 828/920 = 90.0 % (89.1 % when it took
    // foot-flat alone and did not carry the rhythm through stops). The annotated
    // placements scatter about ±2.5 frames around any one foot event, so ±3 frames
    // cannot catch them all. Most misses cannot be matched by any placement
    // detector: S6's walkers stop and stand while anchors continue every period
    // (at a period other than the walking one), and S1 walking_1's last anchors are
    // evenly spaced, 20–30 frames off the foot contacts. This bound keeps today's
    // level.
    // Integer form of rate >= 0.9 (no rounding at the bound).
    assert!(10 * hit >= 9 * total, "only {:.1}% matched", 100.0 * rate);
}
