//! The server's layers (docs/architecture.md, "Inside the server"): storage, domain, HTTP,
//! each calling only downwards, and no cycle among the crate's top-level modules.
//!
//! Reads `server/src/**/*.rs` (not `main.rs` and `bin/`, which are other crates), strips
//! comments and string literals, and collects every `crate::<module>` reference (also the
//! names in `use crate::{a, b::c}` groups). A file belongs to its top-level module
//! (`store/writer/merge.rs` is `store`); `super::` stays inside a module and is not an edge.
//! `crate::<item>` for an item of the crate root (`AppState`, `Config`, `spawn`, ...) is an
//! edge to the root, `lib`, which is the HTTP layer's composition point: it declares and
//! wires every module, so edges into it count for the layer rule but not for cycles.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Layers, lowest first: a module may use its own layer and those below it.
const LAYERS: [&str; 3] = ["storage", "domain", "http"];

/// Every top-level module of the crate and its layer (a new module must be added here).
const MODULES: &[(&str, &str)] = &[
    // Storage: all SQL (store/, with the ingest writer in store/writer/) and the chunk
    // encoding.
    ("store", "storage"),
    ("chunk", "storage"),
    // Domain: results computed from what is stored (ROM, sets, the field report; a
    // session's cached results, the plan in force).
    ("rom", "domain"),
    ("results", "domain"),
    // HTTP: the router (crate root), handlers and the transports behind them.
    ("lib", "http"),
    ("admin", "http"),
    ("auth", "http"),
    ("error", "http"),
    ("exercises", "http"),
    ("headers", "http"),
    ("ingest", "http"),
    ("live", "http"),
    ("patient_view", "http"),
    ("patients", "http"),
    ("progress", "http"),
    ("relay", "http"),
    ("reports", "http"),
    ("sessions", "http"),
    ("tls", "http"),
    ("web", "http"),
];

fn layer_of(module: &str) -> Option<usize> {
    let (_, layer) = MODULES.iter().find(|(m, _)| *m == module)?;
    LAYERS.iter().position(|l| l == layer)
}

fn rs_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rs_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The source without comments, string and char literals (each replaced by a space), so
/// that a doc link or a message naming a module is not an import.
fn code_only(src: &str) -> String {
    let b = src.as_bytes();
    let mut out = String::with_capacity(src.len());
    let mut i = 0;
    while i < b.len() {
        let rest = &src[i..];
        if rest.starts_with("//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if rest.starts_with("/*") {
            let mut depth = 0;
            while i < b.len() {
                if src[i..].starts_with("/*") {
                    depth += 1;
                    i += 2;
                } else if src[i..].starts_with("*/") {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
            out.push(' ');
        } else if let Some(hashes) = raw_string_start(rest) {
            // r"..." or r#"..."#
            let close = format!("\"{}", "#".repeat(hashes));
            i += 2 + hashes;
            match src[i..].find(&close) {
                Some(end) => i += end + close.len(),
                None => i = b.len(),
            }
            out.push(' ');
        } else if b[i] == b'"' {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                i += if b[i] == b'\\' { 2 } else { 1 };
            }
            i += 1;
            out.push(' ');
        } else if b[i] == b'\'' && char_literal_len(rest).is_some() {
            i += char_literal_len(rest).unwrap();
            out.push(' ');
        } else {
            let c = rest.chars().next().unwrap();
            out.push(c);
            i += c.len_utf8();
        }
    }
    out
}

/// `Some(number of #)` if `s` starts a raw string literal (`r"`, `r#"`, `br"`...).
fn raw_string_start(s: &str) -> Option<usize> {
    let s = s.strip_prefix('b').unwrap_or(s);
    let s = s.strip_prefix('r')?;
    let hashes = s.bytes().take_while(|&c| c == b'#').count();
    (s.as_bytes().get(hashes) == Some(&b'"')).then_some(hashes)
}

/// Length of a char literal at the start of `s` (`'x'`, `'\n'`, `'\u{..}'`), `None` for a
/// lifetime.
fn char_literal_len(s: &str) -> Option<usize> {
    let mut chars = s.char_indices().skip(1);
    let (_, c) = chars.next()?;
    if c == '\\' {
        let end = s[2..].find('\'')?;
        return Some(2 + end + 1);
    }
    let (j, close) = chars.next()?;
    (close == '\'').then_some(j + 1)
}

fn ident_at(s: &str) -> &str {
    let end = s
        .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .unwrap_or(s.len());
    &s[..end]
}

/// The names `crate::` is followed by in `code`: `crate::a::b` gives `a`, `crate::{a, b::c}`
/// gives `a` and `b`.
fn crate_refs(code: &str) -> Vec<String> {
    let mut refs = Vec::new();
    for (pos, _) in code.match_indices("crate::") {
        // `telearm_server::` or `my_crate::` is not this crate's root.
        if code[..pos]
            .chars()
            .next_back()
            .is_some_and(|c| c.is_ascii_alphanumeric() || c == '_')
        {
            continue;
        }
        let rest = code[pos + "crate::".len()..].trim_start();
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 0usize;
            let mut start = true;
            for (j, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => start = true,
                    c if start && (c.is_ascii_alphabetic() || c == '_') => {
                        refs.push(ident_at(&group[j..]).to_owned());
                        start = false;
                    }
                    c if c.is_whitespace() => {}
                    _ => start = false,
                }
            }
        } else {
            let name = ident_at(rest);
            if !name.is_empty() {
                refs.push(name.to_owned());
            }
        }
    }
    refs
}

/// Module -> the modules it references, each with the first file that does.
fn module_graph(src: &Path) -> BTreeMap<String, BTreeMap<String, String>> {
    let mut files = Vec::new();
    rs_files(src, &mut files);
    files.sort();
    let top_level: BTreeSet<String> = files
        .iter()
        .filter_map(|f| {
            let rel = f.strip_prefix(src).unwrap();
            let first = rel.components().next()?.as_os_str().to_str()?.to_owned();
            Some(first.trim_end_matches(".rs").to_owned())
        })
        .collect();
    let mut graph: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    for f in &files {
        let rel = f.strip_prefix(src).unwrap();
        let rel_s = rel.to_string_lossy().replace('\\', "/");
        if rel_s == "main.rs" || rel_s.starts_with("bin/") {
            continue;
        }
        let first = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_str()
            .unwrap();
        let module = first.trim_end_matches(".rs").to_owned();
        let code = code_only(&std::fs::read_to_string(f).unwrap());
        let edges = graph.entry(module.clone()).or_default();
        for r in crate_refs(&code) {
            let target = if top_level.contains(&r) && r != "main" && r != "bin" {
                r.clone()
            } else {
                "lib".to_owned()
            };
            if target != module {
                edges
                    .entry(target)
                    .or_insert_with(|| format!("{rel_s} uses crate::{r}"));
            }
        }
    }
    graph
}

/// Layer violations and cycles of the modules in `src` (empty if it is layered).
fn problems(src: &Path) -> Vec<String> {
    let graph = module_graph(src);
    let mut problems = Vec::new();
    for (m, edges) in &graph {
        let Some(lm) = layer_of(m) else {
            problems.push(format!(
                "module `{m}` has no layer in tests/layers.rs MODULES"
            ));
            continue;
        };
        for (n, why) in edges {
            if let Some(ln) = layer_of(n)
                && ln > lm
            {
                problems.push(format!(
                    "upward: {m} ({}) -> {n} ({}): {why}",
                    LAYERS[lm], LAYERS[ln]
                ));
            }
        }
    }
    // Cycles among modules, the crate root left out (see the file's doc).
    let nodes: Vec<&String> = graph.keys().filter(|m| *m != "lib").collect();
    let succ = |m: &str| -> Vec<&String> {
        graph
            .get(m)
            .map(|e| e.keys().filter(|n| *n != "lib").collect())
            .unwrap_or_default()
    };
    // Depth-first search; every back edge closes a cycle, reported with its path.
    #[derive(Clone, Copy, PartialEq)]
    enum Mark {
        New,
        Open,
        Done,
    }
    let mut mark: BTreeMap<&str, Mark> = nodes.iter().map(|m| (m.as_str(), Mark::New)).collect();
    fn visit<'a>(
        m: &'a str,
        succ: &dyn Fn(&str) -> Vec<&'a String>,
        mark: &mut BTreeMap<&'a str, Mark>,
        path: &mut Vec<&'a str>,
        cycles: &mut Vec<String>,
    ) {
        mark.insert(m, Mark::Open);
        path.push(m);
        for n in succ(m) {
            match mark.get(n.as_str()).copied().unwrap_or(Mark::Done) {
                Mark::New => visit(n, succ, mark, path, cycles),
                Mark::Open => {
                    let from = path.iter().position(|p| *p == n.as_str()).unwrap();
                    let mut c: Vec<&str> = path[from..].to_vec();
                    c.push(n);
                    cycles.push(format!("cycle: {}", c.join(" -> ")));
                }
                Mark::Done => {}
            }
        }
        path.pop();
        mark.insert(m, Mark::Done);
    }
    let mut cycles = Vec::new();
    for m in &nodes {
        if mark[m.as_str()] == Mark::New {
            visit(m, &succ, &mut mark, &mut Vec::new(), &mut cycles);
        }
    }
    problems.extend(cycles);
    problems
}

#[test]
fn server_modules_only_call_downwards_and_have_no_cycle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let problems = problems(&src);
    assert!(
        problems.is_empty(),
        "the server's layers are broken (docs/architecture.md, \"Inside the server\"):\n{}",
        problems.join("\n")
    );
}

#[test]
fn the_reference_scanner_sees_imports_and_not_comments_or_strings() {
    let code = code_only(
        "use crate::store::Db; // crate::http\n/* crate::web */ let s = \"crate::live\";\n\
         let c = '\"'; use crate::{rom::{self, SessionRom}, results, AppState};\n\
         fn f<'a>(x: &'a str) -> crate::error::Result<()> { r#\"crate::tls\"#; telearm_server::x }",
    );
    assert_eq!(
        crate_refs(&code),
        ["store", "rom", "results", "AppState", "error"]
    );
}
