//! TLS for the agent's two connections to the server: `pair` (HTTPS, ureq) and the ingest
//! WebSocket (WSS, tokio-tungstenite). Both use one rustls with the *ring* provider and the
//! same trust decision:
//!
//! - By default the server's certificate must chain to a root this computer trusts: the
//!   operating system's own store (rustls-native-certs: Windows and macOS keychains,
//!   `/etc/ssl/certs` on Linux). Not a list compiled into the agent (webpki-roots): the agent
//!   stays installed on a patient's laptop for months or years without updates, while the
//!   system store is kept current by the OS and includes authorities the clinic's IT may
//!   have installed.
//! - With `telearm-agent pair --ca-cert FILE` only the certificate authorities in FILE are
//!   trusted for that server (as `curl --cacert` does): for a clinic with its own internal
//!   CA or a self-signed server. `pair` stores the PEM text in `agent.json`; `run` passes it
//!   to the uploader in [`crate::upload::UploadTarget::ca_cert_pem`], so it works without
//!   the original file.
//!
//! Errors about the server's certificate are turned into advice by [`explain`].

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use rustls::ClientConfig;
use rustls::pki_types::CertificateDer;
use rustls::pki_types::pem::PemObject;

/// What to tell a patient whose server certificate is not trusted.
const ASK_FOR_CA: &str = "if the clinic uses its own certificate authority, ask it for the CA \
     certificate file and pair again with `telearm-agent pair --ca-cert FILE`";

/// Why a trust setting cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TlsSetupError {
    #[error(
        "the CA certificate holds no certificate (no -----BEGIN CERTIFICATE----- block): ask \
         the clinic for its CA certificate file (.pem or .crt), not a key"
    )]
    NoCertificate,
    #[error("the CA certificate is not valid PEM ({0}): ask the clinic for the file again")]
    BadPem(String),
    #[error(
        "the CA certificate cannot be used as a trust anchor ({0}): ask the clinic for the file again"
    )]
    BadAnchor(String),
    #[error(
        "this computer has no trusted certificate authorities ({0}): install the system's CA \
         certificates (Debian/Ubuntu: the ca-certificates package), or {ASK_FOR_CA}"
    )]
    NoSystemRoots(String),
}

/// The certificates of a `--ca-cert` PEM text (at least one).
pub fn parse_ca_pem(pem: &str) -> Result<Vec<CertificateDer<'static>>, TlsSetupError> {
    let certs = CertificateDer::pem_slice_iter(pem.as_bytes())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| TlsSetupError::BadPem(e.to_string()))?;
    if certs.is_empty() {
        return Err(TlsSetupError::NoCertificate);
    }
    Ok(certs)
}

/// rustls' *ring* provider, not aws-lc-rs (which needs cmake and nasm to build). rustls
/// 0.23.48 deprecated this function only because *ring* lacks the post-quantum hybrid key
/// exchange: connections use classical X25519/P-256, as browsers did until 2024.
#[allow(deprecated)]
fn ring_provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// The roots a connection trusts: the CAs of `ca_pem`, or the system's (loaded once).
fn roots(ca_pem: Option<&str>) -> Result<Vec<CertificateDer<'static>>, TlsSetupError> {
    match ca_pem {
        Some(pem) => parse_ca_pem(pem),
        None => {
            static SYSTEM: OnceLock<Result<Vec<CertificateDer<'static>>, String>> = OnceLock::new();
            SYSTEM
                .get_or_init(|| {
                    let found = rustls_native_certs::load_native_certs();
                    if found.certs.is_empty() {
                        let why: Vec<String> = found.errors.iter().map(|e| e.to_string()).collect();
                        Err(if why.is_empty() {
                            "the system certificate store is empty".into()
                        } else {
                            why.join("; ")
                        })
                    } else {
                        Ok(found.certs)
                    }
                })
                .clone()
                .map_err(TlsSetupError::NoSystemRoots)
        }
    }
}

/// rustls client configuration (TLS 1.2 and 1.3, ring) trusting `ca_pem` or the system.
pub fn client_config(ca_pem: Option<&str>) -> Result<Arc<ClientConfig>, TlsSetupError> {
    let mut store = rustls::RootCertStore::empty();
    if ca_pem.is_some() {
        for cert in roots(ca_pem)? {
            store
                .add(cert)
                .map_err(|e| TlsSetupError::BadAnchor(e.to_string()))?;
        }
    } else {
        // A system store may hold a few certificates rustls cannot parse; skip those.
        let (added, _ignored) = store.add_parsable_certificates(roots(None)?);
        if added == 0 {
            return Err(TlsSetupError::NoSystemRoots(
                "no usable certificate in the system store".into(),
            ));
        }
    }
    let config = ClientConfig::builder_with_provider(ring_provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| TlsSetupError::BadAnchor(e.to_string()))?
        .with_root_certificates(store)
        .with_no_client_auth();
    Ok(Arc::new(config))
}

/// An HTTP agent for `pair`: the same trust as [`client_config`], errors as answers
/// (the caller reads the status), `timeout` for the whole exchange.
pub fn http_agent(ca_pem: Option<&str>, timeout: Duration) -> Result<ureq::Agent, TlsSetupError> {
    let roots: Vec<ureq::tls::Certificate<'static>> = roots(ca_pem)?
        .iter()
        .map(|c| ureq::tls::Certificate::from_der(c.as_ref()).to_owned())
        .collect();
    let tls = ureq::tls::TlsConfig::builder()
        .provider(ureq::tls::TlsProvider::Rustls)
        .root_certs(ureq::tls::RootCerts::from(roots))
        .unversioned_rustls_crypto_provider(ring_provider())
        .build();
    Ok(ureq::Agent::config_builder()
        .timeout_global(Some(timeout))
        .http_status_as_error(false)
        .tls_config(tls)
        .build()
        .new_agent())
}

/// The WebSocket connector for `url`: `None` for `ws://`, else rustls trusting only the
/// CAs of `ca_pem` (the pairing's `--ca-cert`) or, without it, the system's roots.
pub fn connector_for(
    url: &str,
    ca_pem: Option<&str>,
) -> Result<Option<tokio_tungstenite::Connector>, TlsSetupError> {
    if !url.to_ascii_lowercase().starts_with("wss://") {
        return Ok(None);
    }
    let config = client_config(ca_pem)?;
    Ok(Some(tokio_tungstenite::Connector::Rustls(config)))
}

fn rustls_error<'a>(err: &'a (dyn std::error::Error + 'static)) -> Option<&'a rustls::Error> {
    let mut next = Some(err);
    while let Some(e) = next {
        if let Some(r) = e.downcast_ref::<rustls::Error>() {
            return Some(r);
        }
        let inner = if let Some(io) = e.downcast_ref::<std::io::Error>() {
            io.get_ref()
                .map(|i| i as &(dyn std::error::Error + 'static))
        } else if let Some(u) = e.downcast_ref::<ureq::Error>() {
            match u {
                ureq::Error::Rustls(r) => return Some(r),
                ureq::Error::Io(io) => io
                    .get_ref()
                    .map(|i| i as &(dyn std::error::Error + 'static)),
                _ => None,
            }
        } else {
            None
        };
        next = inner.or_else(|| e.source());
    }
    None
}

/// `err` as a patient should read it: what is wrong with the server's certificate and what
/// to do, or the error's own text when it is not about the certificate.
pub fn explain(err: &(dyn std::error::Error + 'static)) -> String {
    certificate_advice(err).unwrap_or_else(|| err.to_string())
}

/// What is wrong with the server's certificate and what to do, if `err` is about it.
pub fn certificate_advice(err: &(dyn std::error::Error + 'static)) -> Option<String> {
    use rustls::CertificateError as C;
    let Some(rustls::Error::InvalidCertificate(cert)) = rustls_error(err) else {
        return None;
    };
    Some(match cert {
        C::UnknownIssuer | C::BadSignature | C::UnknownRevocationStatus => format!(
            "the server's certificate is not signed by an authority this agent trusts \
             (self-signed, the clinic's own CA, or --ca-cert was the wrong file): {ASK_FOR_CA}"
        ),
        C::NotValidForName | C::NotValidForNameContext { .. } => {
            "the server's certificate is for another name than the address given: use the \
             exact server address from the clinic (the name in its certificate)"
                .into()
        }
        C::Expired | C::ExpiredContext { .. } | C::NotValidYet | C::NotValidYetContext { .. } => {
            "the server's certificate is expired or not yet valid: check this computer's date \
             and time; if they are right, tell the clinic its certificate must be renewed"
                .into()
        }
        other => format!(
            "the server's certificate was refused ({other:?}): tell the clinic; {ASK_FOR_CA}"
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ca_files_without_a_certificate_are_refused_with_advice() {
        let err = parse_ca_pem("-----BEGIN PRIVATE KEY-----\nAAAA\n-----END PRIVATE KEY-----\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("not a key"), "{err}");
        let err = parse_ca_pem("-----BEGIN CERTIFICATE-----\n!!!\n-----END CERTIFICATE-----\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("not valid PEM"), "{err}");
        assert!(matches!(
            parse_ca_pem("hello"),
            Err(TlsSetupError::NoCertificate)
        ));
    }

    #[test]
    fn certificate_errors_inside_io_errors_become_advice() {
        let inner = rustls::Error::InvalidCertificate(rustls::CertificateError::UnknownIssuer);
        let io = std::io::Error::new(std::io::ErrorKind::InvalidData, inner);
        let ws = tokio_tungstenite::tungstenite::Error::Io(io);
        let text = explain(&ws);
        assert!(text.contains("--ca-cert FILE"), "{text}");
        let expired = ureq::Error::Rustls(rustls::Error::InvalidCertificate(
            rustls::CertificateError::Expired,
        ));
        assert!(explain(&expired).contains("date and time"));
        // Not about certificates: the error's own words.
        let refused = std::io::Error::new(std::io::ErrorKind::ConnectionRefused, "refused");
        assert_eq!(explain(&refused), "refused");
    }
}

/// Certificates made at test time (a CA and a `localhost`/`127.0.0.1` server certificate
/// signed by it); the same file the server's TLS tests use.
#[cfg(test)]
#[path = "../../server/tests/common/pki.rs"]
mod test_pki;

/// `pair --ca-cert` and the uploader against the real server with TLS on a random loopback
/// port: the clinic's CA is trusted, any other is refused with advice.
#[cfg(test)]
mod server_tests {
    use super::*;
    use crate::upload::server_tests::{messages, new_status};
    use std::net::SocketAddr;
    use std::path::Path;
    use std::sync::Mutex;

    use telearm_server::store::Role;
    use tokio::sync::{mpsc, watch};
    use uuid::Uuid;

    use crate::config::Pairing;
    use crate::pair::PairArgs;
    use crate::spool::Spool;
    use crate::upload::{LinkState, UploadTarget, enqueue};

    const PASSWORD: &str = "a long enough test password";

    fn pair_args(server: &str, code: &str, ca_cert: Option<&Path>, dir: &Path) -> PairArgs {
        PairArgs {
            server: Some(server.into()),
            code: Some(code.into()),
            link: None,
            device_name: Some("test laptop".into()),
            ca_cert: ca_cert.map(Path::to_path_buf),
            config_dir: Some(dir.to_path_buf()),
        }
    }

    #[test]
    fn pair_with_the_clinic_ca_then_upload_over_wss_and_refuse_other_cas() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let clinic = test_pki::make(tmp.path(), "clinic");
        let other = test_pki::make(tmp.path(), "other");
        let mut config = telearm_server::Config::new(tmp.path().join("server.db"));
        config.listen = SocketAddr::from(([127, 0, 0, 1], 0));
        config.tls = Some((clinic.server_cert.clone(), clinic.server_key.clone()));
        let server = rt.block_on(telearm_server::spawn(config)).unwrap();
        rt.block_on(telearm_server::admin::create_account(
            &server.db,
            "dr",
            "Dr",
            Role::Physician,
            PASSWORD,
        ))
        .unwrap();
        let base = format!("https://127.0.0.1:{}", server.addr.port());

        // The physician's side, over HTTPS with the clinic's CA.
        let http = http_agent(Some(&clinic.ca_pem), Duration::from_secs(20)).unwrap();
        let mut login = http
            .post(format!("{base}/api/v1/auth/login"))
            .send_json(serde_json::json!({"username": "dr", "password": PASSWORD}))
            .unwrap();
        let cookie = login.headers()["set-cookie"].to_str().unwrap().to_owned();
        assert!(cookie.contains("; Secure"), "{cookie}");
        let cookie = cookie.split(';').next().unwrap().to_owned();
        let csrf = login.body_mut().read_json::<serde_json::Value>().unwrap()["csrf_token"]
            .as_str()
            .unwrap()
            .to_owned();
        let post = |path: &str, body: serde_json::Value| -> serde_json::Value {
            http.post(format!("{base}/api/v1{path}"))
                .header("Cookie", &cookie)
                .header("X-CSRF-Token", &csrf)
                .send_json(body)
                .unwrap()
                .body_mut()
                .read_json()
                .unwrap()
        };
        let patient = post("/patients", serde_json::json!({"display_name": "P"}));
        let patient_id = patient["id"].as_str().unwrap().to_owned();
        let code = post(
            &format!("/patients/{patient_id}/pairing-codes"),
            serde_json::json!({}),
        )["code"]
            .as_str()
            .unwrap()
            .to_owned();

        // Refused before the code reaches the server (it stays valid): no --ca-cert (the
        // system's roots do not know the test CA), then the wrong CA.
        let dir = tmp.path().join("agent");
        let err = crate::pair::run(&pair_args(&base, &code, None, &dir)).unwrap_err();
        let err = format!("{err:#}");
        assert!(err.contains("telearm-agent pair --ca-cert FILE"), "{err}");
        let err =
            crate::pair::run(&pair_args(&base, &code, Some(&other.ca_cert), &dir)).unwrap_err();
        let err = format!("{err:#}");
        assert!(
            err.contains("not signed by an authority this agent trusts")
                && err.contains("--ca-cert FILE"),
            "{err}"
        );
        assert_eq!(Pairing::load(&dir).unwrap(), None, "nothing stored");
        // --ca-cert on a plain-http address is a mistake worth saying.
        let plain = base.replace("https://", "http://");
        let err = crate::pair::run(&pair_args(&plain, &code, Some(&clinic.ca_cert), &dir))
            .unwrap_err()
            .to_string();
        assert!(err.contains("--ca-cert is for https://"), "{err}");

        // The clinic's CA: paired, and the CA is stored for `run`.
        crate::pair::run(&pair_args(&base, &code, Some(&clinic.ca_cert), &dir)).unwrap();
        let pairing = Pairing::load(&dir).unwrap().unwrap();
        assert_eq!(pairing.ca_cert_pem.as_deref(), Some(clinic.ca_pem.as_str()));
        let ingest_url = pairing.ingest_url().unwrap();
        assert!(ingest_url.starts_with("wss://127.0.0.1:"), "{ingest_url}");
        let mut target = UploadTarget {
            ingest_url: ingest_url.clone(),
            device_token: pairing.device_token.clone(),
            ca_cert_pem: pairing.ca_cert_pem.clone(),
        };

        // A session through the uploader over WSS (the CA comes from the stored pairing).
        let sid = Uuid::new_v4();
        let (spool, _) = Spool::open(&tmp.path().join("spool"), 64 << 20).unwrap();
        let spool = Arc::new(Mutex::new(spool));
        let (tx, rx) = mpsc::unbounded_channel();
        for msg in messages(sid, 10) {
            enqueue(&spool, &tx, &msg).unwrap();
        }
        let (status_tx, _status_rx) = new_status();
        let (stop_tx, stop_rx) = watch::channel(false);
        let _ = stop_tx.send(true); // return once the spool is empty
        let uploader = rt.spawn(crate::upload::run(
            target.clone(),
            Arc::clone(&spool),
            rx,
            status_tx,
            stop_rx,
        ));
        rt.block_on(async { tokio::time::timeout(Duration::from_secs(60), uploader).await })
            .unwrap()
            .unwrap();
        assert_eq!(spool.lock().unwrap().len(), 0, "all acknowledged");
        let samples: serde_json::Value = http
            .get(format!("{base}/api/v1/sessions/{sid}/samples"))
            .header("Cookie", &cookie)
            .call()
            .unwrap()
            .body_mut()
            .read_json()
            .unwrap();
        let t: Vec<i64> = samples
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["t_us"].as_i64().unwrap())
            .collect();
        assert_eq!(t, (0..1000).map(|i| i * 10_000).collect::<Vec<i64>>());

        // Had the agent stored another CA, the uploader stays offline and says what to do.
        target.ca_cert_pem = Some(other.ca_pem.clone());
        let (spool, _) = Spool::open(&tmp.path().join("spool2"), 64 << 20).unwrap();
        let spool = Arc::new(Mutex::new(spool));
        let (tx, rx) = mpsc::unbounded_channel();
        enqueue(&spool, &tx, &messages(Uuid::new_v4(), 1)[0]).unwrap();
        let (status_tx, mut status_rx) = new_status();
        let (_stop_tx, stop_rx) = watch::channel(false);
        let uploader = rt.spawn(crate::upload::run(target, spool, rx, status_tx, stop_rx));
        let reason = rt
            .block_on(async {
                tokio::time::timeout(
                    Duration::from_secs(30),
                    status_rx.wait_for(|s| matches!(s.state, LinkState::Offline { .. })),
                )
                .await
                .unwrap()
                .map(|s| s.state.clone())
            })
            .unwrap();
        uploader.abort();
        let LinkState::Offline { reason } = reason else {
            unreachable!()
        };
        assert!(
            reason.contains(&ingest_url) && reason.contains("--ca-cert FILE"),
            "{reason}"
        );
        rt.block_on(server.shutdown()).unwrap();
    }
}
