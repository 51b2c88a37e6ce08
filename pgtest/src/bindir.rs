//! Where the PostgreSQL server binaries are.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::bail;

/// Where Debian's `postgresql-NN` packages put their binaries: `/usr/lib/postgresql/NN/bin`.
const DEBIAN_ROOT: &str = "/usr/lib/postgresql";

/// The binaries a cluster needs, all in one directory.
const REQUIRED: [&str; 3] = ["initdb", "pg_ctl", "createdb"];

/// The directory holding `initdb`, `pg_ctl` and `createdb`: `pg_config --bindir` when
/// `pg_config` is on the PATH and that directory has them (Debian's client-only `pg_config`
/// answers `/usr/bin`, which does not), else the highest-versioned `/usr/lib/postgresql/*/bin`
/// that has them.
pub fn find() -> anyhow::Result<PathBuf> {
    let from_pg_config = Command::new("pg_config")
        .arg("--bindir")
        .output()
        .ok()
        .filter(|out| out.status.success())
        .map(|out| PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()));
    choose(from_pg_config, Path::new(DEBIAN_ROOT))
}

/// [`find`]'s rule, over a given `pg_config` answer and versions root.
fn choose(from_pg_config: Option<PathBuf>, versions_root: &Path) -> anyhow::Result<PathBuf> {
    if let Some(dir) = from_pg_config.filter(|dir| has_binaries(dir)) {
        return Ok(dir);
    }
    let mut versions: Vec<(Vec<u32>, PathBuf)> = std::fs::read_dir(versions_root)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|entry| {
            let version = parse_version(entry.file_name().to_str()?)?;
            let bin = entry.path().join("bin");
            has_binaries(&bin).then_some((version, bin))
        })
        .collect();
    versions.sort();
    match versions.pop() {
        Some((_, bin)) => Ok(bin),
        None => bail!(
            "no PostgreSQL server binaries ({}) found: `pg_config --bindir` is not on the PATH \
             or lacks them, and no {}/*/bin has them; install Debian's `postgresql` package \
             (scripts/setup-postgres does)",
            REQUIRED.join(", "),
            versions_root.display()
        ),
    }
}

fn has_binaries(dir: &Path) -> bool {
    REQUIRED.iter().all(|name| dir.join(name).is_file())
}

/// `"15"` -> `[15]`, `"9.6"` -> `[9, 6]`; anything else is not a version directory.
fn parse_version(name: &str) -> Option<Vec<u32>> {
    name.split('.').map(|part| part.parse().ok()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fake_bindir(root: &Path, version: &str, binaries: &[&str]) -> PathBuf {
        let bin = root.join(version).join("bin");
        std::fs::create_dir_all(&bin).unwrap();
        for name in binaries {
            std::fs::write(bin.join(name), "").unwrap();
        }
        bin
    }

    #[test]
    fn the_highest_version_with_every_binary_is_chosen() {
        let root = tempfile::tempdir().unwrap();
        fake_bindir(root.path(), "9.6", &REQUIRED);
        let fifteen = fake_bindir(root.path(), "15", &REQUIRED);
        fake_bindir(root.path(), "16", &["initdb"]);
        fake_bindir(root.path(), "latest", &REQUIRED);

        assert_eq!(choose(None, root.path()).unwrap(), fifteen);
    }

    #[test]
    fn pg_config_wins_only_when_its_directory_has_the_binaries() {
        let root = tempfile::tempdir().unwrap();
        let fifteen = fake_bindir(root.path(), "15", &REQUIRED);
        let custom = fake_bindir(root.path(), "custom", &REQUIRED);
        let client_only = fake_bindir(root.path(), "client", &["psql"]);

        assert_eq!(choose(Some(custom.clone()), root.path()).unwrap(), custom);
        assert_eq!(choose(Some(client_only), root.path()).unwrap(), fifteen);
    }

    #[test]
    fn without_binaries_the_error_names_the_package_and_the_setup_script() {
        let root = tempfile::tempdir().unwrap();
        fake_bindir(root.path(), "15", &["psql"]);

        let message = choose(None, root.path()).unwrap_err().to_string();

        assert!(message.contains("`postgresql` package"), "{message}");
        assert!(message.contains("scripts/setup-postgres"), "{message}");
    }
}
