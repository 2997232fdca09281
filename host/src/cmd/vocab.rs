//! `o3n vocab` (being written).

/// Arguments of `o3n vocab`.
#[derive(clap::Args)]
pub struct Args {}

/// Run `o3n vocab`.
///
/// # Errors
/// Always, until the subcommand lands.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("o3n vocab is not built yet")
}
