//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct RenderArgs {}
#[derive(clap::Args, Clone, Debug)]
pub struct BenchRenderArgs {}
pub fn run(_a: &RenderArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
pub fn bench(_a: &BenchRenderArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
