//! `o3n convert` (being written).

/// Arguments of `o3n convert`.
#[derive(clap::Args)]
pub struct Args {}

/// Run `o3n convert`.
///
/// # Errors
/// Always, until the subcommand lands.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("o3n convert is not built yet")
}
