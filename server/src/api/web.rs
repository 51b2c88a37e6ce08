//! The dashboard's static files: embedded in the binary at build time (so a copied or installed
//! `qbatch-server` serves its dashboard from anywhere), or read from `--web-dir` when one is
//! given (to edit the dashboard without rebuilding).
//!
//! - `GET /` and `GET /index.html`: the page; every file is sent with its content type and an
//!   `ETag`, and `Cache-Control: no-cache`, so a browser revalidates (a `304` when unchanged)
//!   instead of mixing an old script with a new page after an upgrade: the file names carry no
//!   version.
//! - A path with a file extension that is not a dashboard file (`/nope.css`): `404`.
//! - Any other path (`/runs/ID`): a redirect to the dashboard's own route for it (`/#/runs/ID`),
//!   since the dashboard routes in the URL's fragment.
//!
//! Every answer carries the dashboard's security headers ([`SECURITY_HEADERS`]): scripts,
//! styles and requests only from this server, no framing, no sniffing, no referrer (the admin
//! token lives in the page's session storage).

use std::borrow::Cow;
use std::path::{Component, Path};

use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, Uri, header};
use axum::response::{IntoResponse, Redirect, Response};
use sha2::{Digest, Sha256};

use crate::state::AppState;

/// The files of `web/`, compiled into the binary (also in debug builds: `debug-embed`).
#[derive(rust_embed::Embed)]
#[folder = "../web/"]
#[exclude = "*.md"]
// The vendored licence stays out: uPlot.esm.js carries its copyright and MIT notice.
#[exclude = "vendor/uplot/LICENSE"]
struct Embedded;

/// The Content-Security-Policy of every dashboard response: only this server's own scripts,
/// styles, images and API, no inline code, no plugins, no framing.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; \
    style-src 'self'; img-src 'self' data:; font-src 'self'; connect-src 'self'; \
    base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// The headers sent with every dashboard response.
pub const SECURITY_HEADERS: [(&str, &str); 4] = [
    ("content-security-policy", CONTENT_SECURITY_POLICY),
    ("x-content-type-options", "nosniff"),
    ("referrer-policy", "no-referrer"),
    ("x-frame-options", "DENY"),
];

/// One dashboard file ready to send.
struct Asset {
    bytes: Cow<'static, [u8]>,
    content_type: String,
    etag: String,
}

/// The names of the embedded files (`index.html`, `js/app.js`, ...), for tests and checks.
pub fn embedded_files() -> Vec<String> {
    Embedded::iter().map(Cow::into_owned).collect()
}

/// The router's fallback: serves the dashboard's files (see the module docs).
pub async fn serve(
    State(state): State<AppState>,
    method: Method,
    uri: Uri,
    request_headers: HeaderMap,
) -> Response {
    let mut response = if method != Method::GET && method != Method::HEAD {
        (
            StatusCode::METHOD_NOT_ALLOWED,
            "the dashboard is read with GET\n",
        )
            .into_response()
    } else {
        let path = uri.path().trim_start_matches('/');
        let name = if path.is_empty() { "index.html" } else { path };
        match load(state.settings.web_dir.as_deref(), name).await {
            Some(asset) => send(asset, &request_headers),
            None if has_extension(name) => (
                StatusCode::NOT_FOUND,
                format!("no dashboard file /{name}\n"),
            )
                .into_response(),
            None => {
                let query = uri.query().map(|q| format!("?{q}")).unwrap_or_default();
                Redirect::to(&format!("/#/{path}{query}")).into_response()
            }
        }
    };
    let headers = response.headers_mut();
    for (name, value) in SECURITY_HEADERS {
        headers.insert(name, HeaderValue::from_static(value));
    }
    response
}

/// Whether the last path segment names a file (`style.css`, not `runs`).
fn has_extension(path: &str) -> bool {
    path.rsplit('/').next().is_some_and(|s| s.contains('.'))
}

/// `200` with the file, or `304` when the client's `If-None-Match` already names it.
fn send(asset: Asset, request_headers: &HeaderMap) -> Response {
    let etag = HeaderValue::from_str(&asset.etag).expect("a quoted hex digest is a header value");
    let cached = request_headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|tag| tag.trim() == asset.etag || tag.trim() == "*");
    let common = [
        (header::ETAG, etag),
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
    ];
    if cached {
        return (StatusCode::NOT_MODIFIED, common).into_response();
    }
    let content_type =
        HeaderValue::from_str(&asset.content_type).expect("a MIME type is a header value");
    (common, [(header::CONTENT_TYPE, content_type)], asset.bytes).into_response()
}

/// The file `name` (a relative path with `/`), from `web_dir` when given, else embedded.
async fn load(web_dir: Option<&Path>, name: &str) -> Option<Asset> {
    let Some(dir) = web_dir else {
        let file = Embedded::get(name)?;
        return Some(Asset {
            content_type: with_charset(file.metadata.mimetype()),
            etag: format!("\"{}\"", hex::encode(file.metadata.sha256_hash())),
            bytes: file.data,
        });
    };
    // Only plain names below the folder: no `..`, no absolute paths, no hidden files.
    let relative = Path::new(name);
    let plain = relative.components().all(|c| match c {
        Component::Normal(part) => !part.to_string_lossy().starts_with('.'),
        _ => false,
    });
    if !plain || name.contains('\\') {
        return None;
    }
    let bytes = tokio::fs::read(dir.join(relative)).await.ok()?;
    Some(Asset {
        content_type: with_charset(
            mime_guess::from_path(relative)
                .first_or_octet_stream()
                .as_ref(),
        ),
        etag: format!("\"{}\"", hex::encode(Sha256::digest(&bytes))),
        bytes: Cow::Owned(bytes),
    })
}

/// The content type to send: text types are UTF-8.
fn with_charset(mime: &str) -> String {
    let textual =
        mime.starts_with("text/") || mime.ends_with("javascript") || mime.ends_with("+xml");
    if textual && !mime.contains("charset") {
        format!("{mime}; charset=utf-8")
    } else {
        mime.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_dashboard_file_is_embedded_with_a_content_type() {
        let files = embedded_files();
        for needed in [
            "index.html",
            "style.css",
            "favicon.svg",
            "js/app.js",
            "vendor/uplot/uPlot.esm.js",
        ] {
            assert!(
                files.iter().any(|f| f == needed),
                "{needed} is embedded: {files:?}"
            );
        }
        assert!(
            !files.iter().any(|f| f.ends_with(".md")),
            "no docs: {files:?}"
        );
        let js = Embedded::get("js/app.js").unwrap();
        assert_eq!(
            with_charset(js.metadata.mimetype()),
            "text/javascript; charset=utf-8"
        );
    }

    #[tokio::test]
    async fn a_web_dir_serves_its_own_files_and_nothing_outside_it() {
        let dir = tempfile::tempdir().unwrap();
        let web = dir.path().join("web");
        std::fs::create_dir_all(web.join("js")).unwrap();
        std::fs::write(web.join("index.html"), "<p>edited</p>").unwrap();
        std::fs::write(web.join("js/x.js"), "export {}").unwrap();
        std::fs::write(web.join(".hidden.css"), "").unwrap();
        std::fs::write(dir.path().join("secret.txt"), "no").unwrap();
        let index = load(Some(&web), "index.html").await.unwrap();
        assert_eq!(index.bytes.as_ref(), b"<p>edited</p>");
        assert_eq!(index.content_type, "text/html; charset=utf-8");
        let js = load(Some(&web), "js/x.js").await.unwrap();
        assert_eq!(js.content_type, "text/javascript; charset=utf-8");
        assert_eq!(
            js.etag,
            format!("\"{}\"", hex::encode(Sha256::digest(b"export {}")))
        );
        for outside in [
            "../secret.txt",
            "/etc/passwd",
            ".hidden.css",
            "js/../../secret.txt",
            "js\\x.js",
        ] {
            assert!(
                load(Some(&web), outside).await.is_none(),
                "{outside} is not served"
            );
        }
        assert!(
            load(None, "index.html").await.is_some(),
            "embedded without a web dir"
        );
    }

    #[test]
    fn only_names_with_an_extension_are_files() {
        assert!(has_extension("nope.css"));
        assert!(has_extension("js/nope.js"));
        assert!(!has_extension("runs/abc"));
        assert!(!has_extension("compare"));
    }
}
