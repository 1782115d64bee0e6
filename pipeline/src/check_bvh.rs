//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct CheckBvhArgs {}
pub fn run(_a: &CheckBvhArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
