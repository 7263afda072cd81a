//! `scatterscan patterns --out DIR`.

#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`patterns` is under construction")
}
