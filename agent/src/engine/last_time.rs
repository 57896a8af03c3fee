//! The last session's peaks per exercise, kept in the agent's folder for the summary's
//! "against last time" (`last_session.json`: `{"shoulder_flexion": {"peak_deg": 105.0}}`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::events::LastTime;

/// The file in the agent's folder.
pub fn path(dir: &Path) -> PathBuf {
    dir.join("last_session.json")
}

/// The peaks kept, or none (no file, or one that cannot be read: it is only a comparison).
pub fn load(dir: &Path) -> BTreeMap<String, LastTime> {
    std::fs::read_to_string(path(dir))
        .ok()
        .and_then(|text| serde_json::from_str(&text).ok())
        .unwrap_or_default()
}

/// Keeps `peaks` as the last session's, over the earlier ones of the same exercises
/// (an exercise not done this time keeps its older peak).
pub fn save(dir: &Path, peaks: &BTreeMap<String, LastTime>) -> std::io::Result<()> {
    let mut all = load(dir);
    all.extend(peaks.iter().map(|(k, v)| (k.clone(), *v)));
    let text = serde_json::to_string_pretty(&all).map_err(std::io::Error::other)?;
    let tmp = dir.join("last_session.json.tmp");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path(dir))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peaks_are_kept_per_exercise() {
        let dir = tempfile::tempdir().unwrap();
        assert!(load(dir.path()).is_empty());
        let one = BTreeMap::from([
            ("shoulder_flexion".to_string(), LastTime { peak_deg: 100.0 }),
            ("elbow_flexion".to_string(), LastTime { peak_deg: 130.0 }),
        ]);
        save(dir.path(), &one).unwrap();
        let two = BTreeMap::from([("shoulder_flexion".to_string(), LastTime { peak_deg: 110.0 })]);
        save(dir.path(), &two).unwrap();
        let kept = load(dir.path());
        assert_eq!(kept["shoulder_flexion"].peak_deg, 110.0);
        assert_eq!(kept["elbow_flexion"].peak_deg, 130.0);
        std::fs::write(path(dir.path()), "not json").unwrap();
        assert!(load(dir.path()).is_empty());
    }
}
