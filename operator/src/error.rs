//! Why a request to the server did not give its answer, each said in words that name the fix.

use qbatch_core::wire::ErrorBody;

/// A request that failed, before or after reaching the server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// `--server` is not an `http://` or `https://` URL.
    #[error("--server (or QBATCH_SERVER) must be an http:// or https:// URL, got {0:?}")]
    BadServer(String),
    /// The `--ca-cert` file cannot be read or holds no PEM certificate: what is wrong,
    /// naming the file.
    #[error("{0}")]
    CaCert(String),
    /// The server's certificate cannot be verified, or the server does not speak TLS: the
    /// reason and the fix ([`qbatch_tls_client::TlsProblem::explain`]).
    #[error("{0}")]
    Tls(String),
    /// An admin command without the admin token.
    #[error("this command needs the admin token: set QBATCH_ADMIN_TOKEN (or pass --admin-token)")]
    NoAdminToken,
    /// Nothing answered at the server's address.
    #[error(
        "cannot reach the server at {url}: {cause}; is it running there? name it with --server URL or QBATCH_SERVER"
    )]
    Unreachable {
        /// The server's URL.
        url: String,
        /// The innermost cause (e.g. "Connection refused").
        cause: String,
    },
    /// The connection was made but the exchange failed (a timeout, a reset).
    #[error("the request to {url} failed: {cause}")]
    Failed {
        /// The request's URL.
        url: String,
        /// The innermost cause.
        cause: String,
    },
    /// The server refused the request with its error envelope.
    #[error("the server refused the request ({status} {}): {}{hint}", body.error, body.detail)]
    Refused {
        /// The HTTP status.
        status: u16,
        /// The server's envelope.
        body: ErrorBody,
        /// What to check, after the server's words (empty when nothing more is known).
        hint: &'static str,
    },
    /// The server answered something that is not the expected JSON.
    #[error("the server's answer ({status}) is not what this command expects: {detail}")]
    BadAnswer {
        /// The HTTP status.
        status: u16,
        /// What was wrong with it.
        detail: String,
    },
}

/// The hint after a refusal: a token problem names where the token comes from.
pub fn hint(status: u16, sent_token: bool) -> &'static str {
    match (status, sent_token) {
        (401 | 403, true) => "; check the admin token (QBATCH_ADMIN_TOKEN or --admin-token)",
        (401 | 403, false) => {
            "; this server needs the admin token for it: set QBATCH_ADMIN_TOKEN (or pass --admin-token)"
        }
        _ => "",
    }
}

/// The innermost cause of an error, which says what happened (a connection refused, a name
/// not found) where the outer ones only say that a request failed.
pub fn innermost(error: &(dyn std::error::Error + 'static)) -> String {
    let mut inner = error;
    while let Some(source) = inner.source() {
        inner = source;
    }
    inner.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refusal_reads_as_one_line_with_the_servers_code_and_words() {
        let e = ClientError::Refused {
            status: 400,
            body: ErrorBody {
                error: "invalid_spec".into(),
                detail: "loopz: unknown field".into(),
                field: Some("loopz".into()),
            },
            hint: hint(400, true),
        };
        assert_eq!(
            e.to_string(),
            "the server refused the request (400 invalid_spec): loopz: unknown field"
        );
    }

    #[test]
    fn a_token_refusal_names_where_the_token_comes_from() {
        assert!(hint(401, true).contains("QBATCH_ADMIN_TOKEN"));
        assert!(hint(403, false).contains("set QBATCH_ADMIN_TOKEN"));
        assert_eq!(hint(404, true), "");
    }

    #[test]
    fn the_innermost_cause_is_the_last_source() {
        let io = std::io::Error::new(std::io::ErrorKind::ConnectionRefused, "Connection refused");
        let outer = anyhow::Error::new(io).context("error sending request");
        assert_eq!(innermost(outer.as_ref()), "Connection refused");
    }
}
