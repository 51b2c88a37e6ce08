//! The error envelope every refused request carries, and the one list of its codes (HTTP
//! bodies and WebSocket `error`s share them; `docs/protocol.md`, section 2).

use serde::{Deserialize, Serialize};

/// What kind of error an envelope reports: its `error` field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// `400`: the body is not JSON, or not of the expected shape.
    InvalidJson,
    /// `400`: an episode does not fit the run's spec.
    InvalidEpisode,
    /// `400`: a run's spec is invalid.
    InvalidSpec,
    /// `400`: anything else about the request.
    InvalidRequest,
    /// WebSocket: a malformed or out-of-order message.
    InvalidMessage,
    /// WebSocket: an `end` after a refused step of the episode.
    EpisodeIncomplete,
    /// WebSocket: a `hello` with a protocol this server does not speak.
    UnsupportedProtocol,
    /// `401`: a missing, malformed or unknown token.
    Unauthorized,
    /// `403`: a token without the right to this resource.
    Forbidden,
    /// `404`: no such run, episode, version or route.
    NotFound,
    /// `409`: the input conflicts with what is stored.
    Conflict,
    /// `413`: a body or a list over its limit.
    PayloadTooLarge,
    /// `415`: not `application/json` (an import: not `application/x-ndjson`).
    UnsupportedMediaType,
    /// `429`: too many requests for this token.
    RateLimited,
    /// `503`: the server cannot take the write now.
    Overloaded,
    /// `507`: the database cannot grow.
    StorageFull,
    /// `500`: a bug or an unexpected failure.
    Internal,
}

impl ErrorCode {
    /// Every code, in the order of `docs/protocol.md`.
    pub const ALL: [Self; 17] = [
        Self::InvalidJson,
        Self::InvalidEpisode,
        Self::InvalidSpec,
        Self::InvalidRequest,
        Self::InvalidMessage,
        Self::EpisodeIncomplete,
        Self::UnsupportedProtocol,
        Self::Unauthorized,
        Self::Forbidden,
        Self::NotFound,
        Self::Conflict,
        Self::PayloadTooLarge,
        Self::UnsupportedMediaType,
        Self::RateLimited,
        Self::Overloaded,
        Self::StorageFull,
        Self::Internal,
    ];

    /// The code as the envelope spells it (`invalid_episode`).
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::InvalidJson => "invalid_json",
            Self::InvalidEpisode => "invalid_episode",
            Self::InvalidSpec => "invalid_spec",
            Self::InvalidRequest => "invalid_request",
            Self::InvalidMessage => "invalid_message",
            Self::EpisodeIncomplete => "episode_incomplete",
            Self::UnsupportedProtocol => "unsupported_protocol",
            Self::Unauthorized => "unauthorized",
            Self::Forbidden => "forbidden",
            Self::NotFound => "not_found",
            Self::Conflict => "conflict",
            Self::PayloadTooLarge => "payload_too_large",
            Self::UnsupportedMediaType => "unsupported_media_type",
            Self::RateLimited => "rate_limited",
            Self::Overloaded => "overloaded",
            Self::StorageFull => "storage_full",
            Self::Internal => "internal",
        }
    }

    /// The code an envelope's `error` names; `None` for a code this build does not know (a
    /// newer server's).
    pub fn parse(code: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.as_str() == code)
    }

    /// Whether the code means "try again later" rather than "this data is bad".
    pub const fn is_transient(self) -> bool {
        matches!(
            self,
            Self::Overloaded | Self::StorageFull | Self::Internal | Self::RateLimited
        )
    }
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The JSON error envelope: `{"error": "<code>", "detail": "<what is wrong>", "field": ...}`.
///
/// `error` stays a string on the wire side, so a client reads an envelope with a code newer
/// than its build; [`ErrorBody::code`] gives the [`ErrorCode`] when it is a known one.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorBody {
    /// Machine-readable kind, one of [`ErrorCode`]'s spellings (`invalid_episode`, ...).
    pub error: String,
    /// Human-readable explanation.
    pub detail: String,
    /// The offending input field, dotted, when one is to blame.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub field: Option<String>,
}

impl ErrorBody {
    /// An envelope of `code`.
    pub fn new(code: ErrorCode, detail: impl Into<String>, field: Option<String>) -> Self {
        Self {
            error: code.as_str().to_string(),
            detail: detail.into(),
            field,
        }
    }

    /// The envelope's code, when this build knows it.
    pub fn code(&self) -> Option<ErrorCode> {
        ErrorCode::parse(&self.error)
    }
}

/// Whether an envelope's `error` means "try again later": a known transient code (an unknown
/// one is taken as a refusal of the data).
pub fn is_transient(error: &str) -> bool {
    ErrorCode::parse(error).is_some_and(ErrorCode::is_transient)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_code_is_spelled_as_serde_spells_it_and_parses_back() {
        for code in ErrorCode::ALL {
            let json = serde_json::to_string(&code).unwrap();
            assert_eq!(json, format!("\"{}\"", code.as_str()));
            assert_eq!(ErrorCode::parse(code.as_str()), Some(code));
        }
        assert_eq!(ErrorCode::parse("no_such_code"), None);
    }

    #[test]
    fn the_protocol_documents_every_code_and_no_other() {
        let protocol = include_str!("../../../docs/protocol.md");
        for code in ErrorCode::ALL {
            assert!(
                protocol.contains(&format!("`{code}`")),
                "docs/protocol.md does not document `{code}`"
            );
        }
        // The HTTP table of section 2: `| status | `code` | when |`.
        let documented = protocol
            .lines()
            .filter_map(|l| {
                let mut cells = l.strip_prefix("| ")?.split(" | ");
                cells.next()?.parse::<u16>().ok()?;
                cells.next()
            })
            .filter_map(|cell| cell.strip_prefix('`')?.strip_suffix('`'));
        for code in documented {
            assert!(
                ErrorCode::parse(code).is_some(),
                "`{code}` is not an ErrorCode"
            );
        }
    }

    #[test]
    fn load_and_storage_kinds_are_transient_and_data_kinds_are_not() {
        use ErrorCode::*;
        for code in [Overloaded, StorageFull, Internal, RateLimited] {
            assert!(is_transient(code.as_str()), "{code}");
        }
        for code in [InvalidEpisode, Conflict, NotFound, Forbidden, Unauthorized] {
            assert!(!is_transient(code.as_str()), "{code}");
        }
        assert!(!is_transient("no_such_code"));
    }

    #[test]
    fn an_envelope_without_a_field_omits_it() {
        let body = ErrorBody::new(ErrorCode::NotFound, "no such run", None);
        assert_eq!(body.code(), Some(ErrorCode::NotFound));
        assert_eq!(
            serde_json::to_string(&body).unwrap(),
            r#"{"error":"not_found","detail":"no such run"}"#
        );
    }
}
