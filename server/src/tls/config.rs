//! The server's certificate and key: the `--tls-cert` / `--tls-key` flags (both or neither),
//! and the rustls configuration built from their PEM files, with one-line errors naming the
//! file and what is wrong with it.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use rustls::pki_types::PrivateKeyDer;
use rustls::pki_types::pem::PemObject;

/// The TLS flags, shared by `qbatch-server` and the demo.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct TlsFlags {
    /// Serve HTTPS (and WSS) with this certificate chain (PEM, the server's certificate first);
    /// needs --tls-key.
    #[arg(long, env = "QBATCH_TLS_CERT", value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM: PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "QBATCH_TLS_KEY", value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
}

impl TlsFlags {
    /// The files to serve TLS with, `None` for plain HTTP; one flag without the other is refused.
    pub fn files(&self) -> anyhow::Result<Option<TlsFiles>> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Ok(Some(TlsFiles {
                cert: cert.clone(),
                key: key.clone(),
            })),
            (None, None) => Ok(None),
            (Some(_), None) => {
                anyhow::bail!("--tls-cert needs --tls-key: the certificate's private key (PEM)")
            }
            (None, Some(_)) => {
                anyhow::bail!("--tls-key needs --tls-cert: the certificate chain (PEM)")
            }
        }
    }
}

/// A certificate chain and its private key, as PEM files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TlsFiles {
    /// The certificate chain, the server's own certificate first.
    pub cert: PathBuf,
    /// The private key of the first certificate.
    pub key: PathBuf,
}

impl TlsFiles {
    /// Reads both files and builds the server's TLS configuration (HTTP/1.1, which carries the
    /// WebSocket upgrade).
    pub fn load(&self) -> anyhow::Result<Arc<rustls::ServerConfig>> {
        let certs = qbatch_tls_client::read_certificates("--tls-cert", &self.cert)?;
        let key = std::fs::read(&self.key)
            .with_context(|| format!("--tls-key {}: cannot read the file", self.key.display()))?;
        let key = PrivateKeyDer::from_pem_slice(&key).map_err(|e| {
            anyhow::anyhow!(
                "--tls-key {}: holds no PEM private key (PKCS#8, PKCS#1 or SEC1): {e}",
                self.key.display()
            )
        })?;
        let mut config = rustls::ServerConfig::builder_with_provider(qbatch_tls_client::provider())
            .with_safe_default_protocol_versions()
            .context("the TLS protocol versions")?
            .with_no_client_auth()
            .with_single_cert(certs, key)
            .map_err(|e| {
                anyhow::anyhow!(
                    "--tls-key {} does not fit the certificate of --tls-cert {}: {e}",
                    self.key.display(),
                    self.cert.display()
                )
            })?;
        config.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(Arc::new(config))
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    /// A self-signed certificate for 127.0.0.1 and its key, written to `dir`.
    fn write_pair(dir: &Path, name: &str) -> TlsFiles {
        let key = rcgen::KeyPair::generate().unwrap();
        let cert = rcgen::CertificateParams::new(vec!["127.0.0.1".into()])
            .unwrap()
            .self_signed(&key)
            .unwrap();
        let files = TlsFiles {
            cert: dir.join(format!("{name}.crt")),
            key: dir.join(format!("{name}.key")),
        };
        std::fs::write(&files.cert, cert.pem()).unwrap();
        std::fs::write(&files.key, key.serialize_pem()).unwrap();
        files
    }

    fn error(files: &TlsFiles) -> String {
        format!("{:#}", files.load().unwrap_err())
    }

    #[test]
    fn a_certificate_and_its_key_load() {
        let dir = tempfile::tempdir().unwrap();
        let config = write_pair(dir.path(), "a").load().unwrap();
        assert_eq!(config.alpn_protocols, vec![b"http/1.1".to_vec()]);
    }

    #[test]
    fn one_flag_without_the_other_is_refused() {
        let only_cert = TlsFlags {
            tls_cert: Some("c.pem".into()),
            tls_key: None,
        };
        assert!(
            only_cert
                .files()
                .unwrap_err()
                .to_string()
                .contains("--tls-key")
        );
        let only_key = TlsFlags {
            tls_cert: None,
            tls_key: Some("k.pem".into()),
        };
        assert!(
            only_key
                .files()
                .unwrap_err()
                .to_string()
                .contains("--tls-cert")
        );
        assert_eq!(TlsFlags::default().files().unwrap(), None);
    }

    #[test]
    fn bad_files_are_refused_naming_the_file_and_the_fault() {
        let dir = tempfile::tempdir().unwrap();
        let a = write_pair(dir.path(), "a");
        let b = write_pair(dir.path(), "b");
        let missing = TlsFiles {
            cert: dir.path().join("none.crt"),
            ..a.clone()
        };
        let e = error(&missing);
        assert!(
            e.contains("--tls-cert") && e.contains("none.crt") && e.contains("cannot read"),
            "{e}"
        );
        let swapped = TlsFiles {
            cert: a.key.clone(),
            key: a.cert.clone(),
        };
        let e = error(&swapped);
        assert!(
            e.contains("a.key") && e.contains("no PEM certificate"),
            "{e}"
        );
        let no_key = TlsFiles {
            key: a.cert.clone(),
            ..a.clone()
        };
        let e = error(&no_key);
        assert!(
            e.contains("--tls-key") && e.contains("no PEM private key"),
            "{e}"
        );
        let mismatched = TlsFiles {
            key: b.key.clone(),
            ..a.clone()
        };
        let e = error(&mismatched);
        assert!(e.contains("b.key") && e.contains("does not fit"), "{e}");
        assert!(!e.contains('\n'), "one line: {e}");
    }
}
