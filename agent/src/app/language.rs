//! The patient's language between the app and the clinic: the server keeps one value per
//! patient (`GET`/`POST /api/v1/device/language`, device token), which the physician sets
//! in the clinical context and the patient changes in the app. The app reads it when it
//! starts (and after pairing) and sends the patient's own choice; a choice made offline
//! is kept in `app.json` as not yet sent, and the next start sends it instead of taking
//! the server's older value.

use std::time::Duration;

use anyhow::Context;
use telearm_exercise::Language;

use crate::config::Pairing;

#[derive(serde::Serialize, serde::Deserialize)]
struct Body {
    language: String,
}

fn url(pairing: &Pairing) -> String {
    format!(
        "{}/api/v1/device/language",
        pairing.server_url.trim_end_matches('/')
    )
}

/// The patient's language as the clinic's server has it.
pub fn fetch(pairing: &Pairing) -> anyhow::Result<Language> {
    let url = url(pairing);
    let agent = crate::tls::http_agent(pairing.ca_cert_pem.as_deref(), Duration::from_secs(10))?;
    let mut response = agent
        .get(&url)
        .header("Authorization", &format!("Bearer {}", pairing.device_token))
        .call()
        .map_err(|e| anyhow::anyhow!("cannot ask {url} for the patient's language: {e}"))?;
    let body: Body = serde_json::from_str(
        &response
            .body_mut()
            .read_to_string()
            .context("reading the server's answer")?,
    )
    .context("the server's language answer is not {\"language\": ...}")?;
    body.language
        .parse()
        .map_err(|_| anyhow::anyhow!("the server sent an unknown language {:?}", body.language))
}

/// Tells the clinic's server the patient chose `language`.
pub fn send(pairing: &Pairing, language: Language) -> anyhow::Result<()> {
    let url = url(pairing);
    let agent = crate::tls::http_agent(pairing.ca_cert_pem.as_deref(), Duration::from_secs(10))?;
    agent
        .post(&url)
        .header("Authorization", &format!("Bearer {}", pairing.device_token))
        .send_json(&Body {
            language: language.code().to_string(),
        })
        .map_err(|e| anyhow::anyhow!("cannot tell {url} the patient's language: {e}"))?;
    Ok(())
}
