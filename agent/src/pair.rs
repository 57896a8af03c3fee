//! `telearm-agent pair`: redeems a one-time pairing code for a device token.

use anyhow::Context;
use telearm_wire::{PairRequest, PairResponse, PairingCode};

use crate::config::{Pairing, config_dir};

#[derive(clap::Args)]
pub struct PairArgs {
    /// Server address, e.g. `https://telearm.clinic.example` (or http://HOST:8080 on a
    /// local network)
    #[arg(long)]
    pub server: String,
    /// The one-time code your physician gave you (e.g. K7QM-2XPA)
    #[arg(long)]
    pub code: String,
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

pub fn run(args: &PairArgs) -> anyhow::Result<()> {
    let code: PairingCode = args
        .code
        .parse()
        .map_err(|e| anyhow::anyhow!("{e}: check the code your physician gave you"))?;
    let server = args.server.trim_end_matches('/');
    let https = server.starts_with("https://");
    if !https && !server.starts_with("http://") {
        anyhow::bail!("--server {server:?} must start with https:// (or http://)");
    }
    let ca_cert_pem = match &args.ca_cert {
        None => None,
        Some(_) if !https => anyhow::bail!(
            "--ca-cert is for https:// servers; {server} is plain http://: leave --ca-cert out \
             or use the clinic's https:// address"
        ),
        Some(path) => {
            let bytes = std::fs::read(path)
                .with_context(|| format!("cannot read --ca-cert {}", path.display()))?;
            let pem = String::from_utf8_lossy(&bytes).into_owned();
            crate::tls::parse_ca_pem(&pem)
                .with_context(|| format!("--ca-cert {}", path.display()))?;
            Some(pem)
        }
    };
    let device_name = args.device_name.clone().unwrap_or_else(host_name);
    let request = PairRequest { code, device_name };
    let url = format!("{server}/api/v1/pair");
    let agent = crate::tls::http_agent(ca_cert_pem.as_deref(), std::time::Duration::from_secs(20))?;
    let mut response = agent.post(&url).send_json(&request).map_err(|e| {
        let why = crate::tls::certificate_advice(&e)
            .unwrap_or_else(|| format!("{e}: check the address and the network"));
        anyhow::anyhow!("cannot reach {url}: {why}")
    })?;
    let status = response.status();
    let body = response
        .body_mut()
        .read_to_string()
        .context("reading the server's answer")?;
    if !status.is_success() {
        let reason = serde_json::from_str::<serde_json::Value>(&body)
            .ok()
            .and_then(|v| v["error"].as_str().map(str::to_owned))
            .unwrap_or(body);
        anyhow::bail!(
            "the server refused the code ({status}): {reason}. Codes work once and expire: \
             ask your physician for a new one"
        );
    }
    let answer: PairResponse =
        serde_json::from_str(&body).context("the server's answer is not a pairing response")?;
    let pairing = Pairing {
        server_url: server.to_string(),
        device_id: answer.device_id.to_string(),
        patient_id: answer.patient_id.to_string(),
        device_token: answer.device_token,
        ca_cert_pem,
    };
    let dir = config_dir(args.config_dir.as_deref())?;
    let path = pairing.save(&dir)?;
    println!("Paired with {server}. This computer can now upload sessions.");
    println!("(settings saved in {})", path.display());
    Ok(())
}

fn host_name() -> String {
    std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "patient computer".into())
}
