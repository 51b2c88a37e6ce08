//! Holds a throwaway PostgreSQL cluster for manual work, e.g. `qbatch-server --db URL`:
//! prints the URL of its database `qbatch` and its directory, then keeps it until standard
//! input closes (Ctrl-D) or this process is stopped in any way (Ctrl-C, SIGKILL).

use std::io::Read;

fn main() -> anyhow::Result<()> {
    let cluster = qbatch_pgtest::shared()?;
    let url = cluster.create_database("qbatch")?;
    println!("{url}");
    println!("directory: {}", cluster.dir().display());
    eprintln!("PostgreSQL is up; close standard input (Ctrl-D) or press Ctrl-C to stop it");
    std::io::stdin().read_to_end(&mut Vec::new())?;
    Ok(())
}
