//! The `o3n` command.

fn main() {
    println!("o3n {}", env!("CARGO_PKG_VERSION"));
}
