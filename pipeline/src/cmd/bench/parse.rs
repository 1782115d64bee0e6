//! `neft bench parse`: that no input within the size limits takes more than
//! linear time. Each reader parses generated inputs of size S and 2S (many
//! lines, and one long line); the time ratio should stay near 2 (at most
//! about 2.5 on a quiet machine). A benchmark, not a test: it prints the
//! figures and the verdict, and compares only within one run.

use std::path::Path;
use std::time::Instant;

#[derive(clap::Args, Clone, Debug)]
pub struct BenchParseArgs {
    /// Size of the smaller input, in MB (the larger is twice that).
    #[arg(long, default_value_t = 4.0, value_parser = crate::limits::positive(200.0))]
    pub mb: f64,
    /// Timed repetitions per input (the fastest counts).
    #[arg(long, default_value_t = 3, value_parser = crate::limits::count(1, 100))]
    pub repeat: usize,
}

/// A BVH of a three-joint chain with `frames` frame lines.
fn bvh_frames(frames: usize) -> String {
    let mut t = String::from(
        "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n  JOINT Knee\n  {\n    OFFSET 0 -40 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n    End Site\n    {\n      OFFSET 0 -40 0\n    }\n  }\n}\nMOTION\n",
    );
    t.push_str(&format!("Frames: {frames}\nFrame Time: 0.0333333\n"));
    for f in 0..frames {
        let a = (f % 360) as f64 * 0.5;
        t.push_str(&format!("0 90 {a:.2} {a:.2} 1.5 -2.25 {a:.2} 0.5 -0.5\n"));
    }
    t
}

/// A BVH whose one frame line holds `tokens` values (refused by its count).
fn bvh_long_line(tokens: usize) -> String {
    let mut t = bvh_frames(0).replace("Frames: 0", "Frames: 1");
    t.push_str(&"1.25 ".repeat(tokens));
    t.push('\n');
    t
}

/// An expmap file of `frames` lines of 99 values.
fn expmap(frames: usize) -> String {
    let row: Vec<String> = (0..99)
        .map(|k| format!("{:.6}", (k as f64 * 0.37).sin() * 0.1))
        .collect();
    let row = row.join(",") + "\n";
    row.repeat(frames)
}

/// An anchor CSV with one sequence of `anchors` placements.
fn anchor_csv(anchors: usize) -> String {
    let mut t = String::from(
        "Dataset,Period,OurDualWindowDCT,HisRepFixedDCT,Start Frame\nwalking1_s5.txt,80,mp4,mp4,0",
    );
    for i in 1..=anchors {
        t.push_str(&format!(",{}", i * 80));
    }
    t.push('\n');
    t
}

/// A configuration with one long list (`[render] bvh`).
fn config(entries: usize) -> String {
    let list: Vec<String> = (0..entries).map(|i| format!("\"walk{i}.bvh\"")).collect();
    format!("[render]\nbvh = [{}]\n", list.join(", "))
}

/// The number of repeats of a unit that makes `gen` about `bytes` long.
fn count_for(gen: &dyn Fn(usize) -> String, bytes: f64) -> usize {
    let probe = 1000;
    let per = gen(probe).len() as f64 / probe as f64;
    ((bytes / per) as usize).max(1)
}

fn fastest(repeat: usize, f: &dyn Fn()) -> f64 {
    (0..repeat)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

pub fn run(a: &BenchParseArgs) -> anyhow::Result<()> {
    let path = Path::new("bench.input");
    // What the reader made of the input: accepted, or its error (as expected).
    type Parse = Box<dyn Fn(&str) -> bool>;
    type Generate = Box<dyn Fn(usize) -> String>;
    let cases: Vec<(&str, Generate, Parse)> = vec![
        (
            "BVH, many frame lines",
            Box::new(bvh_frames),
            Box::new(|t: &str| export::bvh::Bvh::parse(t, path).is_ok()),
        ),
        (
            "BVH, one long frame line",
            Box::new(bvh_long_line),
            Box::new(|t: &str| export::bvh::Bvh::parse(t, path).is_ok()),
        ),
        (
            "expmap, many lines",
            Box::new(expmap),
            Box::new(|t: &str| motion::format::parse_motion(t.as_bytes(), path).is_ok()),
        ),
        (
            "anchor CSV, one long row",
            Box::new(anchor_csv),
            Box::new(|t: &str| retime::anchors::parse_csv(t, path).is_ok()),
        ),
        (
            "neft.toml, one long list",
            Box::new(config),
            Box::new(|t: &str| crate::config::Config::parse(t, "bench.toml").is_ok()),
        ),
    ];
    println!(
        "parse time at S = {:.2} MB and 2S (fastest of {}); linear time gives a ratio near 2",
        a.mb, a.repeat
    );
    println!(
        "{:<28} {:>10} {:>10} {:>7}  {:<9} verdict",
        "reader", "S (ms)", "2S (ms)", "ratio", "input"
    );
    let mut worst: f64 = 0.0;
    for (name, gen, parse) in &cases {
        let n = count_for(gen.as_ref(), a.mb * 1e6);
        let (small, large) = (gen(n), gen(2 * n));
        let accepted = parse(&small);
        let t1 = fastest(a.repeat, &|| {
            parse(&small);
        });
        let t2 = fastest(a.repeat, &|| {
            parse(&large);
        });
        let ratio = t2 / t1;
        worst = worst.max(ratio);
        println!(
            "{name:<28} {:>10.2} {:>10.2} {ratio:>7.2}  {:<9} {}",
            t1 * 1e3,
            t2 * 1e3,
            if accepted { "accepted" } else { "refused" },
            if ratio <= 2.5 { "linear" } else { "ABOVE 2.5" }
        );
    }
    println!("worst ratio {worst:.2} (machine: {})", cpu_name());
    Ok(())
}

/// The CPU's model name, as `/proc/cpuinfo` gives it.
fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}
