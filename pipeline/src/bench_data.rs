//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct BenchDataArgs {}
pub fn run(_a: &BenchDataArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
