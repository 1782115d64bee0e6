//! The stages of the pipeline: each one's name, configuration section, flags
//! (the very `clap::Args` struct of its subcommand), run function and inputs.
//!
//! A stage's configuration (`neft.toml`) is its subcommand's flags; `neft all`
//! turns it, with the paths between stages, into an argument list that the
//! stage's own parser reads into its typed arguments ([`StageArgs`]).

use crate::cmd::comfy::SubmitArgs;
use crate::cmd::eval::EvalArgs;
use crate::cmd::export::ExportArgs;
use crate::cmd::render::RenderArgs;
use crate::cmd::retime::RetimeArgs;
use crate::cmd::sheets::SheetsArgs;
use crate::cmd::synth::SynthArgs;
use crate::cmd::train::TrainArgs;
use anyhow::Result;
use clap::{Args, FromArgMatches};

/// A stage of `neft all`, in pipeline order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Stage {
    /// Only for the synthetic data.
    Synth,
    Retime,
    Train,
    Eval,
    Export,
    Render,
    Sheets,
    /// Only when a ComfyUI server is configured (`[comfy] server = …`).
    Diffuse,
}

/// One flag of a stage: its long name, default, and whether it takes a value.
pub struct Flag {
    pub name: String,
    pub default: Option<String>,
    pub takes_value: bool,
}

impl Stage {
    /// Every stage in pipeline order.
    pub const ALL: [Stage; 8] = [
        Stage::Synth,
        Stage::Retime,
        Stage::Train,
        Stage::Eval,
        Stage::Export,
        Stage::Render,
        Stage::Sheets,
        Stage::Diffuse,
    ];

    /// The stage's name: its output folder, its `--until` value, its record.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Synth => "synth",
            Stage::Retime => "retime",
            Stage::Train => "train",
            Stage::Eval => "eval",
            Stage::Export => "export",
            Stage::Render => "render",
            Stage::Sheets => "sheets",
            Stage::Diffuse => "diffuse",
        }
    }

    /// The configuration section: the diffusion stage's is `[comfy]`.
    pub fn section(self) -> &'static str {
        match self {
            Stage::Diffuse => "comfy",
            s => s.name(),
        }
    }

    /// The subcommand that runs the stage alone (`neft <command>`).
    pub fn command_name(self) -> &'static str {
        match self {
            Stage::Diffuse => "comfy submit",
            s => s.name(),
        }
    }

    pub fn from_name(name: &str) -> Option<Stage> {
        Stage::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The stage a configuration section configures.
    pub fn from_section(section: &str) -> Option<Stage> {
        Stage::ALL.into_iter().find(|s| s.section() == section)
    }

    /// The stages whose output folders this stage reads. The retiming's inputs are
    /// the motion data (the synthetic stage's output or a Human3.6M folder) and its
    /// anchors, which the run's configuration names; the render's include any
    /// artist's BVH files.
    pub fn upstream(self) -> &'static [Stage] {
        match self {
            Stage::Synth | Stage::Retime => &[],
            Stage::Train => &[Stage::Retime],
            Stage::Eval | Stage::Export => &[Stage::Retime, Stage::Train],
            Stage::Render => &[Stage::Export],
            Stage::Sheets => &[Stage::Render],
            Stage::Diffuse => &[Stage::Sheets],
        }
    }

    /// The stage's flag parser.
    pub fn command(self) -> clap::Command {
        fn of<T: Args>(name: &'static str) -> clap::Command {
            T::augment_args(clap::Command::new(name).no_binary_name(true))
        }
        let name = self.name();
        match self {
            Stage::Synth => of::<SynthArgs>(name),
            Stage::Retime => of::<RetimeArgs>(name),
            Stage::Train => of::<TrainArgs>(name),
            Stage::Eval => of::<EvalArgs>(name),
            Stage::Export => of::<ExportArgs>(name),
            Stage::Render => of::<RenderArgs>(name),
            Stage::Sheets => of::<SheetsArgs>(name),
            Stage::Diffuse => of::<SubmitArgs>(name),
        }
    }

    /// Every flag of the stage, in the parser's order.
    pub fn flags(self) -> Vec<Flag> {
        self.command()
            .get_arguments()
            .filter_map(|a| {
                let name = a.get_long()?.to_string();
                let default = a
                    .get_default_values()
                    .iter()
                    .map(|v| v.to_string_lossy().into_owned())
                    .collect::<Vec<_>>();
                Some(Flag {
                    name,
                    default: (!default.is_empty()).then(|| default.join(",")),
                    takes_value: a.get_action().takes_values(),
                })
            })
            .collect()
    }

    /// The stage's typed arguments from an argument list.
    pub fn parse(self, argv: &[String]) -> Result<StageArgs, clap::Error> {
        fn typed<T: Args + FromArgMatches>(
            stage: Stage,
            argv: &[String],
        ) -> clap::error::Result<T> {
            T::from_arg_matches(&stage.command().try_get_matches_from(argv)?)
        }
        Ok(match self {
            Stage::Synth => StageArgs::Synth(typed(self, argv)?),
            Stage::Retime => StageArgs::Retime(typed(self, argv)?),
            Stage::Train => StageArgs::Train(typed(self, argv)?),
            Stage::Eval => StageArgs::Eval(typed(self, argv)?),
            Stage::Export => StageArgs::Export(typed(self, argv)?),
            Stage::Render => StageArgs::Render(typed(self, argv)?),
            Stage::Sheets => StageArgs::Sheets(typed(self, argv)?),
            Stage::Diffuse => StageArgs::Diffuse(typed(self, argv)?),
        })
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A stage with its arguments, ready to run.
#[derive(Clone, Debug)]
pub enum StageArgs {
    Synth(SynthArgs),
    Retime(RetimeArgs),
    Train(TrainArgs),
    Eval(EvalArgs),
    Export(ExportArgs),
    Render(RenderArgs),
    Sheets(SheetsArgs),
    Diffuse(SubmitArgs),
}

impl StageArgs {
    /// What can be checked of the stage's flags before any stage runs (its inputs
    /// may not exist yet): `neft all` checks every stage's first.
    pub fn check(&self) -> Result<()> {
        match self {
            StageArgs::Export(a) => crate::cmd::export::check_args(a).map(drop),
            StageArgs::Render(a) => crate::cmd::render::check_args(a).map(drop),
            StageArgs::Sheets(a) => crate::cmd::sheets::check_args(a),
            _ => Ok(()),
        }
    }

    pub fn run(&self) -> Result<()> {
        match self {
            StageArgs::Synth(a) => crate::cmd::synth::run(a),
            StageArgs::Retime(a) => crate::cmd::retime::run(a),
            StageArgs::Train(a) => crate::cmd::train::run(a),
            StageArgs::Eval(a) => crate::cmd::eval::run(a),
            StageArgs::Export(a) => crate::cmd::export::run(a),
            StageArgs::Render(a) => crate::cmd::render::run(a),
            StageArgs::Sheets(a) => crate::cmd::sheets::run(a),
            StageArgs::Diffuse(a) => crate::cmd::comfy::diffuse(a),
        }
    }
}

/// A flag parser's error on one line, without its usage hints.
pub fn clap_message(e: &clap::Error) -> String {
    e.to_string()
        .lines()
        .map(str::trim)
        .take_while(|l| !l.starts_with("Usage:") && !l.starts_with("For more information"))
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
        .trim_start_matches("error: ")
        .to_string()
}
