//! The pipeline configuration (`neft.toml`) and `neft config show`.
//!
//! One TOML file: a `[run]` table (where outputs go, the seed, the data) and one
//! table per stage whose keys are that stage's command-line flags. The effective
//! configuration of a stage is every flag of the stage with its built-in default,
//! overridden by the file.

use crate::stage::{clap_message, Stage};
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The configuration shipped with the project (also the defaults of `neft all`).
pub const DEFAULT_CONFIG: &str = include_str!("../../neft.toml");

/// The configuration read when no --config is given (optional).
pub const DEFAULT_FILE: &str = "neft.toml";

/// Flags the orchestrator sets itself (paths between stages).
pub const MANAGED: &[&str] = &[
    "data",
    "out",
    "checkpoint",
    "input",
    "render",
    "anchors",
    "detect",
    "resume",
    "dir",
];

/// Parsed configuration.
#[derive(Clone, Debug)]
pub struct Config {
    pub run: RunConfig,
    /// Per stage: flag → value (as text).
    pub stages: BTreeMap<Stage, BTreeMap<String, String>>,
    pub source: String,
}

#[derive(Clone, Debug)]
pub struct RunConfig {
    pub runs: PathBuf,
    pub name: String,
    pub seed: u64,
    pub data: String,
    pub anchors: String,
}

fn value_text(v: &toml::Value) -> Option<String> {
    Some(match v {
        toml::Value::String(s) => s.clone(),
        toml::Value::Integer(i) => i.to_string(),
        toml::Value::Float(f) => f.to_string(),
        toml::Value::Boolean(b) => b.to_string(),
        toml::Value::Array(a) => a
            .iter()
            .map(value_text)
            .collect::<Option<Vec<_>>>()?
            .join(","),
        _ => return None,
    })
}

impl Config {
    /// Parse a configuration; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Config> {
        let doc: toml::Table = text.parse().map_err(|e: toml::de::Error| {
            anyhow::anyhow!("{origin}: {}", e.to_string().trim_end())
        })?;
        let mut stages = BTreeMap::new();
        let mut run = RunConfig {
            runs: PathBuf::from("runs"),
            name: "default".into(),
            seed: 0,
            data: "synth".into(),
            anchors: String::new(),
        };
        for (section, v) in &doc {
            let toml::Value::Table(t) = v else {
                bail!("{origin}: `{section}` must be a table like [{section}]");
            };
            if section == "run" {
                for (k, v) in t {
                    let s = value_text(v)
                        .with_context(|| format!("{origin}: [run] {k}: unsupported value"))?;
                    match k.as_str() {
                        "runs" => {
                            anyhow::ensure!(
                                !s.trim().is_empty(),
                                "{origin}: [run] runs: an empty folder name (use \".\" for the current folder)"
                            );
                            run.runs = PathBuf::from(s)
                        }
                        "name" => {
                            // The run name becomes one folder under `runs`.
                            motion::names::safe_component(&s, "[run] name")
                                .map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
                            run.name = s
                        }
                        "seed" => {
                            run.seed = s
                                .parse()
                                .map_err(|_| anyhow::anyhow!("{origin}: [run] seed: expected a whole number, found {s:?}"))?
                        }
                        "data" => run.data = s,
                        "anchors" => run.anchors = s,
                        _ => bail!("{origin}: [run] {k}: unknown key (expected runs, name, seed, data, anchors)"),
                    }
                }
                continue;
            }
            let section_name = section;
            let Some(stage) = Stage::from_section(section) else {
                bail!(
                    "{origin}: [{section_name}]: unknown stage (expected run or one of {})",
                    Stage::ALL.map(Stage::section).join(", ")
                );
            };
            let mut flags = BTreeMap::new();
            for (k, v) in t {
                if MANAGED.contains(&k.as_str()) {
                    bail!("{origin}: [{section_name}] {k}: set by the pipeline itself, not by the configuration");
                }
                let s = value_text(v).with_context(|| {
                    format!("{origin}: [{section_name}] {k}: unsupported value")
                })?;
                flags.insert(k.clone(), s);
            }
            stages.insert(stage, flags);
        }
        let cfg = Config {
            run,
            stages,
            source: origin.to_string(),
        };
        cfg.check_flags()?;
        Ok(cfg)
    }

    /// Load `path` when given (it must exist), else `./neft.toml` if it exists,
    /// else the built-in defaults.
    pub fn load(path: Option<&Path>) -> Result<Config> {
        let (path, required) = match path {
            Some(p) => (p, true),
            None => (Path::new(DEFAULT_FILE), false),
        };
        if path.exists() || required {
            let text = motion::format::read_text(path)
                .with_context(|| format!("--config {}: cannot read", path.display()))?;
            Config::parse(&text, &path.display().to_string())
        } else {
            Config::parse(DEFAULT_CONFIG, "built-in neft.toml")
        }
    }

    /// Every configured flag must exist on its stage and its value must parse as
    /// that flag's type and range (switches take `true` or `false`).
    fn check_flags(&self) -> Result<()> {
        // In the order of the stages' names, so the first error reported stays the same.
        let mut stages: Vec<(&Stage, &BTreeMap<String, String>)> = self.stages.iter().collect();
        stages.sort_by_key(|(s, _)| s.name());
        for (stage, flags) in stages {
            let cmd = stage.command();
            let command = stage.command_name();
            let section = stage.section();
            for (k, v) in flags {
                let Some(arg) = cmd
                    .get_arguments()
                    .find(|a| a.get_long() == Some(k.as_str()))
                else {
                    bail!(
                        "{}: [{section}] {k}: `neft {command}` has no flag --{k} (see `neft {command} --help`)",
                        self.source
                    );
                };
                if !arg.get_action().takes_values() {
                    if v != "true" && v != "false" {
                        bail!(
                            "{}: [{section}] {k}: expected true or false, found {v:?}",
                            self.source
                        );
                    }
                    continue;
                }
                // The flag alone through the stage's own parser: its type and range.
                // Missing required flags and conflicts are the pipeline's business.
                if let Err(e) = cmd.clone().try_get_matches_from([format!("--{k}={v}")]) {
                    use clap::error::ErrorKind::*;
                    if !matches!(e.kind(), MissingRequiredArgument | ArgumentConflict) {
                        bail!(
                            "{}: [{section}] {k} = {v:?}: {}",
                            self.source,
                            clap_message(&e)
                        );
                    }
                }
            }
        }
        Ok(())
    }

    /// Override one value: `section.key=value`. The assignment is read as one
    /// line of TOML under its section, and what TOML parsed (not the raw text) is
    /// merged, so spaces around the names are TOML's business.
    pub fn set(&mut self, assignment: &str) -> Result<()> {
        let shape = || format!("--set {assignment:?}: expected section.key=value");
        let (key, value) = assignment.split_once('=').with_context(shape)?;
        let (section, k) = key.split_once('.').with_context(shape)?;
        // A value's surrounding spaces (`--set "run.data = synth"`) are not part of it.
        let quoted = toml::Value::String(value.trim().to_string()).to_string();
        let doc = format!("[{section}]\n{k} = {quoted}\n");
        let origin = format!("--set {assignment}");
        let one = Config::parse(&doc, &origin)?;
        // Exactly one section holding exactly one key: anything else means the
        // names smuggled in more TOML than one assignment.
        let table: toml::Table = doc.parse().map_err(|_| anyhow::anyhow!(shape()))?;
        let mut sections = table.iter();
        let (Some((section, toml::Value::Table(keys))), None) = (sections.next(), sections.next())
        else {
            bail!(shape());
        };
        let mut names = keys.keys();
        let (Some(k), None) = (names.next(), names.next()) else {
            bail!(shape());
        };
        if section == "run" {
            match k.as_str() {
                "runs" => self.run.runs = one.run.runs,
                "name" => self.run.name = one.run.name,
                "seed" => self.run.seed = one.run.seed,
                "data" => self.run.data = one.run.data,
                "anchors" => self.run.anchors = one.run.anchors,
                // `parse` refuses any other key of [run].
                _ => bail!("{origin}: [run] {k}: unknown key"),
            }
            return Ok(());
        }
        let stage = Stage::from_section(section)
            .with_context(|| format!("{origin}: [{section}]: unknown stage"))?;
        let parsed = one
            .flag(stage, k)
            .with_context(|| format!("{origin}: [{section}] {k}: not read"))?
            .to_string();
        self.stages
            .entry(stage)
            .or_default()
            .insert(k.clone(), parsed);
        Ok(())
    }

    /// The value configured for one flag of a stage.
    pub fn flag(&self, stage: Stage, key: &str) -> Option<&str> {
        self.stages
            .get(&stage)
            .and_then(|f| f.get(key))
            .map(String::as_str)
    }

    /// The ComfyUI server(s) of the diffusion stage, if any is configured
    /// (`server`, or `servers`: comma-separated once read).
    pub fn comfy_server(&self) -> Option<&str> {
        self.flag(Stage::Diffuse, "server")
            .or_else(|| self.flag(Stage::Diffuse, "servers"))
            .filter(|s| !s.is_empty())
    }

    /// Flags of a stage as command-line arguments.
    pub fn stage_args(&self, stage: Stage) -> Vec<String> {
        let mut out = Vec::new();
        if let Some(flags) = self.stages.get(&stage) {
            let known = stage.flags();
            for (k, v) in flags {
                let is_switch = known.iter().any(|f| f.name == *k && !f.takes_value);
                if is_switch {
                    if v == "true" {
                        out.push(format!("--{k}"));
                    }
                } else {
                    out.push(format!("--{k}"));
                    out.push(v.clone());
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn builtin() -> Config {
        Config::parse(DEFAULT_CONFIG, "built-in").unwrap()
    }

    #[test]
    fn set_merges_what_toml_parsed() {
        let mut c = builtin();
        c.set("run.data = /some/where").unwrap();
        assert_eq!(c.run.data, "/some/where");
        c.set(" run . seed=7").unwrap();
        assert_eq!(c.run.seed, 7);
        c.set("train .epochs=3").unwrap();
        assert_eq!(c.flag(Stage::Train, "epochs"), Some("3"));
        c.set("train.epochs =4").unwrap();
        assert_eq!(c.flag(Stage::Train, "epochs"), Some("4"));
        // Nothing else in the section was touched.
        let mut before = builtin().stages.remove(&Stage::Train).unwrap_or_default();
        let mut after = c.stages.remove(&Stage::Train).unwrap();
        before.remove("epochs");
        after.remove("epochs");
        assert_eq!(before, after);
    }

    #[test]
    fn set_refuses_what_is_not_one_assignment() {
        let mut c = builtin();
        for bad in [
            "run.colour=red",
            "trian.epochs=3",
            "train.epochs",
            "epochs=3",
            "train.no_such_flag=1",
            "train]\n[run.seed=1",
            "train.epochs=0",
            "train.a.b=1",
        ] {
            let e = c.set(bad).expect_err(bad).to_string();
            assert!(e.contains("--set"), "{bad}: {e}");
        }
    }
}
