//! The error envelope every refused request carries (HTTP bodies and WebSocket `error`s share
//! its kinds).

use serde::{Deserialize, Serialize};

/// The JSON error envelope: `{"error": "<kind>", "detail": "<what is wrong>", "field": ...}`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorBody {
    /// Machine-readable kind, e.g. `invalid_episode`, `not_found`, `conflict`.
    pub error: String,
    /// Human-readable explanation.
    pub detail: String,
    /// The offending input field, dotted, when one is to blame.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub field: Option<String>,
}

/// Whether an error kind means "try again later" rather than "this data is bad".
pub fn is_transient(error: &str) -> bool {
    matches!(
        error,
        "overloaded" | "storage_full" | "internal" | "rate_limited"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn load_and_storage_kinds_are_transient_and_data_kinds_are_not() {
        for kind in ["overloaded", "storage_full", "internal", "rate_limited"] {
            assert!(is_transient(kind), "{kind}");
        }
        for kind in [
            "invalid_episode",
            "conflict",
            "not_found",
            "forbidden",
            "unauthorized",
        ] {
            assert!(!is_transient(kind), "{kind}");
        }
    }

    #[test]
    fn an_envelope_without_a_field_omits_it() {
        let body = ErrorBody {
            error: "not_found".into(),
            detail: "no such run".into(),
            field: None,
        };
        assert_eq!(
            serde_json::to_string(&body).unwrap(),
            r#"{"error":"not_found","detail":"no such run"}"#
        );
    }
}
