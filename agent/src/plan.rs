//! The plan the patient follows: fetched from the clinic's server (`GET /api/v1/device/plan`
//! with the device token), kept in `plan.json` in the agent's folder for sessions without
//! a connection, or read from a file given with `run --plan FILE`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use telearm_wire::DevicePlan;

use crate::config::Pairing;
pub use crate::messages::PlanSource;

/// Where the last plan fetched from the server is kept.
pub fn cache_path(dir: &Path) -> PathBuf {
    dir.join("plan.json")
}

/// Reads a plan file: a [`DevicePlan`] as the server sends it.
pub fn load_file(path: &Path) -> anyhow::Result<DevicePlan> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the plan file {}", path.display()))?;
    let plan: DevicePlan = serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}: line {}, column {}: not a plan ({e}); expected {{\"prescription_id\", \"created_at_ms\", \"sessions_per_week\", \"items\": [...]}} as GET /api/v1/device/plan sends it",
            path.display(),
            e.line(),
            e.column()
        )
    })?;
    if plan.items.is_empty() {
        anyhow::bail!("{}: the plan has no items", path.display());
    }
    if let Some(problem) = plan.items.iter().find_map(|i| i.problem()) {
        anyhow::bail!("{}: {problem}", path.display());
    }
    Ok(plan)
}

/// Asks the server for the plan in force (`None`: no prescription yet).
pub fn fetch(pairing: &Pairing) -> anyhow::Result<Option<DevicePlan>> {
    let url = format!(
        "{}/api/v1/device/plan",
        pairing.server_url.trim_end_matches('/')
    );
    let agent = crate::tls::http_agent(pairing.ca_cert_pem.as_deref(), Duration::from_secs(10))?;
    let mut response = agent
        .get(&url)
        .header("Authorization", &format!("Bearer {}", pairing.device_token))
        .call()
        .map_err(|e| anyhow::anyhow!("cannot fetch the plan from {url}: {e}"))?;
    let body = response
        .body_mut()
        .read_to_string()
        .context("reading the server's plan")?;
    serde_json::from_str::<Option<DevicePlan>>(&body)
        .map_err(|e| anyhow::anyhow!("the server's plan is not readable: {e}"))
}

/// The plan for this run: `--plan FILE` if given, else the server's (kept in the cache on
/// success), else the cached one. Returns the plan and where it came from, in words.
pub fn resolve(
    file: Option<&Path>,
    dir: &Path,
    pairing: Option<&Pairing>,
) -> anyhow::Result<Option<(DevicePlan, PlanSource)>> {
    if let Some(path) = file {
        return Ok(Some((
            load_file(path)?,
            PlanSource::File(path.to_path_buf()),
        )));
    }
    let cache = cache_path(dir);
    if let Some(p) = pairing {
        match fetch(p) {
            Ok(Some(plan)) => {
                if let Ok(text) = serde_json::to_string_pretty(&plan) {
                    // A stale cache is only a fallback; failing to write it is not fatal.
                    if let Err(e) = std::fs::write(&cache, text) {
                        tracing::warn!(error = %e, "cannot keep the plan in {}", cache.display());
                    }
                }
                return Ok(Some((plan, PlanSource::Clinic)));
            }
            Ok(None) => {
                let _ = std::fs::remove_file(&cache);
                return Ok(None);
            }
            Err(e) => tracing::warn!(error = %e, "plan not fetched; using the kept copy if any"),
        }
    }
    if cache.exists() {
        let plan = load_file(&cache)?;
        return Ok(Some((plan, PlanSource::Kept)));
    }
    Ok(None)
}
