//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct ExportArgs {}
pub fn run(_a: &ExportArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
