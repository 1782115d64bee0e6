//! One submit over many servers: the checks of each server, shortest-queue
//! dispatch, live events, failover, the journal that makes a submit resumable,
//! and the benchmark.

use super::jobs::{check_models, model_names, read_sheets, SheetJob};
use super::{BenchArgs, ProgressMode, SubmitArgs};
use crate::manifest::{self, DiffuseManifest, InputFile, PromptImage, PromptRecord};
use anyhow::{bail, Context, Result};
use export::comfy::client::{
    check_png, is_deadline, is_transport, models_of, Client, ImageRef, Outcome,
};
use export::comfy::ws::{self, Event, Listener};
use export::comfy::{check_against_server, printable, set_input};
use indicatif::{ProgressBar, ProgressStyle};
use motion::manifest::{sha256_file, sha256_hex, MANIFEST_FILE};
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The journal of a submit in progress: one JSON line per finished prompt,
/// appended as each finishes; folded into `manifest.json` at the end.
pub const JOURNAL_FILE: &str = "progress.jsonl";

/// What a submit measured (for `neft comfy bench`).
#[derive(Clone, Debug, Default)]
pub struct Stats {
    /// Prompts that ran in this submit (not those kept from an earlier one).
    pub ran: usize,
    pub wall: Duration,
    /// Time in the client's own work: requests, downloads, checks, scheduling;
    /// everything but waiting for the servers.
    pub busy: Duration,
    /// Time choosing servers.
    pub picking: Duration,
    /// Images made per server.
    pub made: Vec<(String, usize)>,
}

/// One prompt: a sheet and a seed.
struct Task {
    job: usize,
    /// The workflow with the seed set (the image input as the sheet JSON names it).
    workflow: Value,
    record: PromptRecord,
    /// Servers it was queued on (at most once each).
    tried: Vec<usize>,
    /// Where it is in flight: (server, prompt id).
    at: Option<(usize, String)>,
    done: bool,
}

struct Server {
    client: Client,
    listener: Option<Listener>,
    alive: bool,
    last_error: Option<String>,
    /// Sheets uploaded there: job → the name the server stored it under.
    uploaded: HashMap<usize, String>,
    in_flight: usize,
    /// The queue length the server reported last, and when.
    reported: Option<(u64, Instant)>,
    next_poll: Instant,
    made: usize,
    /// Things it sent that did not fit, said once.
    noted: bool,
}

/// A record an earlier submit left (manifest.json or the journal).
#[derive(serde::Deserialize)]
struct Previous {
    sheet: String,
    seed: u64,
    status: String,
    prompt_id: Option<String>,
    #[serde(default)]
    images: Vec<PromptImage>,
    #[serde(default)]
    workflow_sha256: Option<String>,
    #[serde(default)]
    comfy_server: Option<String>,
}

/// The output folder: a new one, or one an earlier submit wrote (its marker,
/// manifest or journal says so).
fn check_out(out: &Path) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    anyhow::ensure!(
        out.is_dir(),
        "--out {}: exists and is not a folder",
        out.display()
    );
    let empty = std::fs::read_dir(out)
        .with_context(|| format!("reading {}", out.display()))?
        .next()
        .is_none();
    if empty || motion::atomic::stage_of_output(out).as_deref() == Some("diffuse") {
        return Ok(());
    }
    bail!(
        "--out {}: a folder that `neft comfy submit` did not write (no diffuse manifest.json); choose another",
        out.display()
    )
}

/// A server-given file location for `/view`: a plain file name and a subfolder of plain names.
fn check_server_name(img: &ImageRef) -> Result<()> {
    let bad = |s: &str| {
        s.is_empty()
            || s == "."
            || s == ".."
            || s.contains(['/', '\\'])
            || s.chars().any(char::is_control)
    };
    anyhow::ensure!(
        !bad(&img.filename) && (img.subfolder.is_empty() || !img.subfolder.split('/').any(bad)),
        "the server named an output image {:?} in subfolder {:?}: not a plain file name",
        img.filename,
        img.subfolder
    );
    Ok(())
}

/// The records an earlier submit into `out` left, by (sheet, seed); later
/// records (the journal) over earlier ones (the manifest). A line that does not
/// read is skipped: its prompt runs again.
fn previous_records(out: &Path) -> BTreeMap<(String, u64), Previous> {
    let mut by = BTreeMap::new();
    let mut add = |v: Value| {
        if let Ok(p) = serde_json::from_value::<Previous>(v) {
            by.insert((p.sheet.clone(), p.seed), p);
        }
    };
    if let Ok(bytes) = motion::format::read_input(&out.join(MANIFEST_FILE)) {
        if let Ok(m) = serde_json::from_slice::<Value>(&bytes) {
            if m["stage"] == "diffuse" {
                for p in m["prompts"].as_array().cloned().unwrap_or_default() {
                    add(p);
                }
            }
        }
    }
    if let Ok(bytes) = motion::format::read_input(&out.join(JOURNAL_FILE)) {
        for line in bytes.split(|b| *b == b'\n') {
            if let Ok(v) = serde_json::from_slice::<Value>(line) {
                if v.get("sheet").is_some() {
                    add(v);
                }
            }
        }
    }
    by
}

/// Whether an earlier record's images are all in `out`, whole (their SHA-256
/// matches and they decode).
fn images_whole(out: &Path, p: &Previous) -> bool {
    !p.images.is_empty()
        && p.images.iter().all(|img| {
            let plain = !img.file.is_empty()
                && !img.file.contains(['/', '\\'])
                && img.file != ".."
                && img.file.ends_with(".png");
            plain
                && motion::format::read_input(&out.join(&img.file)).is_ok_and(|b| {
                    sha256_hex(&b) == img.sha256 && check_png(&b, &img.server).is_ok()
                })
        })
}

/// The journal, opened for appending (created with its header line if new).
struct Journal {
    file: std::fs::File,
    path: PathBuf,
}

impl Journal {
    fn open(out: &Path) -> Result<Journal> {
        let path = out.join(JOURNAL_FILE);
        let new = !path.exists();
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        if new {
            writeln!(file, "{}", json!({"stage": "diffuse", "journal": 1}))
                .with_context(|| format!("writing {}", path.display()))?;
        } else if !std::fs::read(&path).is_ok_and(|b| b.ends_with(b"\n")) {
            // A line cut off by a kill: end it, so the next record reads alone.
            writeln!(file).with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(Journal { file, path })
    }

    /// One finished prompt, on disk before the next starts being counted.
    fn record(&mut self, r: &PromptRecord) -> Result<()> {
        let mut line = serde_json::to_vec(r)?;
        line.push(b'\n');
        self.file
            .write_all(&line)
            .and_then(|_| self.file.sync_data())
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// Where the lines for the user go.
struct Report {
    mode: ProgressMode,
    bar: ProgressBar,
    /// No line per prompt (the benchmark).
    quiet: bool,
}

impl Report {
    fn new(mode: ProgressMode, total: u64) -> Report {
        let bar = if mode == ProgressMode::Bar {
            let b = ProgressBar::new(total);
            b.set_style(
                ProgressStyle::with_template(
                    "diffuse [{bar:30}] {pos}/{len} prompt(s), {elapsed}, ETA {eta} {msg}",
                )
                .unwrap()
                .progress_chars("=> "),
            );
            b
        } else {
            ProgressBar::hidden()
        };
        Report {
            mode,
            bar,
            quiet: false,
        }
    }

    /// A line for the user (stdout) unless JSON is asked for.
    fn line(&self, text: &str) {
        if self.mode != ProgressMode::Json && !self.quiet {
            self.bar.suspend(|| println!("{text}"));
        }
    }

    /// A note (stderr), in every mode.
    fn note(&self, text: &str) {
        self.bar.suspend(|| eprintln!("{text}"));
    }

    /// A JSON event (stdout) when JSON is asked for.
    fn event(&self, v: Value) {
        if self.mode == ProgressMode::Json {
            println!("{v}");
        }
    }
}

fn check_args(a: &SubmitArgs) -> Result<()> {
    anyhow::ensure!(
        a.deadline_s.is_finite() && a.deadline_s > 0.0 && a.deadline_s <= 604800.0,
        "--deadline-s {}: expected 0 < seconds ≤ 604800",
        a.deadline_s
    );
    anyhow::ensure!(
        (10..=60_000).contains(&a.poll_ms),
        "--poll-ms {}: expected 10 to 60000",
        a.poll_ms
    );
    anyhow::ensure!(
        (1..=64).contains(&a.per_server),
        "--per-server {}: expected 1 to 64",
        a.per_server
    );
    Ok(())
}

/// Whether `server` (its `/object_info`) can run every job; the reason if not.
fn server_fits(jobs: &[SheetJob], client: &Client) -> Result<(), String> {
    let info = client.object_info().map_err(|e| format!("{e:#}"))?;
    for job in jobs {
        check_against_server(&job.workflow, &info).map_err(|e| {
            format!(
                "{}: {} ({})",
                client.url,
                printable(&format!("{e:#}")),
                job.workflow_path.display()
            )
        })?;
    }
    let models = models_of(&info).map_err(|e| format!("{}/object_info: {e:#}", client.url))?;
    check_models(jobs, &models, &client.url).map_err(|e| format!("{e:#}"))
}

/// Submit every sheet of `a.dir` over the servers given; one record per prompt.
pub fn submit(a: &SubmitArgs) -> Result<(Vec<PromptRecord>, Stats)> {
    submit_with(a, false)
}

/// [`submit`], without the line per prompt when `quiet`.
fn submit_with(a: &SubmitArgs, quiet: bool) -> Result<(Vec<PromptRecord>, Stats)> {
    check_args(a)?;
    let started = Instant::now();
    let mut clients = a.conn.clients()?;
    for c in &mut clients {
        c.set_deadline(Duration::from_secs_f64(a.deadline_s));
    }
    let urls: Vec<String> = clients.iter().map(|c| c.url.clone()).collect();
    let out = a.out.clone().unwrap_or_else(|| a.dir.join("generated"));
    if !a.no_wait {
        check_out(&out)?;
    }
    let (manifest_path, jobs) = read_sheets(&a.dir)?;
    let client_id = a
        .client_id
        .clone()
        .unwrap_or_else(|| format!("neft-{}", std::process::id()));
    let report_mode = a.progress;

    // Each server against its own node types and models; one that cannot run
    // the workflows is left out, saying why.
    let mut servers = Vec::new();
    let mut reasons = Vec::new();
    for client in clients {
        match server_fits(&jobs, &client) {
            Ok(()) => servers.push(Server {
                client,
                listener: None,
                alive: true,
                last_error: None,
                uploaded: HashMap::new(),
                in_flight: 0,
                reported: None,
                next_poll: Instant::now(),
                made: 0,
                noted: false,
            }),
            Err(why) => reasons.push((client.url.clone(), why)),
        }
    }
    if servers.is_empty() {
        if reasons.len() == 1 {
            bail!("{}", reasons[0].1);
        }
        bail!(
            "no server can run these prompts; nothing was queued: {}",
            reasons
                .iter()
                .map(|(u, r)| format!("{u}: {r}"))
                .collect::<Vec<_>>()
                .join("; ")
        );
    }
    for (url, why) in &reasons {
        eprintln!("server {url} left out: {why}");
        if report_mode == ProgressMode::Json {
            println!(
                "{}",
                json!({"event": "server_left_out", "server": url, "reason": why})
            );
        }
    }

    // Every prompt, and what an earlier submit into `out` already made.
    let previous = if a.no_wait {
        BTreeMap::new()
    } else {
        previous_records(&out)
    };
    let mut tasks = Vec::new();
    for (j, job) in jobs.iter().enumerate() {
        let (ck, cn) = model_names(&job.workflow);
        for &seed in &job.seeds {
            let mut wf = job.workflow.clone();
            for (node, input) in &job.seed_inputs {
                set_input(&mut wf, node, input, json!(seed))?;
            }
            let wf_sha = sha256_hex(&serde_json::to_vec(&wf)?);
            let mut record = PromptRecord {
                sequence: job.sequence.clone(),
                index: job.index,
                stem: job.stem().to_string(),
                seed,
                prompt_id: None,
                status: "queued",
                message: None,
                images: Vec::new(),
                checkpoints: ck.iter().cloned().collect(),
                controlnets: cn.iter().cloned().collect(),
                comfy_server: None,
                workflow_sha256: wf_sha.clone(),
            };
            let mut done = false;
            if let Some(p) = previous.get(&(record.stem.clone(), seed)) {
                if p.status == "success"
                    && p.workflow_sha256.as_deref() == Some(wf_sha.as_str())
                    && images_whole(&out, p)
                {
                    record.status = "success";
                    record.prompt_id = p.prompt_id.clone();
                    record.images = p.images.clone();
                    record.comfy_server = p.comfy_server.clone();
                    done = true;
                }
            }
            tasks.push(Task {
                job: j,
                workflow: wf,
                record,
                tried: Vec::new(),
                at: None,
                done,
            });
        }
    }
    let kept = tasks.iter().filter(|t| t.done).count();
    if kept > 0 {
        eprintln!(
            "{kept} of {} prompt(s) already downloaded and whole in {}: kept",
            tasks.len(),
            out.display()
        );
    }

    let mut run = Run {
        a,
        jobs: &jobs,
        tasks,
        servers,
        out: out.clone(),
        client_id,
        journal: None,
        report: Report::new(report_mode, 0),
        by_id: HashMap::new(),
        picking: Duration::ZERO,
        busy: Duration::ZERO,
    };
    for (s, srv) in run.servers.iter().enumerate() {
        run.report
            .event(json!({"event": "server", "server": srv.client.url, "index": s}));
    }
    if a.no_wait {
        run.queue_all()?;
        return Ok((
            run.tasks.into_iter().map(|t| t.record).collect(),
            Stats::default(),
        ));
    }
    // Held to the end: one submit writes this folder at a time.
    let _claim = motion::atomic::claim_in_place(&out, "diffuse", &[])
        .with_context(|| format!("--out {}", out.display()))?;
    run.journal = Some(Journal::open(&out)?);
    let pending = run.tasks.iter().filter(|t| !t.done).count();
    run.report = Report::new(report_mode, pending as u64);
    run.report.quiet = quiet;
    let ran = pending;
    let wait_started = Instant::now();
    run.follow()?;
    let wall = wait_started.elapsed();
    run.report.bar.finish_and_clear();

    let manifest = DiffuseManifest {
        stage: "diffuse".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        server: urls[0].clone(),
        servers: urls.clone(),
        inputs: vec![InputFile {
            path: manifest_path.clone(),
            sha256: sha256_file(&manifest_path)
                .with_context(|| format!("reading {}", manifest_path.display()))?,
            kind: None,
        }],
        prompts: run.tasks.iter().map(|t| t.record.clone()).collect(),
    };
    manifest::write(&out.join(MANIFEST_FILE), &manifest)
        .with_context(|| format!("writing {}", out.join(MANIFEST_FILE).display()))?;
    // Everything the journal held is in the manifest now.
    drop(run.journal.take());
    let _ = std::fs::remove_file(out.join(JOURNAL_FILE));
    let stats = Stats {
        ran,
        wall,
        busy: run.busy,
        picking: run.picking,
        made: run
            .servers
            .iter()
            .map(|s| (s.client.url.clone(), s.made))
            .collect(),
    };
    let done = run
        .tasks
        .iter()
        .filter(|t| t.record.status == "success")
        .count();
    run.report.event(json!({"event": "summary", "prompts": run.tasks.len(), "success": done,
        "failed": run.tasks.len() - done, "kept": kept, "seconds": started.elapsed().as_secs_f64()}));
    Ok((run.tasks.into_iter().map(|t| t.record).collect(), stats))
}

struct Run<'a> {
    a: &'a SubmitArgs,
    jobs: &'a [SheetJob],
    tasks: Vec<Task>,
    servers: Vec<Server>,
    out: PathBuf,
    client_id: String,
    journal: Option<Journal>,
    report: Report,
    /// (server, prompt id) → task.
    by_id: HashMap<(usize, String), usize>,
    picking: Duration,
    busy: Duration,
}

/// How a task is named in the lines for the user.
fn who(r: &PromptRecord) -> String {
    format!("{} sheet {} seed {}", r.sequence, r.index, r.seed)
}

impl Run<'_> {
    /// The server for the next prompt of task `t`: alive, not tried by it, with a
    /// free slot (unless `capped` is false), and the shortest queue (what it
    /// reported, or our prompts there if more).
    fn pick(&mut self, t: usize, capped: bool) -> Option<usize> {
        let timer = Instant::now();
        let cap = self.a.per_server;
        let tried = &self.tasks[t].tried;
        let best = self
            .servers
            .iter()
            .enumerate()
            .filter(|(s, srv)| srv.alive && !tried.contains(s) && (!capped || srv.in_flight < cap))
            .min_by_key(|(s, srv)| {
                let reported = srv.reported.map(|r| r.0).unwrap_or(0);
                (reported.max(srv.in_flight as u64), srv.in_flight, *s)
            })
            .map(|(s, _)| s);
        self.picking += timer.elapsed();
        best
    }

    /// Refresh the queue lengths of servers with a free slot that have no live
    /// report newer than one polling interval.
    fn refresh_queues(&mut self) {
        let every = Duration::from_millis(self.a.poll_ms);
        for s in 0..self.servers.len() {
            let srv = &self.servers[s];
            if !srv.alive
                || srv.in_flight >= self.a.per_server
                || srv.reported.is_some_and(|(_, at)| at.elapsed() < every)
            {
                continue;
            }
            match srv.client.queue_remaining() {
                Ok(n) => self.servers[s].reported = Some((n, Instant::now())),
                Err(e) if is_transport(&e) => self.server_down(s, &e),
                Err(e) => {
                    // A reply that is no queue length: our own count stands in.
                    self.servers[s].reported = Some((0, Instant::now()));
                    self.note_once(s, &format!("{e:#}"));
                }
            }
        }
    }

    fn note_once(&mut self, s: usize, what: &str) {
        if !self.servers[s].noted {
            self.servers[s].noted = true;
            self.report.note(&format!(
                "note: server {} sent what does not fit ComfyUI's API ({}); ignored",
                self.servers[s].client.url,
                printable(what)
            ));
        }
    }

    fn fatal(e: &anyhow::Error) -> bool {
        is_deadline(e) || !is_transport(e)
    }

    /// Upload (where needed) and queue task `t` on server `s`. Errors end the
    /// submit; a server that does not answer is put out of the run instead.
    fn dispatch(&mut self, t: usize, s: usize) -> Result<()> {
        let jobs = self.jobs;
        let jid = self.tasks[t].job;
        let job = &jobs[jid];
        if !self.a.no_upload && !self.servers[s].uploaded.contains_key(&jid) {
            match self.servers[s]
                .client
                .upload_image(&job.png, &job.upload_name)
            {
                Ok(name) => {
                    if name != job.upload_name {
                        self.report.note(&format!(
                            "note: the server {} stored {} as {:?}, not {:?}; the workflow loads {:?}",
                            self.servers[s].client.url,
                            job.png.display(),
                            printable(&name),
                            job.upload_name,
                            printable(&name)
                        ));
                    }
                    self.servers[s].uploaded.insert(jid, name);
                }
                Err(e) if !Self::fatal(&e) => {
                    self.server_down(s, &e);
                    return Ok(());
                }
                Err(e) => return Err(e.context(format!("uploading {}", job.png.display()))),
            }
        }
        let mut wf = self.tasks[t].workflow.clone();
        if let Some(name) = self.servers[s].uploaded.get(&jid) {
            for (node, input) in &job.image_inputs {
                set_input(&mut wf, node, input, json!(name))?;
            }
        }
        let url = self.servers[s].client.url.clone();
        match self.servers[s].client.queue_prompt(&wf, &self.client_id) {
            Ok(id) => {
                let task = &mut self.tasks[t];
                task.tried.push(s);
                task.at = Some((s, id.clone()));
                task.record.prompt_id = Some(id.clone());
                task.record.comfy_server = Some(url.clone());
                self.servers[s].in_flight += 1;
                self.by_id.insert((s, id.clone()), t);
                self.report
                    .event(json!({"event": "queued", "sheet": task.record.stem,
                    "seed": task.record.seed, "server": url, "prompt_id": id}));
            }
            Err(e) => {
                let msg = format!("{e:#}");
                // Only ComfyUI's refusal is a per-prompt failure.
                if msg.starts_with("ComfyUI rejected") || msg.starts_with("ComfyUI reported") {
                    let task = &mut self.tasks[t];
                    task.record.status = "refused";
                    task.record.message = Some(msg.clone());
                    task.record.comfy_server = Some(url.clone());
                    self.finished(
                        t,
                        format!("{} on {url}: FAILED: {msg}", who(&self.tasks[t].record)),
                    )?;
                } else if !Self::fatal(&e) {
                    self.server_down(s, &e);
                } else {
                    return Err(e.context(format!(
                        "submitting {} with seed {}",
                        job.workflow_path.display(),
                        self.tasks[t].record.seed
                    )));
                }
            }
        }
        Ok(())
    }

    /// `--no-wait`: queue every prompt (shortest queue first, no cap) and print its id.
    fn queue_all(&mut self) -> Result<()> {
        for t in 0..self.tasks.len() {
            while !self.tasks[t].done && self.tasks[t].at.is_none() {
                let Some(s) = self.pick(t, false) else {
                    bail!("{}", self.no_server_left());
                };
                self.dispatch(t, s)?;
            }
            let r = &self.tasks[t].record;
            match (&self.tasks[t].at, &r.message) {
                (Some((s, id)), _) => println!(
                    "{}: queued, prompt {id} on {}",
                    who(r),
                    self.servers[*s].client.url
                ),
                (None, m) => println!("{}: refused: {}", who(r), m.as_deref().unwrap_or("")),
            }
        }
        Ok(())
    }

    /// Each server's last error, for the failure when none is left.
    fn no_server_left(&self) -> String {
        format!(
            "no ComfyUI server is left: {}",
            self.servers
                .iter()
                .map(|s| format!(
                    "{}: {}",
                    s.client.url,
                    s.last_error.as_deref().unwrap_or("still up")
                ))
                .collect::<Vec<_>>()
                .join("; ")
        )
    }

    /// Server `s` stopped answering: out of the run; its unfinished prompts go
    /// back to be queued on the others (each at most once per server).
    fn server_down(&mut self, s: usize, e: &anyhow::Error) {
        let srv = &mut self.servers[s];
        if !srv.alive {
            return;
        }
        srv.alive = false;
        srv.listener = None;
        srv.in_flight = 0;
        let msg = printable(&format!("{e:#}"));
        srv.last_error = Some(msg.clone());
        let url = srv.client.url.clone();
        let mut moved = 0;
        for task in self.tasks.iter_mut() {
            if matches!(&task.at, Some((ts, _)) if *ts == s) {
                let (_, id) = task.at.take().expect("matched");
                self.by_id.remove(&(s, id));
                task.record.prompt_id = None;
                task.record.comfy_server = None;
                moved += 1;
            }
        }
        self.report.note(&format!(
            "server {url} stopped answering ({msg}); {moved} unfinished prompt(s) go to the other servers"
        ));
        self.report
            .event(json!({"event": "server_down", "server": url, "error": msg, "moved": moved}));
    }

    /// Task `t` is done (its record filled): journal, line, bar.
    fn finished(&mut self, t: usize, line: String) -> Result<()> {
        let task = &mut self.tasks[t];
        task.done = true;
        if let Some((s, id)) = task.at.take() {
            self.by_id.remove(&(s, id));
            self.servers[s].in_flight = self.servers[s].in_flight.saturating_sub(1);
        }
        if let Some(j) = &mut self.journal {
            j.record(&task.record)?;
        }
        let r = &task.record;
        self.report.line(&line);
        self.report.event(json!({"event": if r.status == "success" { "done" } else { "failed" },
            "sheet": r.stem, "seed": r.seed, "server": r.comfy_server, "prompt_id": r.prompt_id,
            "files": r.images.iter().map(|i| i.file.clone()).collect::<Vec<_>>(), "message": r.message}));
        self.report.bar.inc(1);
        Ok(())
    }

    /// Ask server `s` about its prompt of task `t`; take the outcome if there is one.
    fn check(&mut self, t: usize) -> Result<()> {
        let Some((s, id)) = self.tasks[t].at.clone() else {
            return Ok(());
        };
        let url = self.servers[s].client.url.clone();
        let outcome = match self.servers[s].client.history(&id) {
            Ok(None) => return Ok(()),
            Ok(Some(o)) => o,
            Err(e) if is_deadline(&e) => return Err(e),
            Err(e) if is_transport(&e) => {
                self.server_down(s, &e);
                return Ok(());
            }
            Err(e) => Outcome::Failed {
                node: String::new(),
                node_type: String::new(),
                message: format!("{e:#}"),
            },
        };
        let line = match outcome {
            Outcome::Failed {
                node,
                node_type,
                message,
            } => {
                let at = if node.is_empty() {
                    String::new()
                } else {
                    format!(" at node {node} ({node_type})")
                };
                let r = &mut self.tasks[t].record;
                r.status = "failed";
                r.message = Some(format!("{message}{at}"));
                format!("{}: prompt {id} on {url} FAILED{at}: {message}", who(r))
            }
            Outcome::Success(images) => {
                let client = &self.servers[s].client;
                match fetch_images(client, &mut self.tasks[t].record, &images, &self.out) {
                    Ok(files) => {
                        self.servers[s].made += 1;
                        let r = &mut self.tasks[t].record;
                        r.status = "success";
                        format!(
                            "{}: prompt {id} on {url} done: {}",
                            who(r),
                            if files.is_empty() {
                                "no output image".to_string()
                            } else {
                                files.join(", ")
                            }
                        )
                    }
                    Err(e) if is_deadline(&e) => return Err(e),
                    Err(e) if is_transport(&e) => {
                        self.tasks[t].record.images.clear();
                        self.server_down(s, &e);
                        return Ok(());
                    }
                    Err(e) => {
                        let r = &mut self.tasks[t].record;
                        r.status = "failed";
                        r.message = Some(format!("{e:#}"));
                        format!("{}: prompt {id} on {url} FAILED: {e:#}", who(r))
                    }
                }
            }
        };
        self.finished(t, line)
    }

    /// Queue what fits, follow it to its end, until every prompt is done.
    fn follow(&mut self) -> Result<()> {
        let (tx, rx) = mpsc::channel::<(usize, Event)>();
        if !self.a.no_ws {
            let timeout = Duration::from_secs_f64(self.a.conn.request_timeout_s.min(10.0));
            for (s, srv) in self.servers.iter_mut().enumerate() {
                match ws::listen(&srv.client.url, &self.client_id, timeout, s, tx.clone()) {
                    Ok(l) => srv.listener = Some(l),
                    Err(e) => self.report.note(&format!(
                        "note: no live events from {} ({}); polling /history",
                        srv.client.url,
                        printable(&format!("{e:#}"))
                    )),
                }
            }
        }
        drop(tx);
        let poll = Duration::from_millis(self.a.poll_ms);
        let mut step: BTreeMap<usize, (u64, u64)> = BTreeMap::new();
        loop {
            let busy = Instant::now();
            // Queue what fits.
            self.refresh_queues();
            for t in 0..self.tasks.len() {
                if self.tasks[t].done || self.tasks[t].at.is_some() {
                    continue;
                }
                if !self.servers.iter().any(|s| s.alive) {
                    break;
                }
                // No server left that has not tried it: it fails, the rest go on.
                if !self
                    .servers
                    .iter()
                    .enumerate()
                    .any(|(s, srv)| srv.alive && !self.tasks[t].tried.contains(&s))
                {
                    let r = &mut self.tasks[t].record;
                    r.status = "failed";
                    r.message = Some("every server that could run it went away".into());
                    let line = format!(
                        "{}: FAILED: every server that could run it went away",
                        who(r)
                    );
                    self.finished(t, line)?;
                    continue;
                }
                let Some(s) = self.pick(t, true) else {
                    continue;
                };
                self.dispatch(t, s)?;
            }
            if self.tasks.iter().all(|t| t.done) {
                self.busy += busy.elapsed();
                return Ok(());
            }
            if !self.servers.iter().any(|s| s.alive) {
                bail!(
                    "{} ({} prompt(s) unfinished; a rerun into {} resumes)",
                    self.no_server_left(),
                    self.tasks.iter().filter(|t| !t.done).count(),
                    self.out.display()
                );
            }
            // Poll the servers that are due.
            let now = Instant::now();
            for s in 0..self.servers.len() {
                let srv = &self.servers[s];
                if !srv.alive || srv.next_poll > now || srv.in_flight == 0 {
                    continue;
                }
                let ids: Vec<usize> = self
                    .tasks
                    .iter()
                    .enumerate()
                    .filter(|(_, t)| matches!(&t.at, Some((ts, _)) if *ts == s))
                    .map(|(i, _)| i)
                    .collect();
                for t in ids {
                    self.check(t)?;
                }
                let srv = &mut self.servers[s];
                let every = if srv.listener.is_some() {
                    (poll * 10).max(Duration::from_secs(2))
                } else {
                    poll
                };
                srv.next_poll = Instant::now() + every;
            }
            self.busy += busy.elapsed();
            // Wait for an event or the next poll.
            let next = self
                .servers
                .iter()
                .filter(|s| s.alive && s.in_flight > 0)
                .map(|s| s.next_poll)
                .min()
                .unwrap_or_else(|| Instant::now() + poll);
            let left = self.servers[0].client.time_left()?.unwrap_or(Duration::MAX);
            let wait = next
                .saturating_duration_since(Instant::now())
                .min(left)
                .max(Duration::from_millis(1));
            let mut first = rx.recv_timeout(wait).ok();
            let busy = Instant::now();
            while let Some((s, ev)) = first.take().or_else(|| rx.try_recv().ok()) {
                self.event(s, ev, &mut step)?;
            }
            self.busy += busy.elapsed();
        }
    }

    fn event(&mut self, s: usize, ev: Event, step: &mut BTreeMap<usize, (u64, u64)>) -> Result<()> {
        if !self.servers[s].alive {
            return Ok(());
        }
        let task_of =
            |id: &str, by: &HashMap<(usize, String), usize>| by.get(&(s, id.to_string())).copied();
        match ev {
            Event::Queue(n) => self.servers[s].reported = Some((n, Instant::now())),
            // Events of prompts this submit did not queue (another client's, or
            // a server's invention) are not counted anywhere.
            Event::Executing { .. } => {}
            Event::Progress {
                prompt_id,
                value,
                max,
            } => {
                if let Some(t) = task_of(&prompt_id, &self.by_id) {
                    step.insert(s, (value, max));
                    let running: usize = self.servers.iter().map(|s| s.in_flight).sum();
                    self.report.bar.set_message(format!(
                        "{running} running; {}: step {value}/{max}",
                        self.servers[s].client.url
                    ));
                    let r = &self.tasks[t].record;
                    self.report.event(json!({"event": "progress", "sheet": r.stem, "seed": r.seed,
                        "server": self.servers[s].client.url, "prompt_id": prompt_id, "value": value, "max": max}));
                }
            }
            Event::Finished { prompt_id } | Event::Failed { prompt_id, .. } => {
                if let Some(t) = task_of(&prompt_id, &self.by_id) {
                    self.check(t)?;
                    // ComfyUI may announce the end before /history has it.
                    if !self.tasks[t].done {
                        let soon = Instant::now() + Duration::from_millis(self.a.poll_ms);
                        let srv = &mut self.servers[s];
                        srv.next_poll = srv.next_poll.min(soon);
                    }
                }
            }
            Event::Ignored(why) => self.note_once(s, &why),
            Event::Closed(why) => {
                let srv = &mut self.servers[s];
                if srv.listener.take().is_some() {
                    srv.next_poll = Instant::now();
                    let url = srv.client.url.clone();
                    self.report.note(&format!(
                        "note: live events from {url} ended ({why}); polling /history"
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Download a prompt's output images to `<out>/<sheet>_seed<N>[_i].png`, each
/// checked to decode and written atomically.
fn fetch_images(
    client: &Client,
    r: &mut PromptRecord,
    images: &[ImageRef],
    out: &Path,
) -> Result<Vec<String>> {
    let outputs: Vec<&ImageRef> = images.iter().filter(|i| i.kind == "output").collect();
    for img in &outputs {
        check_server_name(img)?;
    }
    let mut files = Vec::new();
    let mut made = Vec::new();
    for (i, img) in outputs.iter().enumerate() {
        let bytes = client.view(img)?;
        check_png(&bytes, img)?;
        let name = if i == 0 {
            format!("{}_seed{}.png", r.stem, r.seed)
        } else {
            format!("{}_seed{}_{i}.png", r.stem, r.seed)
        };
        let path = out.join(&name);
        motion::atomic::write_file(&path, &bytes)
            .with_context(|| format!("writing {}", path.display()))?;
        made.push(PromptImage {
            file: name,
            sha256: sha256_hex(&bytes),
            server: (*img).clone(),
        });
        files.push(path.display().to_string());
    }
    r.images = made;
    Ok(files)
}

/// `neft comfy bench`: the sheets' prompts over the first 1, 2, … servers.
pub fn bench(b: &BenchArgs) -> Result<()> {
    let urls = b.conn.urls()?;
    let mut base = None;
    println!(
        "{:>7} {:>8} {:>9} {:>10} {:>8} {:>16} {:>15}  images per server",
        "servers",
        "prompts",
        "seconds",
        "prompts/s",
        "speed-up",
        "client ms/prompt",
        "pick µs/prompt"
    );
    for k in 1..=urls.len() {
        let out = std::env::temp_dir().join(format!("neft-comfy-bench-{}-{k}", std::process::id()));
        anyhow::ensure!(
            !out.exists(),
            "{}: exists; the benchmark writes only into a new folder",
            out.display()
        );
        let a = SubmitArgs {
            conn: super::ServerArgs {
                server: urls[..k].to_vec(),
                servers: Vec::new(),
                ..b.conn.clone()
            },
            dir: b.dir.clone(),
            out: Some(out.clone()),
            no_upload: false,
            no_wait: false,
            client_id: None,
            deadline_s: 86400.0,
            poll_ms: b.poll_ms,
            per_server: b.per_server,
            progress: ProgressMode::None,
            no_ws: false,
        };
        let r = submit_with(&a, true);
        // The folder is this benchmark's own.
        let _ = std::fs::remove_dir_all(&out);
        let (records, stats) = r?;
        let failed = records.iter().filter(|r| !r.ok()).count();
        anyhow::ensure!(failed == 0, "{failed} prompt(s) failed on {k} server(s)");
        let n = stats.ran.max(1) as f64;
        let rate = stats.ran as f64 / stats.wall.as_secs_f64();
        let base_rate = *base.get_or_insert(rate);
        println!(
            "{k:>7} {:>8} {:>9.3} {:>10.2} {:>7.2}x {:>16.3} {:>15.1}  {}",
            stats.ran,
            stats.wall.as_secs_f64(),
            rate,
            rate / base_rate,
            stats.busy.as_secs_f64() * 1e3 / n,
            stats.picking.as_secs_f64() * 1e6 / n,
            stats
                .made
                .iter()
                .map(|(_, m)| m.to_string())
                .collect::<Vec<_>>()
                .join("/")
        );
    }
    Ok(())
}
