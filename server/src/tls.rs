//! HTTPS and WSS: rustls (ring provider) in front of the same axum router.
//!
//! `--tls-cert`/`--tls-key` are read once at start ([`load_server_config`]); every error
//! names the file and says what to fix. [`TlsListener`] plugs into `axum::serve` like a
//! `TcpListener`, so graceful shutdown, the WebSocket endpoints and `ConnectInfo` work
//! unchanged. Handshakes run in their own tasks (bounded by [`HANDSHAKE_TIMEOUT`]) so a slow
//! or silent client never delays the others. A client that speaks plain HTTP to the TLS
//! port gets a short `400` that tells it to use `https://` instead of a broken handshake.

use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use rustls::ServerConfig;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_rustls::TlsAcceptor;
use tokio_rustls::server::TlsStream;

/// Time a client has to finish the TLS handshake after connecting.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// Handshaken connections waiting for `axum::serve` to take them.
const ACCEPT_QUEUE: usize = 128;
/// First byte of a TLS record carrying a handshake message (RFC 8446 §5.1, ContentType 22).
const TLS_HANDSHAKE_RECORD: u8 = 0x16;

/// Why the certificate or key cannot be used. Each message names the file and the fix.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error(
        "cannot read the TLS certificate {path}: {source} (check --tls-cert / TELEARM_TLS_CERT)"
    )]
    ReadCert { path: PathBuf, source: io::Error },
    #[error("cannot read the TLS private key {path}: {source} (check --tls-key / TELEARM_TLS_KEY)")]
    ReadKey { path: PathBuf, source: io::Error },
    #[error(
        "the TLS certificate {path} is not a PEM certificate chain ({reason}); it must hold \
         -----BEGIN CERTIFICATE----- blocks, the server's certificate first{hint}"
    )]
    BadCert {
        path: PathBuf,
        reason: String,
        hint: &'static str,
    },
    #[error(
        "the TLS private key {path} is not a PEM private key ({reason}); it must hold one \
         -----BEGIN PRIVATE KEY----- (or RSA/EC PRIVATE KEY) block, unencrypted{hint}"
    )]
    BadKey {
        path: PathBuf,
        reason: String,
        hint: &'static str,
    },
    #[error(
        "the TLS private key {key} does not belong to the certificate {cert}: give the key \
         that was made with this certificate (the first certificate in the file must be the \
         server's own)"
    )]
    KeyMismatch { cert: PathBuf, key: PathBuf },
    #[error("the TLS certificate {cert} with key {key} cannot be used: {source}")]
    Rejected {
        cert: PathBuf,
        key: PathBuf,
        source: rustls::Error,
    },
}

/// Reads the PEM certificate chain and private key and builds the server configuration
/// (TLS 1.2 and 1.3, ring provider, ALPN `http/1.1`, the only HTTP version served).
pub fn load_server_config(cert: &Path, key: &Path) -> Result<Arc<ServerConfig>, TlsError> {
    let cert_pem = std::fs::read(cert).map_err(|source| TlsError::ReadCert {
        path: cert.to_path_buf(),
        source,
    })?;
    let key_pem = std::fs::read(key).map_err(|source| TlsError::ReadKey {
        path: key.to_path_buf(),
        source,
    })?;
    // The most common mix-up: the two flags swapped.
    const SWAPPED: &str = "; are --tls-cert and --tls-key swapped?";
    let bad_cert = |reason: String| TlsError::BadCert {
        path: cert.to_path_buf(),
        reason,
        hint: if PrivateKeyDer::from_pem_slice(&cert_pem).is_ok() {
            SWAPPED
        } else {
            ""
        },
    };
    let chain = CertificateDer::pem_slice_iter(&cert_pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| bad_cert(e.to_string()))?;
    if chain.is_empty() {
        return Err(bad_cert("no certificate found".into()));
    }
    let private_key = PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| TlsError::BadKey {
        path: key.to_path_buf(),
        reason: e.to_string(),
        hint: if CertificateDer::from_pem_slice(&key_pem).is_ok() {
            SWAPPED
        } else {
            ""
        },
    })?;
    let provider = Arc::new(ring_provider());
    let rejected = |source: rustls::Error| match source {
        rustls::Error::InconsistentKeys(rustls::InconsistentKeys::KeyMismatch) => {
            TlsError::KeyMismatch {
                cert: cert.to_path_buf(),
                key: key.to_path_buf(),
            }
        }
        source => TlsError::Rejected {
            cert: cert.to_path_buf(),
            key: key.to_path_buf(),
            source,
        },
    };
    // `with_single_cert` parses the leaf certificate and compares its public key with the
    // private key's (rustls `CertifiedKey::keys_match`), so a wrong pair fails here, at
    // start, and not at the first client.
    let mut config = ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(rejected)?
        .with_no_client_auth()
        .with_single_cert(chain, private_key)
        .map_err(rejected)?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(config))
}

/// What the server accepts connections on: plain TCP, or TLS over it.
pub enum Incoming {
    Plain(TcpListener),
    Tls(TlsListener),
}

impl Incoming {
    /// TLS when a configuration is given (starts the handshake task), else plain.
    pub fn new(tcp: TcpListener, tls: Option<Arc<ServerConfig>>) -> io::Result<Incoming> {
        Ok(match tls {
            Some(config) => Incoming::Tls(TlsListener::new(tcp, config)?),
            None => Incoming::Plain(tcp),
        })
    }

    /// `axum::serve` with graceful shutdown on `signal`, handlers get
    /// `ConnectInfo<SocketAddr>` either way.
    pub async fn serve(
        self,
        router: axum::Router,
        signal: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> io::Result<()> {
        use axum::serve::ListenerExt;
        let app = router.into_make_service_with_connect_info::<SocketAddr>();
        match self {
            // No Nagle: acknowledgements are small writes, and Nagle can hold the second of
            // two until the client's delayed ACK (~40 ms). The TLS listener sets it too.
            Incoming::Plain(tcp) => {
                axum::serve(
                    tcp.tap_io(|s| {
                        let _ = s.set_nodelay(true);
                    }),
                    app,
                )
                .with_graceful_shutdown(signal)
                .await
            }
            // axum implements `ConnectInfo<SocketAddr>` for any listener wrapped in
            // `TapIo` (and only for its own `TcpListener` otherwise): hence the no-op tap.
            Incoming::Tls(tls) => {
                axum::serve(tls.tap_io(|_| {}), app)
                    .with_graceful_shutdown(signal)
                    .await
            }
        }
    }
}

/// rustls with the *ring* crypto provider. Chosen over aws-lc-rs (rustls' default) because
/// aws-lc-rs needs cmake and nasm and builds for minutes; rustls 0.23.48 deprecated this
/// function only because *ring* lacks the post-quantum hybrid key exchange
/// (X25519MLKEM768): connections use classical X25519/P-256 key exchange, as every
/// browser did until 2024.
#[allow(deprecated)]
fn ring_provider() -> rustls::crypto::CryptoProvider {
    rustls::crypto::ring::default_provider()
}

/// A TLS listener for `axum::serve`: accepts TCP connections, completes the handshake in a
/// task per connection, and hands finished connections to the server. Dropping it (when
/// `axum::serve` shuts down) stops accepting and abandons unfinished handshakes.
pub struct TlsListener {
    ready: mpsc::Receiver<(TlsStream<TcpStream>, SocketAddr)>,
    local_addr: SocketAddr,
    accept_task: tokio::task::JoinHandle<()>,
}

impl TlsListener {
    /// Starts accepting on `tcp` (must be called inside a tokio runtime).
    pub fn new(tcp: TcpListener, config: Arc<ServerConfig>) -> io::Result<TlsListener> {
        let local_addr = tcp.local_addr()?;
        let (tx, ready) = mpsc::channel(ACCEPT_QUEUE);
        let accept_task = tokio::spawn(accept_loop(tcp, TlsAcceptor::from(config), tx));
        Ok(TlsListener {
            ready,
            local_addr,
            accept_task,
        })
    }
}

impl Drop for TlsListener {
    fn drop(&mut self) {
        self.accept_task.abort();
    }
}

impl axum::serve::Listener for TlsListener {
    type Io = TlsStream<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.ready.recv().await {
            Some(conn) => conn,
            // The accept task only ends when this listener is dropped; never resolve.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> io::Result<Self::Addr> {
        Ok(self.local_addr)
    }
}

async fn accept_loop(
    tcp: TcpListener,
    acceptor: TlsAcceptor,
    ready: mpsc::Sender<(TlsStream<TcpStream>, SocketAddr)>,
) {
    loop {
        let (stream, peer) = match tcp.accept().await {
            Ok(conn) => conn,
            Err(e) => {
                // As axum's own TCP listener does: per-connection errors are retried at
                // once, others (e.g. out of file descriptors) after a pause.
                if !is_connection_error(&e) {
                    tracing::error!(error = %e, "accept failed; retrying in 1 s");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
                continue;
            }
        };
        let acceptor = acceptor.clone();
        let ready = ready.clone();
        tokio::spawn(async move {
            match tokio::time::timeout(HANDSHAKE_TIMEOUT, handshake(&acceptor, stream)).await {
                Ok(Ok(Some(tls))) => {
                    let _ = ready.send((tls, peer)).await;
                }
                Ok(Ok(None)) => tracing::debug!(%peer, "plain HTTP on the TLS port refused"),
                Ok(Err(e)) => tracing::debug!(%peer, error = %e, "TLS handshake failed"),
                Err(_) => tracing::debug!(%peer, "TLS handshake timed out"),
            }
        });
    }
}

fn is_connection_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
    )
}

/// The TLS handshake, or `None` after answering a plain-HTTP client.
async fn handshake(
    acceptor: &TlsAcceptor,
    stream: TcpStream,
) -> io::Result<Option<TlsStream<TcpStream>>> {
    // Live samples are small writes: do not let Nagle's algorithm hold them back.
    stream.set_nodelay(true)?;
    let mut first = [0u8; 1];
    if stream.peek(&mut first).await? == 1 && first[0] != TLS_HANDSHAKE_RECORD {
        refuse_plain_http(stream).await?;
        return Ok(None);
    }
    acceptor.accept(stream).await.map(Some)
}

/// Answers a plain-HTTP request with `400` and closes. The request is read first and the
/// socket drained after our FIN, so the kernel does not reset the connection (which would
/// discard the answer) because of unread data.
async fn refuse_plain_http(mut stream: TcpStream) -> io::Result<()> {
    const BODY: &str = "This telearm server speaks HTTPS only: use https:// in the address.\n";
    let mut buf = [0u8; 4096];
    let _ = stream.read(&mut buf).await?;
    let answer = format!(
        "HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain; charset=utf-8\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n{BODY}",
        BODY.len()
    );
    stream.write_all(answer.as_bytes()).await?;
    stream.shutdown().await?;
    while stream.read(&mut buf).await? > 0 {}
    Ok(())
}
