//! The one error type of the API and its JSON envelope.
//!
//! Every error a client sees is `{"error": "<code>", "detail": "<what is wrong>"}`, plus
//! `"field"` when one input field is to blame (dotted path, e.g. `episodes[0].states[3][1]`).
//! Policy (written out in `docs/protocol.md`, section "Errors"):
//! - 4xx errors say what the client can fix; they are not logged above `debug`.
//! - 5xx errors never carry internals: the cause is logged once, here, and the client gets a
//!   generic detail.
//! - Load and space refusals (`503`, `507`) and rate limits (`429`) carry `Retry-After`.

use std::time::Duration;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{FromRequest, Request};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde::de::DeserializeOwned;

use qbatch_core::FieldError;

/// An API error; each variant has one status code.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// `400`: the input is malformed or invalid. `code` is the envelope's `error`.
    #[error("{detail}")]
    Invalid {
        /// Machine-readable kind: `invalid_json`, `invalid_episode`, `invalid_spec`, `invalid_request`.
        code: ErrorCode,
        /// The offending field, when one is to blame.
        field: Option<String>,
        /// What is wrong.
        detail: String,
    },
    /// `401`: no token, a malformed one, or one that is not known.
    #[error("{0}")]
    Unauthorized(String),
    /// `403`: a known token without the right to this resource.
    #[error("{0}")]
    Forbidden(String),
    /// `404`: no such run, episode or policy version.
    #[error("{0}")]
    NotFound(String),
    /// `409`: the id exists with different content.
    #[error("{detail}")]
    Conflict {
        /// The offending field.
        field: Option<String>,
        /// What conflicts.
        detail: String,
    },
    /// `413`: the body is over the size limit, or too many items.
    #[error("{0}")]
    TooLarge(String),
    /// `415`: not `application/json` (an import: not `application/x-ndjson`).
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// `429`: the token sent too many requests.
    #[error("too many requests for this token")]
    RateLimited(Duration),
    /// `503`: the write queue is full or the server is shutting down.
    #[error("{0}")]
    Overloaded(String, Duration),
    /// `507`: the database cannot grow.
    #[error("the store is full")]
    StorageFull(Duration),
    /// `500`: a bug or an unexpected failure; logged, never shown.
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

/// The JSON error envelope and its codes, defined with the other wire types.
pub use qbatch_core::wire::{ErrorBody, ErrorCode};

impl ApiError {
    /// A `400` of `code` that blames one field: the envelope's `field`, and the error as its
    /// detail (`field: message`).
    pub fn field(code: ErrorCode, error: FieldError) -> Self {
        Self::Invalid {
            code,
            detail: error.to_string(),
            field: Some(error.field),
        }
    }

    /// This error, of the input `name` (`line 7`) inside a larger body: a field it blames
    /// is placed inside `name`, and its detail starts with `name`.
    pub fn on_line(self, name: &str) -> Self {
        match self {
            Self::Invalid {
                code,
                field,
                detail,
            } => Self::Invalid {
                code,
                field: Some(field.map_or(name.to_string(), |f| format!("{name}.{f}"))),
                detail: format!("{name}: {detail}"),
            },
            other => other,
        }
    }

    /// A `400 invalid_request` with no single field to blame.
    pub fn bad_request(detail: impl Into<String>) -> Self {
        Self::Invalid {
            code: ErrorCode::InvalidRequest,
            field: None,
            detail: detail.into(),
        }
    }

    /// The status code of this error.
    pub fn status(&self) -> StatusCode {
        match self {
            Self::Invalid { .. } => StatusCode::BAD_REQUEST,
            Self::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            Self::Forbidden(_) => StatusCode::FORBIDDEN,
            Self::NotFound(_) => StatusCode::NOT_FOUND,
            Self::Conflict { .. } => StatusCode::CONFLICT,
            Self::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            Self::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Self::RateLimited(_) => StatusCode::TOO_MANY_REQUESTS,
            Self::Overloaded(..) => StatusCode::SERVICE_UNAVAILABLE,
            Self::StorageFull(_) => StatusCode::INSUFFICIENT_STORAGE,
            Self::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The envelope's `error` code.
    pub fn code(&self) -> ErrorCode {
        match self {
            Self::Invalid { code, .. } => *code,
            Self::Unauthorized(_) => ErrorCode::Unauthorized,
            Self::Forbidden(_) => ErrorCode::Forbidden,
            Self::NotFound(_) => ErrorCode::NotFound,
            Self::Conflict { .. } => ErrorCode::Conflict,
            Self::TooLarge(_) => ErrorCode::PayloadTooLarge,
            Self::UnsupportedMediaType(_) => ErrorCode::UnsupportedMediaType,
            Self::RateLimited(_) => ErrorCode::RateLimited,
            Self::Overloaded(..) => ErrorCode::Overloaded,
            Self::StorageFull(_) => ErrorCode::StorageFull,
            Self::Internal(_) => ErrorCode::Internal,
        }
    }

    /// The envelope, as the client sees it (internals replaced by a generic detail).
    pub fn body(&self) -> ErrorBody {
        let (detail, field) = match self {
            Self::Internal(_) => ("internal server error".to_string(), None),
            Self::Invalid { field, .. } | Self::Conflict { field, .. } => {
                (self.to_string(), field.clone())
            }
            _ => (self.to_string(), None),
        };
        ErrorBody::new(self.code(), detail, field)
    }

    fn retry_after(&self) -> Option<Duration> {
        match self {
            Self::RateLimited(d) | Self::Overloaded(_, d) | Self::StorageFull(d) => Some(*d),
            _ => None,
        }
    }
}

impl ApiError {
    /// An unexpected failure that is the database being unreachable (a PostgreSQL restart)
    /// becomes a `503` the client can retry.
    fn unreachable_as_unavailable(self) -> Self {
        let Self::Internal(e) = &self else {
            return self;
        };
        let lost = e
            .chain()
            .filter_map(|c| c.downcast_ref::<sqlx::Error>())
            .any(crate::db::postgres::connection_lost);
        if lost {
            tracing::warn!(error = %e, "the database is unreachable");
            Self::Overloaded(
                "the database is unreachable; retry".into(),
                Duration::from_secs(1),
            )
        } else {
            self
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let this = self.unreachable_as_unavailable();
        if let Self::Internal(e) = &this {
            tracing::error!(error = ?e, "request failed");
        } else {
            tracing::debug!(status = %this.status(), error = %this, "request refused");
        }
        let mut response = (this.status(), axum::Json(this.body())).into_response();
        if let Some(d) = this.retry_after() {
            let secs = d.as_secs().max(1).to_string();
            if let Ok(v) = HeaderValue::from_str(&secs) {
                response.headers_mut().insert(header::RETRY_AFTER, v);
            }
        }
        response
    }
}

/// A JSON body extractor whose rejection is the [`ApiError`] envelope, so malformed JSON,
/// a wrong content type or an oversized body get the same error shape as everything else.
///
/// The body is parsed with plain `serde_json` first. Only a body that fails is parsed again
/// through `axum::Json`, whose path tracking names the offending field in the error but costs
/// about a third of the parse time of an episode upload.
#[derive(Debug, Clone, Copy, Default)]
pub struct ApiJson<T>(pub T);

impl<S, T> FromRequest<S> for ApiJson<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        if !has_json_content_type(req.headers()) {
            return Err(ApiError::UnsupportedMediaType(
                "expected Content-Type: application/json".into(),
            ));
        }
        let bytes = Bytes::from_request(req, state)
            .await
            .map_err(from_bytes_rejection)?;
        parse_json(&bytes).map(Self)
    }
}

/// Parses a JSON request body as [`ApiJson`] does: plain `serde_json`, and on failure again
/// with path tracking, for an error that names the field.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    if let Ok(value) = serde_json::from_slice(bytes) {
        return Ok(value);
    }
    let mut input = serde_json::Deserializer::from_slice(bytes);
    let value = serde_path_to_error::deserialize(&mut input).map_err(invalid_json)?;
    input.end().map_err(|e| ApiError::Invalid {
        code: ErrorCode::InvalidJson,
        field: None,
        detail: e.to_string(),
    })?;
    Ok(value)
}

/// `application/json` or an `application/*+json` type, as `axum::Json` accepts.
fn has_json_content_type(headers: &HeaderMap) -> bool {
    let Some(value) = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
    else {
        return false;
    };
    let essence = value.split(';').next().unwrap_or("").trim();
    let Some((kind, subtype)) = essence.split_once('/') else {
        return false;
    };
    kind.eq_ignore_ascii_case("application")
        && (subtype.eq_ignore_ascii_case("json") || subtype.to_ascii_lowercase().ends_with("+json"))
}

fn from_bytes_rejection(rejection: BytesRejection) -> ApiError {
    if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
        return ApiError::TooLarge("the request body is over the size limit".into());
    }
    ApiError::Invalid {
        code: ErrorCode::InvalidJson,
        field: None,
        detail: rejection.body_text(),
    }
}

impl<T: Serialize> IntoResponse for ApiJson<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}

/// A body that is not the expected JSON: a wrong type or a missing field names its field (the
/// path serde reached), a syntax error does not.
fn invalid_json(error: serde_path_to_error::Error<serde_json::Error>) -> ApiError {
    let field = (error.inner().classify() == serde_json::error::Category::Data)
        .then(|| error.path().to_string())
        .filter(|path| path != ".");
    ApiError::Invalid {
        code: ErrorCode::InvalidJson,
        field,
        detail: error.to_string(),
    }
}

/// An extractor over axum's `$inner` whose rejection is the envelope (`400 invalid_request`).
macro_rules! enveloped_extractor {
    ($(#[$doc:meta])* $name:ident, $inner:ident, $($bound:tt)+) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, Default)]
        pub struct $name<T>(pub T);

        impl<S, T> axum::extract::FromRequestParts<S> for $name<T>
        where
            T: $($bound)+,
            S: Send + Sync,
        {
            type Rejection = ApiError;

            async fn from_request_parts(
                parts: &mut axum::http::request::Parts,
                state: &S,
            ) -> Result<Self, Self::Rejection> {
                axum::extract::$inner::<T>::from_request_parts(parts, state)
                    .await
                    .map(|axum::extract::$inner(v)| Self(v))
                    .map_err(|r| ApiError::bad_request(r.body_text()))
            }
        }
    };
}

enveloped_extractor!(
    /// A path extractor whose rejection is the envelope (`400 invalid_request`).
    ApiPath,
    Path,
    serde::de::DeserializeOwned + Send
);
enveloped_extractor!(
    /// A query-string extractor whose rejection is the envelope (`400 invalid_request`).
    ApiQuery,
    Query,
    serde::de::DeserializeOwned
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wrong_value_names_its_field_and_a_syntax_error_none() {
        #[derive(Debug, serde::Deserialize)]
        struct Upload {
            episodes: Vec<Vec<u32>>,
        }
        let fine = parse_json::<Upload>(br#"{"episodes": [[1, 2]]}"#).unwrap();
        assert_eq!(fine.episodes, [[1, 2]]);
        let ApiError::Invalid {
            code,
            field,
            detail,
        } = parse_json::<Upload>(br#"{"episodes": [[1, -1]]}"#).unwrap_err()
        else {
            panic!("not a 400");
        };
        assert_eq!(code, ErrorCode::InvalidJson);
        assert_eq!(field.as_deref(), Some("episodes[0][1]"));
        assert!(
            detail.starts_with("episodes[0][1]: invalid value"),
            "{detail}"
        );
        let syntax = parse_json::<Upload>(br#"{"episodes": [[1, 2]"#).unwrap_err();
        assert_eq!(syntax.body().field, None);
        assert_eq!(parse_json::<Upload>(b"{}").unwrap_err().body().field, None);
        assert!(parse_json::<Upload>(br#"{"episodes": []} x"#).is_err());
    }

    #[test]
    fn json_content_types_are_told_from_others() {
        let with = |value: &str| {
            let mut headers = HeaderMap::new();
            headers.insert(header::CONTENT_TYPE, HeaderValue::from_str(value).unwrap());
            has_json_content_type(&headers)
        };
        assert!(with("application/json"));
        assert!(with("Application/JSON; charset=utf-8"));
        assert!(with("application/problem+json"));
        assert!(!with("text/json"));
        assert!(!with("application/jsonp"));
        assert!(!with("text/plain"));
        assert!(!has_json_content_type(&HeaderMap::new()));
    }

    #[test]
    fn internal_errors_never_show_their_cause() {
        let e = ApiError::Internal(anyhow::anyhow!("secret path /var/db"));
        let body = e.body();
        assert_eq!(body.error, "internal");
        assert!(!body.detail.contains("secret"));
    }
}
