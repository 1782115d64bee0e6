//! `neft bench data`: reading and retiming speed.

use anyhow::Result;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Clone, Debug)]
pub struct BenchDataArgs {
    /// Data folder in the Human3.6M layout.
    #[arg(long)]
    pub data: PathBuf,
    /// Anchor CSV (default: detect anchors).
    #[arg(long)]
    pub anchors: Option<PathBuf>,
    /// Repetitions (the median is reported; 1 to 1000).
    #[arg(long, default_value_t = 5, value_parser = crate::limits::count(1, 1000))]
    pub repeat: usize,
}

pub fn run(a: &BenchDataArgs) -> Result<()> {
    let files = motion::dataset::discover(&a.data)?;
    let bytes: u64 = files
        .iter()
        .map(|(_, p)| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0))
        .sum();
    let scratch = motion::atomic::ScratchDir::new("bench-retime")?;
    let out = scratch.path().join("retimed");
    let opts = retime::warp::RetimeOptions {
        anchors: match &a.anchors {
            Some(p) => retime::warp::AnchorSource::Csv(p.clone()),
            None => retime::warp::AnchorSource::Detect,
        },
        ..Default::default()
    };
    let mut read_s = Vec::new();
    let mut all_s = Vec::new();
    for _ in 0..a.repeat.max(1) {
        use rayon::prelude::*;
        let t = Instant::now();
        let frames: usize = files
            .par_iter()
            .map(|(_, p)| motion::format::read_motion(p).map(|m| m.len()))
            .collect::<Result<Vec<_>, _>>()?
            .iter()
            .sum();
        read_s.push(t.elapsed().as_secs_f64());
        let _ = frames;
        let t = Instant::now();
        retime::warp::retime_dataset(&a.data, &out, &opts, &|_| {})?;
        all_s.push(t.elapsed().as_secs_f64());
    }
    drop(scratch);
    // Where the time goes, one thread, summed over files.
    let (mut t_parse, mut t_detect, mut t_warp, mut t_format) = (0.0, 0.0, 0.0, 0.0);
    for (_, p) in &files {
        let bytes = std::fs::read(p)?;
        let t = Instant::now();
        let m = motion::format::parse_motion(&bytes, p)?;
        t_parse += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let d = retime::anchors::detect(&m, Default::default());
        t_detect += t.elapsed().as_secs_f64();
        if d.len() < 2 {
            continue;
        }
        let t = Instant::now();
        let w = retime::warp::warp(&m, &d, 70.0);
        t_warp += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let text = motion::format::format_motion(&w);
        t_format += t.elapsed().as_secs_f64();
        std::hint::black_box(text);
    }
    println!(
        "one thread, all files: parse {t_parse:.3} s, detect {t_detect:.3} s, warp {t_warp:.3} s, format {t_format:.3} s"
    );
    let med = |v: &mut Vec<f64>| {
        v.sort_by(|x, y| x.partial_cmp(y).unwrap());
        v[v.len() / 2]
    };
    let (r, w) = (med(&mut read_s), med(&mut all_s));
    println!(
        "data: {} files, {:.1} MB, {} threads",
        files.len(),
        bytes as f64 / 1e6,
        rayon::current_num_threads()
    );
    println!(
        "read only:            {:.3} s  ({:.0} MB/s)",
        r,
        bytes as f64 / 1e6 / r
    );
    println!(
        "read + detect + retime + write: {:.3} s wall  ({:.0} MB/s), median of {}",
        w,
        bytes as f64 / 1e6 / w,
        a.repeat.max(1)
    );
    Ok(())
}
