//! (in progress)
#[derive(clap::Subcommand, Clone, Debug)]
pub enum ComfyCommand { Submit {} }
pub fn run(_a: &ComfyCommand) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
