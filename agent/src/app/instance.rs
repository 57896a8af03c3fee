//! One app per agent folder. A second start (the desktop icon clicked twice, a pairing
//! link opened while the app runs) opens the running app's page and exits, instead of a
//! second app on another port fighting the first for the board, the spool and the
//! calibration files.
//!
//! `app.lock` in the agent's folder is held (an exclusive `flock`) for as long as the app
//! runs; the kernel releases it when the process ends, crashed or not, so a stale lock
//! cannot keep the app from starting. `app.url` (readable by this user only: it holds
//! the page's token) says where the running app is.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::Write as _;
use std::os::unix::fs::OpenOptionsExt as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context as _;

/// How long a second start waits for the first to say where it is (it may be starting).
const WAIT_FOR_FIRST: Duration = Duration::from_secs(10);

/// The running app of this folder: holds the lock until dropped.
pub struct Instance {
    _lock: File,
    url_file: PathBuf,
}

pub enum Start {
    /// No app runs for this folder: this one is it.
    First(Instance),
    /// One runs, with this page address (token included).
    Running { url: String },
}

/// Claims the folder `dir` for this app, or finds the app that has it.
pub fn claim(dir: &Path) -> anyhow::Result<Start> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the agent's folder {}", dir.display()))?;
    let lock_path = dir.join("app.lock");
    let lock = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock_path)
        .with_context(|| format!("cannot open {}", lock_path.display()))?;
    let url_file = dir.join("app.url");
    match lock.try_lock() {
        Ok(()) => Ok(Start::First(Instance {
            _lock: lock,
            url_file,
        })),
        Err(TryLockError::WouldBlock) => {
            let deadline = Instant::now() + WAIT_FOR_FIRST;
            loop {
                if let Ok(url) = std::fs::read_to_string(&url_file) {
                    let url = url.trim().to_string();
                    if answers(&url) {
                        return Ok(Start::Running { url });
                    }
                }
                if Instant::now() >= deadline {
                    anyhow::bail!(
                        "the telearm app is already running for {} but does not answer: \
                         close its window and end the program telearm-agent (or restart \
                         the computer), then start it again",
                        dir.display()
                    );
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        }
        Err(TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("cannot lock {}", lock_path.display()))
        }
    }
}

/// The app at `url` answers its health check.
fn answers(url: &str) -> bool {
    let Some(base) = url
        .split("/?")
        .next()
        .filter(|b| b.starts_with("http://127.0.0.1:"))
    else {
        return false;
    };
    let agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(2)))
        .build()
        .new_agent();
    agent
        .get(format!("{base}/api/health"))
        .call()
        .is_ok_and(|r| r.status() == 200)
}

impl Instance {
    /// Says where this app is (`url`: the page address with its token).
    pub fn publish(&self, url: &str) -> anyhow::Result<()> {
        let tmp = self.url_file.with_extension("url.tmp");
        let mut f = OpenOptions::new()
            .create(true)
            .truncate(true)
            .write(true)
            .mode(0o600)
            .open(&tmp)
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        f.write_all(url.as_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, &self.url_file)
            .with_context(|| format!("cannot write {}", self.url_file.display()))
    }
}

impl Drop for Instance {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.url_file);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_claim_holds_the_folder_until_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let Start::First(first) = claim(dir.path()).unwrap() else {
            panic!("an empty folder is not free");
        };
        first.publish("http://127.0.0.1:9/?token=abc").unwrap();
        let mode = std::os::unix::fs::PermissionsExt::mode(
            &std::fs::metadata(dir.path().join("app.url"))
                .unwrap()
                .permissions(),
        );
        assert_eq!(mode & 0o777, 0o600, "the token is readable by others");
        drop(first);
        assert!(!dir.path().join("app.url").exists());
        assert!(matches!(claim(dir.path()).unwrap(), Start::First(_)));
    }
}
