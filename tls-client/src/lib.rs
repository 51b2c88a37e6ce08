//! TLS for the Rust clients' connections (`robot-agent`, `qbatch-demo`, `qbatch-server runs`):
//! one rustls client configuration (the ring provider), trusting the platform's root
//! certificates plus the CAs of `--ca-cert`, shared by a client's HTTP and WebSocket
//! connections so both trust the same set; and what tells a certificate the client cannot
//! verify (no retry helps) apart from a server that is away. The crypto provider and the
//! reading of PEM certificate files are the server's too (`--tls-cert`).

use std::error::Error;
use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use rustls::CertificateError;
use rustls::pki_types::CertificateDer;
use rustls::pki_types::pem::PemObject;

/// The client configuration: the platform's roots and the certificates in `ca_cert` (PEM).
pub fn client_config(ca_cert: Option<&Path>) -> anyhow::Result<Arc<rustls::ClientConfig>> {
    let mut roots = rustls::RootCertStore::empty();
    // An unreadable platform store is not fatal: `--ca-cert` may be all a lab needs.
    let platform = rustls_native_certs::load_native_certs();
    for e in &platform.errors {
        tracing::debug!(error = %e, "reading the platform's root certificates");
    }
    roots.add_parsable_certificates(platform.certs);
    if let Some(path) = ca_cert {
        for cert in read_certificates("--ca-cert", path)? {
            roots.add(cert).with_context(|| {
                format!(
                    "--ca-cert {}: a certificate rustls cannot use as a root",
                    path.display()
                )
            })?;
        }
    }
    let config = rustls::ClientConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .context("the TLS protocol versions")?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(Arc::new(config))
}

/// rustls's ring provider. Deprecated since rustls 0.23.48 for lacking post-quantum key
/// exchange; used because the alternative, aws-lc-rs, needs cmake and a long C build.
#[allow(deprecated)]
pub fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// The PEM certificates of the file given to `flag` (`--ca-cert`, `--tls-cert`), at least
/// one; each failure names the flag and the file.
pub fn read_certificates(flag: &str, path: &Path) -> anyhow::Result<Vec<CertificateDer<'static>>> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("{flag} {}: cannot read the file", path.display()))?;
    let certs = CertificateDer::pem_slice_iter(&bytes)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| {
            anyhow::anyhow!("{flag} {}: not a PEM certificate file: {e}", path.display())
        })?;
    if certs.is_empty() {
        anyhow::bail!(
            "{flag} {}: holds no PEM certificate (\"-----BEGIN CERTIFICATE-----\")",
            path.display()
        );
    }
    Ok(certs)
}

/// A TLS failure that retrying cannot mend.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TlsProblem {
    /// The server's certificate cannot be verified: rustls's reason and the fix.
    Certificate {
        /// rustls's reason (`invalid peer certificate: UnknownIssuer`).
        reason: String,
        /// What to do about it.
        fix: &'static str,
    },
    /// The server does not speak TLS (a plain-HTTP port given as `https://`).
    NotTls(String),
}

impl TlsProblem {
    /// The problem behind `error`, searched along its causes (an I/O error's inner error
    /// included); `None` when no TLS failure that retrying cannot mend is among them.
    pub fn of(error: &(dyn Error + 'static)) -> Option<Self> {
        let mut next = Some(error);
        while let Some(e) = next {
            if let Some(tls) = e.downcast_ref::<rustls::Error>() {
                return Self::of_rustls(tls);
            }
            // An I/O error's `source` skips the error it wraps: step into that one instead.
            next = match e.downcast_ref::<std::io::Error>() {
                Some(io) => io.get_ref().map(|inner| inner as &(dyn Error + 'static)),
                None => e.source(),
            };
        }
        None
    }

    fn of_rustls(error: &rustls::Error) -> Option<Self> {
        match error {
            rustls::Error::InvalidCertificate(c) => Some(Self::Certificate {
                reason: error.to_string(),
                fix: fix_for(c),
            }),
            rustls::Error::InvalidMessage(_) => Some(Self::NotTls(error.to_string())),
            _ => None,
        }
    }

    /// The one-line explanation for the server at `base`.
    pub fn explain(&self, base: &str) -> String {
        match self {
            Self::Certificate { reason, fix } => {
                format!("cannot verify the server's TLS certificate for {base} ({reason}): {fix}")
            }
            Self::NotTls(reason) => format!(
                "the server at {base} does not answer in TLS ({reason}): use an http:// URL for a server without --tls-cert"
            ),
        }
    }
}

/// What to do about a certificate the client cannot verify.
fn fix_for(error: &CertificateError) -> &'static str {
    match error {
        CertificateError::NotValidForName | CertificateError::NotValidForNameContext { .. } => {
            "use a --server host name the certificate names, or give the server a certificate for this name"
        }
        CertificateError::Expired
        | CertificateError::ExpiredContext { .. }
        | CertificateError::NotValidYet
        | CertificateError::NotValidYetContext { .. } => {
            "renew the server's certificate (or check this machine's clock)"
        }
        _ => "pass --ca-cert FILE with the CA that signed it",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_certificate_error_inside_io_errors_is_found_and_explained() {
        // As reqwest reports it: an I/O error around tokio-rustls's I/O error around rustls's.
        let handshake = std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            rustls::Error::InvalidCertificate(CertificateError::UnknownIssuer),
        );
        let io = std::io::Error::other(handshake);
        let wrapped = anyhow::Error::new(io).context("sending a request");
        let problem = TlsProblem::of(wrapped.as_ref()).expect("a certificate problem");
        assert_eq!(
            problem.explain("https://127.0.0.1:9"),
            "cannot verify the server's TLS certificate for https://127.0.0.1:9 (invalid peer certificate: UnknownIssuer): pass --ca-cert FILE with the CA that signed it"
        );
    }

    #[test]
    fn network_failures_are_no_tls_problem() {
        let refused = std::io::Error::from(std::io::ErrorKind::ConnectionRefused);
        assert_eq!(TlsProblem::of(&refused), None);
    }

    #[test]
    fn a_bad_ca_file_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.pem");
        let e = client_config(Some(&missing)).unwrap_err().to_string();
        assert!(
            e.contains("missing.pem") && e.contains("cannot read"),
            "{e}"
        );
        let empty = dir.path().join("empty.pem");
        std::fs::write(&empty, "not a certificate\n").unwrap();
        let e = format!("{:#}", client_config(Some(&empty)).unwrap_err());
        assert!(
            e.contains("empty.pem") && e.contains("no PEM certificate"),
            "{e}"
        );
    }

    #[test]
    fn a_ca_file_adds_its_certificates_to_the_roots() {
        let dir = tempfile::tempdir().unwrap();
        let key = rcgen::KeyPair::generate().unwrap();
        let ca = rcgen::CertificateParams::new(Vec::<String>::new())
            .unwrap()
            .self_signed(&key)
            .unwrap();
        let path = dir.path().join("ca.pem");
        std::fs::write(&path, ca.pem()).unwrap();
        assert!(client_config(Some(&path)).is_ok());
    }
}
