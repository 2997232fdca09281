//! `o3n trace` (being written).

/// Arguments of `o3n trace`.
#[derive(clap::Args)]
pub struct Args {}

/// Run `o3n trace`.
///
/// # Errors
/// Always, until the subcommand lands.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("o3n trace is not built yet")
}
