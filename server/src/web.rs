//! Static files of the web app, served for every path the API does not claim: from
//! `--web-dir` when given, else the copy of `web/dist` embedded at build time (build.rs).
//! Paths are resolved inside the directory only (no `..`, no absolute paths); unknown
//! paths without an extension get `index.html` (client-side routing).
//!
//! Caching ([`cache_control`]): Vite names every built asset by its content hash
//! (`assets/index-<hash>.js`), so a file under `assets/` never changes under its name and
//! is served `public, max-age=31536000, immutable` (one year, RFC 9111 §5.2.2.1; the
//! `immutable` extension of RFC 8246 stops reload revalidation). Everything else, above all
//! `index.html`, which names the current hashes, is `no-cache`: the browser revalidates
//! every time, so an upgraded server reaches every browser on the next load.

use std::path::{Component, Path, PathBuf};

use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, Uri, header};
use axum::response::{IntoResponse, Response};

use crate::AppState;

fn content_type(path: &Path) -> &'static str {
    match path.extension().and_then(|e| e.to_str()).unwrap_or("") {
        "html" => "text/html; charset=utf-8",
        "js" | "mjs" => "text/javascript; charset=utf-8",
        "css" => "text/css; charset=utf-8",
        "json" => "application/json",
        "svg" => "image/svg+xml",
        "png" => "image/png",
        "wasm" => "application/wasm",
        "glb" => "model/gltf-binary",
        _ => "application/octet-stream",
    }
}

/// `Cache-Control` for a served file, by its path relative to the app's root (the file
/// actually served, so the `index.html` fallback for an unknown path is never immutable).
pub fn cache_control(served: &str) -> &'static str {
    if served.starts_with("assets/") && served.len() > "assets/".len() {
        "public, max-age=31536000, immutable"
    } else {
        "no-cache"
    }
}

fn file_response(bytes: impl IntoResponse, served: &str) -> Response {
    let mut resp = bytes.into_response();
    let headers = resp.headers_mut();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(content_type(Path::new(served))),
    );
    headers.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static(cache_control(served)),
    );
    resp
}

/// The file for a request path, if it stays inside `root`.
pub fn resolve(root: &Path, uri_path: &str) -> Option<PathBuf> {
    let rel = Path::new(uri_path.trim_start_matches('/'));
    let mut out = root.to_path_buf();
    for c in rel.components() {
        match c {
            Component::Normal(p) => out.push(p),
            Component::CurDir => {}
            _ => return None,
        }
    }
    if rel.as_os_str().is_empty() || rel.extension().is_none() && !out.is_file() {
        out = root.join("index.html");
    }
    Some(out)
}

mod embedded {
    include!(concat!(env!("OUT_DIR"), "/web_assets.rs"));
}

/// Whether this binary carries a built web app.
pub fn has_embedded_app() -> bool {
    embedded::EMBEDDED.iter().any(|(p, _)| *p == "index.html")
}

/// The embedded file for a request path: the same rules as [`resolve`], without the
/// file system (no `..`; unknown paths without an extension get `index.html`).
fn embedded_file(uri_path: &str) -> Option<(&'static str, &'static [u8])> {
    let rel = Path::new(uri_path.trim_start_matches('/'));
    let mut parts = Vec::new();
    for c in rel.components() {
        match c {
            Component::Normal(p) => parts.push(p.to_string_lossy().into_owned()),
            Component::CurDir => {}
            _ => return None,
        }
    }
    let key = parts.join("/");
    let find = |k: &str| {
        embedded::EMBEDDED
            .iter()
            .find(|(p, _)| *p == k)
            .map(|(p, b)| (*p, *b))
    };
    match find(&key) {
        Some(hit) => Some(hit),
        None if key.is_empty() || rel.extension().is_none() => find("index.html"),
        None => None,
    }
}

/// Fallback handler: serves `--web-dir` if configured, else the embedded app, else 404.
pub async fn serve_static(State(state): State<AppState>, uri: Uri) -> Response {
    let Some(root) = state.config.web_dir.as_deref() else {
        return match embedded_file(uri.path()) {
            Some((path, bytes)) => file_response(bytes, path),
            None => StatusCode::NOT_FOUND.into_response(),
        };
    };
    let Some(file) = resolve(root, uri.path()) else {
        return StatusCode::NOT_FOUND.into_response();
    };
    // the served file relative to the root, with '/' separators (for cache_control)
    let served = file
        .strip_prefix(root)
        .map(|p| {
            p.components()
                .map(|c| c.as_os_str().to_string_lossy())
                .collect::<Vec<_>>()
                .join("/")
        })
        .unwrap_or_default();
    match tokio::fs::read(&file).await {
        Ok(bytes) => file_response(bytes, &served),
        Err(_) => StatusCode::NOT_FOUND.into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolve_stays_inside_root() {
        let root = Path::new("/srv/web");
        assert_eq!(
            resolve(root, "/app.js"),
            Some(PathBuf::from("/srv/web/app.js"))
        );
        assert_eq!(
            resolve(root, "/"),
            Some(PathBuf::from("/srv/web/index.html"))
        );
        assert_eq!(
            resolve(root, "/patients/42"),
            Some(PathBuf::from("/srv/web/index.html"))
        );
        assert_eq!(resolve(root, "/../etc/passwd"), None);
        assert_eq!(resolve(root, "/a/../../b.js"), None);
    }

    #[test]
    fn hashed_assets_are_immutable_and_the_shell_is_revalidated() {
        let year = "public, max-age=31536000, immutable";
        assert_eq!(cache_control("assets/index-BxQ3f9aZ.js"), year);
        assert_eq!(cache_control("assets/three-Cz81kq.js"), year);
        assert_eq!(cache_control("index.html"), "no-cache");
        assert_eq!(cache_control("favicon.ico"), "no-cache");
        assert_eq!(cache_control("assets/"), "no-cache");
        assert_eq!(cache_control(""), "no-cache");
    }

    /// GET over loopback, returns (status line, Cache-Control value).
    async fn get(addr: std::net::SocketAddr, path: &str) -> (String, Option<String>) {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        let req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
        s.write_all(req.as_bytes()).await.unwrap();
        let mut raw = Vec::new();
        s.read_to_end(&mut raw).await.unwrap();
        let text = String::from_utf8_lossy(&raw).into_owned();
        let head = text.split("\r\n\r\n").next().unwrap_or("").to_owned();
        let status = head.lines().next().unwrap_or("").to_owned();
        let cc = head
            .lines()
            .filter_map(|l| l.split_once(':'))
            .find(|(k, _)| k.eq_ignore_ascii_case("cache-control"))
            .map(|(_, v)| v.trim().to_owned());
        (status, cc)
    }

    #[tokio::test]
    async fn served_files_carry_their_cache_headers() {
        let dir = std::env::temp_dir().join(format!("telearm-web-cache-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("assets")).unwrap();
        std::fs::write(dir.join("index.html"), "<!doctype html>").unwrap();
        std::fs::write(dir.join("assets/app-1a2b3c.js"), "export {}").unwrap();
        let mut config = crate::Config::new(dir.join("t.db"));
        config.listen = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
        config.web_dir = Some(dir.clone());
        let server = crate::spawn(config).await.unwrap();
        let year = Some("public, max-age=31536000, immutable".to_owned());
        let no_cache = Some("no-cache".to_owned());
        let (status, cc) = get(server.addr, "/assets/app-1a2b3c.js").await;
        assert!(status.contains(" 200 "), "{status}");
        assert_eq!(cc, year);
        for shell in ["/", "/index.html", "/patients/7"] {
            let (status, cc) = get(server.addr, shell).await;
            assert!(status.contains(" 200 "), "{shell}: {status}");
            assert_eq!(cc, no_cache, "{shell}");
        }
        // an extension-less miss under assets/ gets the shell, which must not be immutable
        assert_eq!(get(server.addr, "/assets/missing").await.1, no_cache);
        assert!(
            get(server.addr, "/assets/gone.js")
                .await
                .0
                .contains(" 404 ")
        );
        server.shutdown().await.unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
