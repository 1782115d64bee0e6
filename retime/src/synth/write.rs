//! Writing the dataset: the sequence files, the anchor CSV in the authors' format
//! and the stage manifest.

use super::options::{SynthOptions, SynthSequence, ANCHORS_FILE};
use super::sequence::generate;
use motion::error::DataError;
use rayon::prelude::*;
use std::path::Path;

/// The anchors in the authors' CSV format: a header, then per sequence its name, the
/// target period, two placeholder columns and the anchors, the first being 0 (the
/// sequence start).
pub fn anchors_csv(seqs: &[SynthSequence]) -> String {
    use std::fmt::Write as _;
    let mut s = String::from("Dataset,Period,OurDualWindowDCT,HisRepFixedDCT,Start Frame\n");
    for q in seqs {
        write!(s, "{},{},mp4,mp4,0", q.id.csv_name(), q.period).unwrap();
        for a in &q.anchors {
            write!(s, ",{a}").unwrap();
        }
        s.push('\n');
    }
    s
}

/// Write the dataset: `DIR/S<subject>/<action>_<subaction>.txt` and `DIR/anchors.csv`.
/// The folder appears whole (built beside it and renamed over it) or not at all.
pub fn write_dataset(dir: &Path, opts: &SynthOptions) -> Result<Vec<SynthSequence>, DataError> {
    opts.validate()
        .map_err(|e| DataError::invalid(dir, format!("synthetic-data options: {e}")))?;
    let seqs = generate(opts);
    let staging = motion::atomic::StagingDir::for_stage(dir, "synth", &[])
        .map_err(|e| DataError::write(dir, e))?;
    let hashes: Vec<String> = seqs
        .par_iter()
        .map(|q| {
            let text = motion::format::format_motion(&q.motion);
            motion::atomic::write_file(&q.id.path_in(staging.path()), text.as_bytes())
                .map_err(|e| DataError::write(q.id.path_in(dir), e))?;
            Ok(motion::manifest::sha256_hex(text.as_bytes()))
        })
        .collect::<Result<_, DataError>>()?;
    let csv = anchors_csv(&seqs);
    motion::atomic::write_file(&staging.path().join(ANCHORS_FILE), csv.as_bytes())
        .map_err(|e| DataError::write(dir.join(ANCHORS_FILE), e))?;
    // The stage manifest: parameters and what was written (no timings, so that the
    // same seed gives a byte-identical folder).
    let manifest = serde_json::json!({
        "stage": "synth",
        "version": env!("CARGO_PKG_VERSION"),
        "seed": opts.seed,
        "subjects": opts.subjects,
        "actions": opts.actions,
        "subactions": opts.subactions,
        "frames": [opts.min_frames, opts.max_frames],
        "tempo_variation": opts.tempo_variation,
        "anchors_csv_sha256": motion::manifest::sha256_hex(csv.as_bytes()),
        "sequences": seqs.iter().zip(&hashes).map(|(q, h)| serde_json::json!({
            "id": q.id.to_string(),
            "frames": q.motion.len(),
            "period": q.period,
            "anchors": q.anchors.len(),
            "sha256": h,
        })).collect::<Vec<_>>(),
    });
    let mpath = staging.path().join(motion::manifest::MANIFEST_FILE);
    motion::atomic::write_file(
        &mpath,
        serde_json::to_string_pretty(&manifest).unwrap().as_bytes(),
    )
    .map_err(|e| DataError::write(dir.join(motion::manifest::MANIFEST_FILE), e))?;
    staging.commit().map_err(|e| DataError::write(dir, e))?;
    Ok(seqs)
}
