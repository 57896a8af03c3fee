//! A real `nats-server` (Debian package `nats-server`, scripts/setup.sh installs it) on a
//! free loopback port, for the live relay tests; killed when dropped.
#![allow(clippy::unwrap_used, clippy::expect_used, dead_code)]

use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct NatsServer {
    child: Option<Child>,
    pub port: u16,
}

/// The `nats-server` binary: `$NATS_SERVER`, else on PATH, else Debian's /usr/sbin one.
fn binary() -> String {
    if let Ok(b) = std::env::var("NATS_SERVER")
        && !b.is_empty()
    {
        return b;
    }
    for dir in std::env::var("PATH").unwrap_or_default().split(':') {
        let p = std::path::Path::new(dir).join("nats-server");
        if p.is_file() {
            return p.display().to_string();
        }
    }
    for p in ["/usr/sbin/nats-server", "/usr/bin/nats-server"] {
        if std::path::Path::new(p).is_file() {
            return p.to_owned();
        }
    }
    panic!("nats-server not found (apt-get install nats-server, or bash scripts/setup.sh)");
}

/// A loopback port nothing listens on (just now).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl NatsServer {
    /// Starts on a free port and waits until it accepts connections.
    pub fn start() -> NatsServer {
        NatsServer::start_on(free_port())
    }

    /// Starts on `port` (e.g. again after [`NatsServer::stop`]).
    pub fn start_on(port: u16) -> NatsServer {
        let child = Command::new(binary())
            .args(["-a", "127.0.0.1", "-p", &port.to_string()])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let server = NatsServer {
            child: Some(child),
            port,
        };
        let deadline = Instant::now() + Duration::from_secs(10);
        while TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                Instant::now() < deadline,
                "nats-server did not listen on {port}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        server
    }

    pub fn url(&self) -> String {
        format!("nats://127.0.0.1:{}", self.port)
    }

    /// Kills it (SIGKILL: like a crash) and waits until it is gone.
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for NatsServer {
    fn drop(&mut self) {
        self.stop();
    }
}
