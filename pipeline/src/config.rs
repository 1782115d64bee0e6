//! (in progress)
#[derive(clap::Subcommand, Clone, Debug)]
pub enum ConfigCommand { Show {} }
pub fn run(_a: &ConfigCommand) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
