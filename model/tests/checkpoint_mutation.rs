//! Seeded mutation test of the checkpoint weights reader (`model.safetensors`):
//! a real file of a small network with its JSON header mutated 10,000 times
//! (bytes flipped, inserted, deleted, truncation, huge and non-finite numbers;
//! the header's length recomputed, or left as it was, or replaced). None may
//! panic or read past its bounds; an error names the file; an accepted file
//! loads a network of the config's parameter count that predicts finite frames.

mod common;

use common::*;
use model::checkpoint::{load_model, save_model, WEIGHTS_FILE};
use model::{Fusion, Mode, Net};

#[test]
fn mutated_weight_headers_never_panic() {
    let cfg = tiny(1, Fusion::Stack);
    let net = Net::new(&cfg, 4).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    save_model(&ck, &net).unwrap();
    let file = std::fs::read(ck.join(WEIGHTS_FILE)).unwrap();
    let len = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    let (header, data) = (&file[8..8 + len], &file[8 + len..]);
    let seqs = synth_subject(5, 300);
    let sample = model::data::Sample { seq: 0, start: 120 };
    let (windows, _) = model::data::gather(&seqs, &[sample], &cfg, false).unwrap();
    testkit::tally_mutations(header, 10_000, 9, |k, h| {
        let stated = match k % 10 {
            // The length as it was (now wrong wherever the header changed size).
            0 => len as u64,
            // Absurd lengths.
            1 => u64::MAX - k as u64,
            2 => (h.len() as u64) << 20,
            _ => h.len() as u64,
        };
        let mut bytes = stated.to_le_bytes().to_vec();
        bytes.extend(h);
        bytes.extend(data);
        std::fs::write(ck.join(WEIGHTS_FILE), &bytes).unwrap();
        match load_model(&ck) {
            Ok(loaded) => {
                assert_eq!(loaded.parameter_count(), net.parameter_count());
                let out = loaded.forward(&windows, Mode::Eval).unwrap().frames;
                let v = out.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(v.iter().all(|x| x.is_finite()));
                true
            }
            Err(e) => {
                assert!(format!("{e:#}").contains(WEIGHTS_FILE), "{e:#}");
                false
            }
        }
    })
    .assert_more_than(50, 5000);
}
