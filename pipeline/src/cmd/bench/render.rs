//! `neft bench render`: frames per second of the built-in renderer and Blender.

use anyhow::Result;
use export::blender;
use export::body::BodySpec;
use export::render::render_pose;
use export::scene::Scene;
use motion::dataset::SequenceId;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Clone, Debug)]
pub struct BenchRenderArgs {
    /// Data folder (default: a generated synthetic sequence).
    #[arg(long)]
    pub data: Option<PathBuf>,
    #[arg(long, default_value = "S5/walking_1")]
    pub sequence: String,
    /// Image side in pixels, 16 to 4096.
    #[arg(long, default_value_t = 512, value_parser = clap::value_parser!(u32).range(16..=4096))]
    pub size: u32,
    /// Frames rendered per engine (1 to 100000).
    #[arg(long, default_value_t = 48, value_parser = crate::limits::count(1, 100_000))]
    pub frames: usize,
    /// Skip Blender even if it is installed.
    #[arg(long)]
    pub no_blender: bool,
}

pub fn run(a: &BenchRenderArgs) -> Result<()> {
    let id: SequenceId = a
        .sequence
        .parse()
        .map_err(|e| anyhow::anyhow!("--sequence {:?}: {e}", a.sequence))?;
    let motion = match &a.data {
        Some(d) => motion::format::read_motion(&id.path_in(d))?,
        None => {
            let opts = retime::synth::SynthOptions {
                min_frames: 800,
                max_frames: 800,
                ..Default::default()
            };
            retime::synth::generate_sequence(&id, &opts).motion
        }
    };
    let sk = export::skeletal::from_motion(&motion, 2, false);
    let poses = sk.positions();
    anyhow::ensure!(
        poses.len() >= a.frames,
        "the sequence has only {} frames at 25 Hz",
        poses.len()
    );
    let scene = Scene::frame(&BodySpec::h36m_default(), &[&poses], a.size)?;
    let frames: Vec<usize> = (0..a.frames).collect();
    let threads = rayon::current_num_threads();

    let t = Instant::now();
    let covered: usize = frames
        .par_iter()
        .map(|&f| render_pose(&scene, &poses[f]).coverage())
        .sum();
    let secs = t.elapsed().as_secs_f64();
    let t1 = Instant::now();
    for &f in frames.iter().take(8) {
        std::hint::black_box(render_pose(&scene, &poses[f]));
    }
    let single = 8.min(frames.len()) as f64 / t1.elapsed().as_secs_f64();
    println!(
        "builtin  {}x{}: {:.1} frames/s on {threads} threads ({:.1} frames/s on one thread), {:.0} body pixels/frame",
        a.size,
        a.size,
        frames.len() as f64 / secs,
        single,
        covered as f64 / frames.len() as f64
    );
    if a.no_blender {
        return Ok(());
    }
    match blender::find_python() {
        Err(e) => println!("blender: not measured ({e:#})"),
        Ok(_) => {
            let scratch = motion::atomic::ScratchDir::new("bench-render")?;
            let dir = scratch.path();
            let result = (|| -> Result<(f64, f64)> {
                let bvh = dir.join("bench.bvh");
                export::bvh::write_bvh(&bvh, &sk)?;
                let mut first: Option<Instant> = None;
                let t = Instant::now();
                let job = blender::Job {
                    scene: &scene,
                    bvh: &bvh,
                    frames: &frames,
                    out_dir: &dir.join("frames"),
                    zero_root: false,
                    check: BTreeMap::new(),
                    check_tolerance: 1.0,
                    threads: 0,
                    rig: None,
                };
                blender::render(&job, |e| {
                    if let blender::Event::Frame { done: 1, .. } = e {
                        first = Some(Instant::now());
                    }
                })?;
                let total = t.elapsed().as_secs_f64();
                let steady = first.map(|f| f.elapsed().as_secs_f64()).unwrap_or(total);
                Ok((
                    frames.len() as f64 / total,
                    (frames.len() - 1).max(1) as f64 / steady,
                ))
            })();
            drop(scratch);
            let (overall, steady) = result?;
            println!(
                "blender  {}x{}: {overall:.2} frames/s including start-up, {steady:.2} frames/s after the first frame (Cycles, CPU)",
                a.size, a.size
            );
        }
    }
    Ok(())
}
