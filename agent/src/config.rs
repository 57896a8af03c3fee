//! Where the agent keeps its files, and the pairing it stores.
//!
//! Everything lives in one directory: `$TELEARM_CONFIG_DIR` if set, else
//! `$XDG_CONFIG_HOME/telearm`, else `~/.config/telearm`:
//! - `agent.json`: server URL and device token from `telearm-agent pair` (mode 0600),
//! - `calibration/`: per-board, per-sensor calibration files,
//! - `spool/`: batches waiting for the server.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

/// The agent's directory (see the module docs). `override_dir` comes from `--config-dir`.
pub fn config_dir(override_dir: Option<&Path>) -> anyhow::Result<PathBuf> {
    if let Some(dir) = override_dir {
        return Ok(dir.to_path_buf());
    }
    if let Some(dir) = std::env::var_os("TELEARM_CONFIG_DIR") {
        return Ok(PathBuf::from(dir));
    }
    if let Some(dir) = std::env::var_os("XDG_CONFIG_HOME") {
        return Ok(PathBuf::from(dir).join("telearm"));
    }
    let home = std::env::var_os("HOME")
        .context("cannot find a configuration directory: set HOME or TELEARM_CONFIG_DIR")?;
    Ok(PathBuf::from(home).join(".config").join("telearm"))
}

/// What `pair` stores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pairing {
    /// Server base URL as given to `pair`, e.g. `http://clinic.example:8080`.
    pub server_url: String,
    pub device_id: String,
    pub patient_id: String,
    pub device_token: String,
    /// PEM text of `pair --ca-cert`: the only certificate authorities trusted for this
    /// server (`None`: the computer's own; see tls.rs). Copied, so the file may go away.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ca_cert_pem: Option<String>,
}

impl Pairing {
    pub const FILE: &'static str = "agent.json";

    pub fn load(dir: &Path) -> anyhow::Result<Option<Pairing>> {
        let path = dir.join(Self::FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        let pairing: Pairing = serde_json::from_str(&text).with_context(|| {
            format!(
                "{} is damaged: pair again with `telearm-agent pair`",
                path.display()
            )
        })?;
        // A damaged stored CA is reported here, before `run` starts a session.
        if let Some(pem) = &pairing.ca_cert_pem {
            crate::tls::client_config(Some(pem)).with_context(|| {
                format!(
                    "the CA certificate stored in {} (from pair --ca-cert)",
                    path.display()
                )
            })?;
        }
        Ok(Some(pairing))
    }

    /// Writes the file readable by the user only (it holds the device token).
    pub fn save(&self, dir: &Path) -> anyhow::Result<PathBuf> {
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let path = dir.join(Self::FILE);
        let tmp = dir.join(format!("{}.tmp", Self::FILE));
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(&tmp)
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        file.write_all(serde_json::to_string_pretty(self)?.as_bytes())?;
        file.sync_all()?;
        std::fs::rename(&tmp, &path)?;
        Ok(path)
    }

    /// The ingest WebSocket URL for this server.
    pub fn ingest_url(&self) -> anyhow::Result<String> {
        ws_url(&self.server_url, "/api/v1/ingest")
    }
}

/// `http://h:p/base` + `/api/...` -> `ws://h:p/base/api/...` (https -> wss).
pub fn ws_url(server_url: &str, path: &str) -> anyhow::Result<String> {
    let base = server_url.trim_end_matches('/');
    let rest = if let Some(rest) = base.strip_prefix("http://") {
        format!("ws://{rest}")
    } else if let Some(rest) = base.strip_prefix("https://") {
        format!("wss://{rest}")
    } else {
        anyhow::bail!("server URL {server_url:?} must start with http:// or https://");
    };
    Ok(format!("{rest}{path}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn pairing_round_trips_with_owner_only_permissions() {
        let tmp = tempfile::tempdir().unwrap();
        assert_eq!(Pairing::load(tmp.path()).unwrap(), None);
        let p = Pairing {
            server_url: "http://127.0.0.1:8080/".into(),
            device_id: "d".into(),
            patient_id: "p".into(),
            device_token: "secret".into(),
            ca_cert_pem: None,
        };
        let path = p.save(tmp.path()).unwrap();
        assert_eq!(
            std::fs::metadata(&path).unwrap().permissions().mode() & 0o777,
            0o600
        );
        assert_eq!(Pairing::load(tmp.path()).unwrap(), Some(p.clone()));
        assert_eq!(p.ingest_url().unwrap(), "ws://127.0.0.1:8080/api/v1/ingest");
        assert_eq!(
            ws_url("https://c.example/t", "/x").unwrap(),
            "wss://c.example/t/x"
        );
        assert!(ws_url("ftp://x", "/x").is_err());
        // Files written before --ca-cert existed still load, and write no ca_cert_pem.
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(!text.contains("ca_cert_pem"), "{text}");
        std::fs::write(&path, "{not json").unwrap();
        let err = Pairing::load(tmp.path()).unwrap_err().to_string();
        assert!(err.contains("pair again"), "{err}");
    }
}
