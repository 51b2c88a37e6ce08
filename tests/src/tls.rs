//! Throwaway certificates for the TLS tests: a CA and a server certificate it signs for
//! 127.0.0.1 and localhost, as PEM files, and a client configuration that trusts the CA.

use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A test CA and the server certificate it signed, written to a directory.
#[derive(Clone, Debug)]
pub struct TestPki {
    /// The CA's certificate: what `--ca-cert` takes.
    pub ca: PathBuf,
    /// The server's certificate (`--tls-cert`), valid for 127.0.0.1 and localhost.
    pub cert: PathBuf,
    /// The server certificate's private key (`--tls-key`).
    pub key: PathBuf,
}

impl TestPki {
    /// A fresh CA named `name` and a server certificate, written to `dir` as `NAME-ca.pem`,
    /// `NAME-server.pem` and `NAME-server.key`.
    pub fn new(dir: &Path, name: &str) -> Self {
        let ca_key = rcgen::KeyPair::generate().expect("a CA key");
        let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).expect("CA params");
        ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
        ca_params
            .distinguished_name
            .push(rcgen::DnType::CommonName, format!("{name} test CA"));
        let ca = rcgen::CertifiedIssuer::self_signed(ca_params, ca_key).expect("a CA certificate");
        let server_key = rcgen::KeyPair::generate().expect("a server key");
        let server = rcgen::CertificateParams::new(vec!["127.0.0.1".into(), "localhost".into()])
            .expect("server params")
            .signed_by(&server_key, &ca)
            .expect("a server certificate");
        let pki = Self {
            ca: dir.join(format!("{name}-ca.pem")),
            cert: dir.join(format!("{name}-server.pem")),
            key: dir.join(format!("{name}-server.key")),
        };
        std::fs::write(&pki.ca, ca.pem()).expect("writing the CA");
        std::fs::write(&pki.cert, server.pem()).expect("writing the certificate");
        std::fs::write(&pki.key, server_key.serialize_pem()).expect("writing the key");
        pki
    }

    /// The server's command-line arguments for this certificate.
    pub fn server_args(&self) -> Vec<String> {
        vec![
            "--tls-cert".into(),
            self.cert.display().to_string(),
            "--tls-key".into(),
            self.key.display().to_string(),
        ]
    }

    /// A client configuration that trusts this CA only (ring, as the binaries; deprecated in
    /// rustls for lacking post-quantum key exchange).
    #[allow(deprecated)]
    pub fn client_config(&self) -> Arc<rustls::ClientConfig> {
        use rustls::pki_types::{CertificateDer, pem::PemObject};
        let mut roots = rustls::RootCertStore::empty();
        roots
            .add(CertificateDer::from_pem_file(&self.ca).expect("the CA's PEM"))
            .expect("the CA as a root");
        let config = rustls::ClientConfig::builder_with_provider(Arc::new(
            rustls::crypto::ring::default_provider(),
        ))
        .with_safe_default_protocol_versions()
        .expect("the default protocol versions")
        .with_root_certificates(roots)
        .with_no_client_auth();
        Arc::new(config)
    }
}
