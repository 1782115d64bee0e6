//! (in progress)
#[derive(clap::Subcommand, Clone, Debug)]
pub enum AnchorsCommand { Detect {} }
pub fn run(_a: &AnchorsCommand) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
