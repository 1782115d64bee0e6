//! `neft config show`: the effective configuration, every stage parameter with its value.

use crate::config::{Config, MANAGED};
use crate::stage::Stage;
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Subcommand, Clone, Debug)]
pub enum ConfigCommand {
    /// Print the effective configuration: every stage parameter with its value.
    Show {
        /// Configuration file, which must exist (default: ./neft.toml if present, else the built-in one).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override a value: section.key=value (repeatable).
        #[arg(long = "set")]
        set: Vec<String>,
    },
}

pub fn run(c: &ConfigCommand) -> Result<()> {
    let ConfigCommand::Show { config, set } = c;
    let mut cfg = Config::load(config.as_deref())?;
    for s in set {
        cfg.set(s)?;
    }
    println!("# effective configuration (from {})", cfg.source);
    println!("[run]");
    println!("runs = {:?}", cfg.run.runs.display().to_string());
    println!("name = {:?}", cfg.run.name);
    println!("seed = {}", cfg.run.seed);
    println!("data = {:?}", cfg.run.data);
    println!("anchors = {:?}", cfg.run.anchors);
    for stage in Stage::ALL {
        println!("\n[{}]", stage.section());
        let set_here = cfg.stages.get(&stage);
        for flag in stage.flags() {
            let name = flag.name;
            if MANAGED.contains(&name.as_str()) || name == "help" {
                continue;
            }
            match set_here.and_then(|m| m.get(&name)) {
                Some(v) => println!("{name} = {v:?}"),
                None if name == "seed" => println!("# {name}: from [run] seed"),
                None => match flag.default {
                    Some(d) => println!("{name} = {d:?}  # default"),
                    None if !flag.takes_value => println!("{name} = false  # default"),
                    None => println!("# {name}: unset (the stage decides)  # default"),
                },
            }
        }
    }
    Ok(())
}
