//! Static files of the web app, served for every path the API does not claim: from
//! `--web-dir` when given, else the copy of `web/dist` embedded at build time (build.rs).
//! Paths are resolved inside the directory only (no `..`, no absolute paths); unknown
//! paths without an extension get `index.html` (client-side routing).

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
            Some((path, bytes)) => {
                let mut resp = bytes.into_response();
                resp.headers_mut().insert(
                    header::CONTENT_TYPE,
                    HeaderValue::from_static(content_type(Path::new(path))),
                );
                resp
            }
            None => StatusCode::NOT_FOUND.into_response(),
        };
    };
    let Some(file) = resolve(root, uri.path()) else {
        return StatusCode::NOT_FOUND.into_response();
    };
    match tokio::fs::read(&file).await {
        Ok(bytes) => {
            let mut resp = bytes.into_response();
            resp.headers_mut().insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static(content_type(&file)),
            );
            resp
        }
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
}
