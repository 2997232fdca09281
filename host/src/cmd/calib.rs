//! `o3n calib` (being written).

/// Arguments of `o3n calib`.
#[derive(clap::Args)]
pub struct Args {}

/// Run `o3n calib`.
///
/// # Errors
/// Always, until the subcommand lands.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("o3n calib is not built yet")
}
