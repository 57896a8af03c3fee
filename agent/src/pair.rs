//! Pairing: redeems a one-time pairing code for a device token and stores it.
//!
//! [`pair`] is the one procedure; `telearm-agent pair` (technicians) and the patient's app
//! (`POST /api/pair`, src/app/) both call it. Its [`PairError`] says what went wrong in a
//! patient's words, in English (its `Display`, for the command line) and in Spanish
//! ([`PairError::message`]).
//!
//! A physician's app may give a pairing link instead of the address and the code:
//! `telearm://pair?server=URL&code=CODE` (URL percent-encoded); [`parse_link`] reads it
//! and `telearm-agent pair --link LINK` or `telearm-agent app --pair-link LINK` take it.

use std::path::Path;
use std::time::Duration;

use telearm_exercise::Language;
use telearm_wire::{PairRequest, PairResponse, PairingCode};

use crate::config::{Pairing, config_dir};

#[derive(clap::Args)]
pub struct PairArgs {
    /// Server address, e.g. `https://telearm.clinic.example` (or http://HOST:8080 on a
    /// local network)
    #[arg(long, required_unless_present = "link", conflicts_with = "link")]
    pub server: Option<String>,
    /// The one-time code your physician gave you (e.g. K7QM-2XPA)
    #[arg(long, required_unless_present = "link", conflicts_with = "link")]
    pub code: Option<String>,
    /// A pairing link from the physician's app instead of --server and --code:
    /// `telearm://pair?server=URL&code=CODE`
    #[arg(long, value_name = "LINK")]
    pub link: Option<String>,
    /// Name shown to the physician for this computer (default: the host name)
    #[arg(long)]
    pub device_name: Option<String>,
    /// The clinic's CA certificate (PEM file), when its server has a certificate of its own
    /// authority or a self-signed one: only it is trusted for this server, by `pair` and
    /// later by `run` (the agent keeps a copy). Without it, the computer's trusted
    /// authorities are used.
    #[arg(long, value_name = "PEM")]
    pub ca_cert: Option<std::path::PathBuf>,
    /// Directory for the agent's files (default: ~/.config/telearm)
    #[arg(long, env = "TELEARM_CONFIG_DIR")]
    pub config_dir: Option<std::path::PathBuf>,
}

/// Why pairing did not work, each case with what the patient can do about it.
#[derive(Debug, thiserror::Error)]
pub enum PairError {
    /// The code is not in the form of a pairing code (checked before asking the server).
    #[error(
        "{0:?} is not a pairing code: it has 8 letters and digits, like K7QM-2XPA; check the \
         code your physician gave you"
    )]
    MalformedCode(String),
    /// The server refused the code: wrong, already used or expired (it does not say which,
    /// on purpose).
    #[error(
        "the clinic's server did not accept this code: it may be mistyped, already used or \
         expired (a code works once, for a limited time); check it, or ask your physician \
         for a new one"
    )]
    WrongCode,
    /// Not an http(s) address, or no telearm server behind it.
    #[error(
        "{address:?} is not the clinic's server address ({why}); check the address the clinic gave you"
    )]
    BadAddress { address: String, why: String },
    /// The server cannot be reached: connection refused, unknown name, timeout.
    #[error(
        "cannot reach the clinic's server at {address} ({why}): check that this computer is \
         connected to the internet and that the address is right, then try again"
    )]
    NoConnection { address: String, why: String },
    /// The server's certificate is not trusted (the advice says why and what to do).
    #[error("the clinic's server at {address} is not trusted: {advice}")]
    UntrustedCertificate { address: String, advice: String },
    /// The server answered with an error of its own (5xx) or something that is not a
    /// pairing answer.
    #[error(
        "the clinic's server at {address} had a problem ({why}): try again later; if it keeps failing, tell the clinic"
    )]
    ServerProblem { address: String, why: String },
    /// A pairing link that is not `telearm://pair?server=...&code=...`.
    #[error(
        "{0:?} is not a telearm pairing link (telearm://pair?server=ADDRESS&code=CODE): type \
         the address and the code instead"
    )]
    BadLink(String),
    /// `--ca-cert` could not be used (technicians only).
    #[error("{0}")]
    CaCert(String),
    /// The pairing could not be saved.
    #[error("paired, but the settings could not be saved: {0:#}")]
    Save(anyhow::Error),
}

impl PairError {
    /// The error code of the app's API (docs/patient-app-api.md, "Errors").
    pub fn code(&self) -> &'static str {
        match self {
            PairError::MalformedCode(_) | PairError::WrongCode => "wrong_code",
            PairError::BadAddress { .. } | PairError::BadLink(_) => "bad_address",
            PairError::NoConnection { .. } => "no_connection",
            PairError::UntrustedCertificate { .. } => "untrusted_certificate",
            PairError::ServerProblem { .. } => "server_problem",
            PairError::CaCert(_) => "bad_request",
            PairError::Save(_) => "internal",
        }
    }

    /// What the patient reads, in `lang`. The English text is the `Display` one; the
    /// technical detail in parentheses stays in English (it is for whoever helps).
    pub fn message(&self, lang: Language) -> String {
        if lang == Language::En {
            return self.to_string();
        }
        match self {
            PairError::MalformedCode(code) => format!(
                "{code:?} no es un código de vinculación: tiene 8 letras y números, como \
                 K7QM-2XPA; revise el código que le dio su médico"
            ),
            PairError::WrongCode => "el servidor de la clínica no aceptó este código: puede \
                 estar mal escrito, ya usado o caducado (un código sirve una sola vez y por \
                 tiempo limitado); revíselo o pida uno nuevo a su médico"
                .into(),
            PairError::BadAddress { address, why } => format!(
                "{address:?} no es la dirección del servidor de la clínica ({why}); revise la \
                 dirección que le dio la clínica"
            ),
            PairError::NoConnection { address, why } => format!(
                "no se puede conectar con el servidor de la clínica en {address} ({why}): \
                 compruebe que el ordenador está conectado a internet y que la dirección es \
                 correcta, y vuelva a intentarlo"
            ),
            PairError::UntrustedCertificate { address, advice } => format!(
                "el servidor de la clínica en {address} no es de confianza: su certificado no \
                 se pudo comprobar; llame a la clínica y dígale este mensaje ({advice})"
            ),
            PairError::ServerProblem { address, why } => format!(
                "el servidor de la clínica en {address} tuvo un problema ({why}): vuelva a \
                 intentarlo más tarde; si sigue fallando, avise a la clínica"
            ),
            PairError::BadLink(link) => format!(
                "{link:?} no es un enlace de vinculación de telearm: escriba la dirección y el \
                 código"
            ),
            PairError::CaCert(why) => why.clone(),
            PairError::Save(e) => {
                format!("vinculado, pero no se pudo guardar la configuración: {e:#}")
            }
        }
    }
}

/// What [`pair`] needs.
pub struct PairInput<'a> {
    /// The server address as typed (`https://...`; a trailing `/` is ignored).
    pub server: &'a str,
    /// The code as typed (case, spaces and the dash do not matter: see [`PairingCode`]).
    pub code: &'a str,
    /// Shown to the physician for this computer.
    pub device_name: String,
    /// PEM text of the only CAs to trust (`pair --ca-cert`); `None`: the computer's own.
    pub ca_cert_pem: Option<String>,
    /// The agent's folder, where the pairing is stored.
    pub dir: &'a Path,
}

/// Redeems the code at the server and stores the pairing in `input.dir` (`agent.json`).
/// Blocking (up to 20 s when the server does not answer).
pub fn pair(input: PairInput<'_>) -> Result<Pairing, PairError> {
    let server = input.server.trim().trim_end_matches('/').to_string();
    let address_error = |why: &str| PairError::BadAddress {
        address: server.clone(),
        why: why.into(),
    };
    if !(server.starts_with("https://") || server.starts_with("http://")) {
        return Err(address_error("it must start with https://"));
    }
    if server.len() <= "https://".len() || server.contains(char::is_whitespace) {
        return Err(address_error("it has no server name"));
    }
    let code: PairingCode = input
        .code
        .parse()
        .map_err(|_| PairError::MalformedCode(input.code.trim().to_string()))?;
    let request = PairRequest {
        code,
        device_name: input.device_name,
    };
    let url = format!("{server}/api/v1/pair");
    let agent = crate::tls::http_agent(input.ca_cert_pem.as_deref(), Duration::from_secs(20))
        .map_err(|e| PairError::CaCert(e.to_string()))?;
    let mut response = agent
        .post(&url)
        .send_json(&request)
        .map_err(|e| classify(&server, &e))?;
    let status = response.status();
    let body = response.body_mut().read_to_string().unwrap_or_default();
    if status == 404 || status == 405 {
        // Something answers, but not a telearm server (or a wrong path in the address).
        return Err(address_error("no telearm server answers there"));
    }
    if status.is_client_error() {
        tracing::info!(%status, %body, "the server refused the pairing code");
        return Err(PairError::WrongCode);
    }
    if !status.is_success() {
        return Err(PairError::ServerProblem {
            address: server,
            why: format!("it answered {status}"),
        });
    }
    let answer: PairResponse =
        serde_json::from_str(&body).map_err(|_| PairError::ServerProblem {
            address: server.clone(),
            why: "its answer is not a pairing answer; is this the telearm server?".into(),
        })?;
    let pairing = Pairing {
        server_url: server,
        device_id: answer.device_id.to_string(),
        patient_id: answer.patient_id.to_string(),
        device_token: answer.device_token,
        ca_cert_pem: input.ca_cert_pem,
    };
    pairing.save(input.dir).map_err(PairError::Save)?;
    tracing::info!(server = %pairing.server_url, device = %pairing.device_id, "paired");
    Ok(pairing)
}

/// A transport error of the pairing request as a [`PairError`].
fn classify(server: &str, err: &ureq::Error) -> PairError {
    if let Some(advice) = crate::tls::certificate_advice(err) {
        return PairError::UntrustedCertificate {
            address: server.into(),
            advice,
        };
    }
    let no_connection = |why: &str| PairError::NoConnection {
        address: server.into(),
        why: why.into(),
    };
    match err {
        ureq::Error::HostNotFound => no_connection("the server name was not found"),
        ureq::Error::Timeout(_) => no_connection("the server did not answer in time"),
        ureq::Error::ConnectionFailed => no_connection("the connection failed"),
        // A failed name lookup (getaddrinfo) has no kind of its own, only its words.
        ureq::Error::Io(io) if io.to_string().contains("lookup address") => {
            no_connection("the server name was not found")
        }
        ureq::Error::Io(io) => no_connection(match io.kind() {
            std::io::ErrorKind::ConnectionRefused => "nothing answers at that address",
            std::io::ErrorKind::TimedOut => "the server did not answer in time",
            std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::ConnectionAborted => {
                "the connection was cut"
            }
            std::io::ErrorKind::NotFound => "the server name was not found",
            _ => "the connection failed",
        }),
        ureq::Error::BadUri(why) => PairError::BadAddress {
            address: server.into(),
            why: why.clone(),
        },
        other => no_connection(&other.to_string()),
    }
}

/// The server address and the code of a pairing link
/// `telearm://pair?server=URL&code=CODE` (values percent-encoded).
pub fn parse_link(link: &str) -> Result<(String, String), PairError> {
    let bad = || PairError::BadLink(link.to_string());
    let rest = link.trim().strip_prefix("telearm://pair").ok_or_else(bad)?;
    let query = rest
        .trim_start_matches('/')
        .strip_prefix('?')
        .ok_or_else(bad)?;
    let uri: axum::http::Uri = format!("/?{query}").parse().map_err(|_| bad())?;
    let axum::extract::Query(fields) =
        axum::extract::Query::<std::collections::HashMap<String, String>>::try_from_uri(&uri)
            .map_err(|_| bad())?;
    match (fields.get("server"), fields.get("code")) {
        (Some(server), Some(code)) if !server.is_empty() && !code.is_empty() => {
            Ok((server.clone(), code.clone()))
        }
        _ => Err(bad()),
    }
}

/// `telearm-agent pair`.
pub fn run(args: &PairArgs) -> anyhow::Result<()> {
    let (server, code) = match (&args.link, &args.server, &args.code) {
        (Some(link), _, _) => parse_link(link)?,
        (None, Some(server), Some(code)) => (server.clone(), code.clone()),
        _ => anyhow::bail!("give --server and --code (or --link)"),
    };
    let https = server.trim().starts_with("https://");
    let ca_cert_pem = match &args.ca_cert {
        None => None,
        Some(_) if !https => anyhow::bail!(
            "--ca-cert is for https:// servers; {server} is plain http://: leave --ca-cert out \
             or use the clinic's https:// address"
        ),
        Some(path) => {
            let bytes = std::fs::read(path)
                .map_err(|e| anyhow::anyhow!("cannot read --ca-cert {}: {e}", path.display()))?;
            let pem = String::from_utf8_lossy(&bytes).into_owned();
            crate::tls::parse_ca_pem(&pem)
                .map_err(|e| anyhow::anyhow!("--ca-cert {}: {e}", path.display()))?;
            Some(pem)
        }
    };
    let dir = config_dir(args.config_dir.as_deref())?;
    let pairing = pair(PairInput {
        server: &server,
        code: &code,
        device_name: args.device_name.clone().unwrap_or_else(host_name),
        ca_cert_pem,
        dir: &dir,
    })?;
    println!(
        "Paired with {}. This computer can now upload sessions.",
        pairing.server_url
    );
    println!("(settings saved in {})", dir.join(Pairing::FILE).display());
    Ok(())
}

/// This computer's name for the physician's list (at most 64 bytes, the server's limit).
pub fn host_name() -> String {
    let name = std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "patient computer".into());
    let mut end = name.len().min(64);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    name[..end].to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn links_give_the_address_and_the_code() {
        assert_eq!(
            parse_link("telearm://pair?server=https%3A%2F%2Fclinic.example%3A8443&code=K7QM-2XPA")
                .unwrap(),
            ("https://clinic.example:8443".into(), "K7QM-2XPA".into())
        );
        // Unencoded values and a slash before the query work too (browsers add one).
        assert_eq!(
            parse_link("telearm://pair/?code=k7qm2xpa&server=http://10.0.0.2:8080").unwrap(),
            ("http://10.0.0.2:8080".into(), "k7qm2xpa".into())
        );
        for bad in [
            "https://clinic.example/pair?code=X",
            "telearm://pair?server=https://c.example",
            "telearm://pair?code=&server=https://c.example",
            "telearm://pairing?server=a&code=b",
        ] {
            let err = parse_link(bad).unwrap_err();
            assert_eq!(err.code(), "bad_address", "{bad}");
            assert!(err.to_string().contains("type the address"), "{err}");
        }
    }

    #[test]
    fn addresses_and_codes_are_checked_before_any_connection() {
        let tmp = tempfile::tempdir().unwrap();
        let input = |server: &'static str, code: &'static str| PairInput {
            server,
            code,
            device_name: "t".into(),
            ca_cert_pem: None,
            dir: tmp.path(),
        };
        let err = pair(input("clinic.example", "K7QM-2XPA")).unwrap_err();
        assert_eq!(err.code(), "bad_address");
        assert!(
            err.to_string().contains("must start with https://"),
            "{err}"
        );
        assert!(
            err.message(Language::Es).contains("no es la dirección"),
            "{err}"
        );
        let err = pair(input("https://", "K7QM-2XPA")).unwrap_err();
        assert_eq!(err.code(), "bad_address");
        let err = pair(input("http://127.0.0.1:9", "K7QM")).unwrap_err();
        assert_eq!(err.code(), "wrong_code");
        assert!(err.to_string().contains("like K7QM-2XPA"), "{err}");
        assert_eq!(Pairing::load(tmp.path()).unwrap(), None);
    }

    #[test]
    fn a_closed_port_is_no_connection_in_plain_words() {
        // A port that was free a moment ago: nothing listens there.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let tmp = tempfile::tempdir().unwrap();
        let err = pair(PairInput {
            server: &format!("http://127.0.0.1:{port}"),
            code: "K7QM-2XPA",
            device_name: "t".into(),
            ca_cert_pem: None,
            dir: tmp.path(),
        })
        .unwrap_err();
        assert_eq!(err.code(), "no_connection", "{err:?}");
        let text = err.to_string();
        assert!(
            text.contains("nothing answers at that address") && !text.contains("os error"),
            "{text}"
        );
        assert!(err.message(Language::Es).contains("no se puede conectar"));
    }

    #[test]
    fn every_error_has_words_in_both_languages() {
        let errors = [
            PairError::MalformedCode("x".into()),
            PairError::WrongCode,
            PairError::BadAddress {
                address: "a".into(),
                why: "w".into(),
            },
            PairError::NoConnection {
                address: "a".into(),
                why: "w".into(),
            },
            PairError::UntrustedCertificate {
                address: "a".into(),
                advice: "w".into(),
            },
            PairError::ServerProblem {
                address: "a".into(),
                why: "w".into(),
            },
            PairError::BadLink("l".into()),
        ];
        for e in &errors {
            let (en, es) = (e.message(Language::En), e.message(Language::Es));
            assert_ne!(en, es, "{e:?}");
            assert!(!en.is_empty() && !es.is_empty());
        }
        // Said once: the old CLI told the patient to ask for a new code twice.
        let wrong = PairError::WrongCode.to_string();
        assert_eq!(wrong.matches("new one").count(), 1, "{wrong}");
    }
}
