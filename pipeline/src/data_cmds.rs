//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct SynthArgs {}
#[derive(clap::Args, Clone, Debug)]
pub struct RetimeArgs {}
#[derive(clap::Args, Clone, Debug)]
pub struct FkArgs {}
pub fn synth(_a: &SynthArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
pub fn retime(_a: &RetimeArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
pub fn fk(_a: &FkArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
