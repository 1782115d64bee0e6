//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct SheetsArgs {}
pub fn run(_a: &SheetsArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
