//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct AllArgs {}
pub fn run(_a: &AllArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
