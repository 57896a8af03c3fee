// Migrations are embedded with `sqlx::migrate!("../migrations/sqlite")` and
// `("../migrations/postgres")`; rebuild when they change.
//
// The built web app (`web/dist`, made by `npm run build` in web/) is embedded too when it
// exists at build time, so a release binary is the whole deployment; `--web-dir` still
// overrides it. Without a built app the table is empty and the server says so.
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

fn collect(dir: &Path, root: &Path, out: &mut Vec<(String, PathBuf)>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<_> = entries.filter_map(Result::ok).collect();
    entries.sort_by_key(|e| e.file_name());
    for entry in entries {
        let path = entry.path();
        if path.is_dir() {
            collect(&path, root, out);
        } else if let Ok(rel) = path.strip_prefix(root) {
            let rel = rel.to_string_lossy().replace('\\', "/");
            out.push((rel, path.canonicalize().unwrap_or(path.clone())));
        }
    }
}

fn main() {
    println!("cargo:rerun-if-changed=../migrations/sqlite");
    println!("cargo:rerun-if-changed=../migrations/postgres");
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_default());
    let dist = manifest.join("../web/dist");
    println!("cargo:rerun-if-changed=../web/dist");
    let mut files = Vec::new();
    collect(&dist, &dist, &mut files);
    // Every embedded file too (a directory entry alone is checked by its contents' mtimes,
    // which a rebuilt app with the same file names may not change).
    for (_, path) in &files {
        println!("cargo:rerun-if-changed={}", path.display());
    }
    println!("cargo:rerun-if-changed=../web/dist/assets");
    let mut code =
        String::from("/// Files of the web app embedded at build time: (path, bytes).\n");
    code.push_str("pub static EMBEDDED: &[(&str, &[u8])] = &[\n");
    for (rel, path) in &files {
        let _ = writeln!(
            code,
            "    ({rel:?}, include_bytes!({:?})),",
            path.display().to_string()
        );
    }
    code.push_str("];\n");
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap_or_default()).join("web_assets.rs");
    // Rewrite only on change, so an unchanged app does not recompile the server.
    if std::fs::read_to_string(&out).ok().as_deref() != Some(code.as_str())
        && let Err(e) = std::fs::write(&out, code)
    {
        println!("cargo:warning=cannot write {}: {e}", out.display());
    }
}
