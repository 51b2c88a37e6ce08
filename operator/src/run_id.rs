//! A run's id, as the server gives it and the operator types it back.

use std::fmt;
use std::str::FromStr;

/// A run's id (the server makes them UUIDs): letters, digits, `-` and `_`, so it is always one
/// safe segment of a URL path.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunId(String);

/// The longest id accepted.
const MAX_LEN: usize = 128;

impl FromStr for RunId {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let safe = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
        if s.is_empty() || s.len() > MAX_LEN || !s.chars().all(safe) {
            return Err(format!(
                "a run id is 1 to {MAX_LEN} letters, digits and dashes (as `runs list` shows), got {s:?}"
            ));
        }
        Ok(Self(s.to_string()))
    }
}

impl fmt::Display for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_uuid_is_a_run_id() {
        let id: RunId = "0b7e4c5e-8d6f-4c8e-9a57-1f2e3d4c5b6a".parse().unwrap();
        assert_eq!(id.to_string(), "0b7e4c5e-8d6f-4c8e-9a57-1f2e3d4c5b6a");
    }

    #[test]
    fn ids_that_would_change_the_url_path_are_refused() {
        for bad in ["", "../runs", "a/b", "a?b=1", "a b", "é"] {
            let e = bad.parse::<RunId>().unwrap_err();
            assert!(e.contains("run id"), "{bad:?}: {e}");
        }
    }
}
