//! The app's files, embedded in the binary at build time (agent/build.rs embeds
//! `web/dist`): `app.html` at `/`, its scripts and styles under `/assets/`. Nothing is
//! read from disk or the network at run time, so the app works offline.

use axum::http::{HeaderValue, StatusCode, Uri, header};
use axum::response::{IntoResponse, Response};

include!(concat!(env!("OUT_DIR"), "/web_assets.rs"));

/// The embedded file at `path` (relative to `web/dist`).
pub fn file(path: &str) -> Option<&'static [u8]> {
    EMBEDDED
        .iter()
        .find(|(p, _)| *p == path)
        .map(|(_, bytes)| *bytes)
}

/// The content type of a file name.
pub fn content_type(path: &str) -> &'static str {
    let ext = path.rsplit_once('.').map_or("", |(_, e)| e);
    match ext.to_ascii_lowercase().as_str() {
        "html" => "text/html; charset=utf-8",
        "js" | "mjs" => "text/javascript; charset=utf-8",
        "css" => "text/css; charset=utf-8",
        "json" | "map" => "application/json",
        "svg" => "image/svg+xml",
        "png" => "image/png",
        "jpg" | "jpeg" => "image/jpeg",
        "webp" => "image/webp",
        "gif" => "image/gif",
        "ico" => "image/x-icon",
        "woff2" => "font/woff2",
        "woff" => "font/woff",
        "ttf" => "font/ttf",
        "wasm" => "application/wasm",
        "glb" => "model/gltf-binary",
        "gltf" => "model/gltf+json",
        "mp3" => "audio/mpeg",
        "ogg" => "audio/ogg",
        "wav" => "audio/wav",
        "txt" => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

/// What `/` shows when the binary was built without the web app.
const NOT_BUILT: &str = "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
<title>telearm</title><link rel=\"icon\" href=\"data:,\"></head><body>\
<h1>The telearm app is not part of this build</h1>\
<p>This telearm-agent was built without the web app. To include it, run \
<code>npm ci &amp;&amp; npm run build</code> in the <code>web/</code> folder, then build the \
agent again (<code>cargo build -p telearm-agent</code>).</p>\
<p>The command-line tools work without it: <code>telearm-agent --help</code>.</p>\
</body></html>\n";

/// `GET /`: the app's page (never cached: a new build must show at the next start).
pub async fn index() -> Response {
    match file("app.html") {
        Some(bytes) => (
            [
                (
                    header::CONTENT_TYPE,
                    HeaderValue::from_static(content_type("app.html")),
                ),
                (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
            ],
            bytes,
        )
            .into_response(),
        None => (
            [
                (
                    header::CONTENT_TYPE,
                    HeaderValue::from_static("text/html; charset=utf-8"),
                ),
                (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
            ],
            NOT_BUILT,
        )
            .into_response(),
    }
}

/// `GET /assets/...`: file names carry a content hash (Vite), so they are cached for good.
pub async fn asset(uri: Uri) -> Response {
    let path = uri.path().trim_start_matches('/');
    match file(path) {
        Some(bytes) if path.starts_with("assets/") => (
            [
                (
                    header::CONTENT_TYPE,
                    HeaderValue::from_static(content_type(path)),
                ),
                (
                    header::CACHE_CONTROL,
                    HeaderValue::from_static("public, max-age=31536000, immutable"),
                ),
            ],
            bytes,
        )
            .into_response(),
        _ => (StatusCode::NOT_FOUND, "not found").into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn content_types_follow_the_extension() {
        assert_eq!(
            content_type("assets/app-1a2b.js"),
            "text/javascript; charset=utf-8"
        );
        assert_eq!(content_type("assets/app.CSS"), "text/css; charset=utf-8");
        assert_eq!(content_type("app.html"), "text/html; charset=utf-8");
        assert_eq!(content_type("assets/arm.glb"), "model/gltf-binary");
        assert_eq!(content_type("assets/noext"), "application/octet-stream");
    }

    #[test]
    fn every_embedded_file_is_the_one_on_disk() {
        // The table is what build.rs found in web/dist; each entry is that file's bytes.
        let dist = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../web/dist");
        for (path, bytes) in EMBEDDED {
            if let Ok(on_disk) = std::fs::read(dist.join(path)) {
                assert_eq!(on_disk.as_slice(), *bytes, "{path}");
            }
        }
        assert_eq!(file("../Cargo.toml"), None);
    }
}
