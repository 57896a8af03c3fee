//! Test-only certificates, made at test time with rcgen (ring): a certificate authority and a
//! server certificate for `localhost` and `127.0.0.1` signed by it, as a clinic with its own
//! CA would have. Written as PEM files into a temporary directory; no key is committed.
//! Included by server/tests/tls.rs and by the agent's TLS tests (one definition).
#![allow(clippy::unwrap_used, clippy::expect_used, dead_code)]

use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

/// One CA and one server certificate issued by it, on disk.
pub struct TestPki {
    /// The CA certificate (what a clinic hands out for `--ca-cert`).
    pub ca_cert: PathBuf,
    /// The CA certificate, PEM text.
    pub ca_pem: String,
    /// The server's certificate chain (leaf, then the CA), for `--tls-cert`.
    pub server_cert: PathBuf,
    /// The server's private key (PKCS#8 PEM), for `--tls-key`.
    pub server_key: PathBuf,
}

/// Makes `NAME-ca.pem`, `NAME-cert.pem` and `NAME-key.pem` in `dir`.
pub fn make(dir: &Path, name: &str) -> TestPki {
    let ca_key = KeyPair::generate().unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params
        .distinguished_name
        .push(DnType::CommonName, format!("{name} test CA"));
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let ca_cert = ca_params.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca_params, ca_key);

    let server_key = KeyPair::generate().unwrap();
    let mut params =
        CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
    params
        .distinguished_name
        .push(DnType::CommonName, "localhost");
    params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
    let server_cert = params.signed_by(&server_key, &issuer).unwrap();

    let pki = TestPki {
        ca_cert: dir.join(format!("{name}-ca.pem")),
        ca_pem: ca_cert.pem(),
        server_cert: dir.join(format!("{name}-cert.pem")),
        server_key: dir.join(format!("{name}-key.pem")),
    };
    std::fs::write(&pki.ca_cert, &pki.ca_pem).unwrap();
    std::fs::write(
        &pki.server_cert,
        format!("{}{}", server_cert.pem(), ca_cert.pem()),
    )
    .unwrap();
    std::fs::write(&pki.server_key, server_key.serialize_pem()).unwrap();
    pki
}
