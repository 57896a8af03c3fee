//! Security suite: every route of the server's own route table, called as every role,
//! against the access rule it was registered with; CSRF on every state-changing route;
//! security headers on every kind of response; session fixation; static-file path
//! traversal; device revocation; the route table against docs/api.md.
//!
//! The table comes from `telearm_server::route_table()`, which is built by the same calls
//! that build the router, so a new route is in this test the moment it exists.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeSet;
use std::net::SocketAddr;

use common::{Client, PASSWORD, TestApp, elbow_stream, raw_request, stream_session};
use telearm_server::store::Role;
use telearm_server::{Access, Config, RouteSpec, route_table};
use uuid::Uuid;

/// Who is calling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Caller {
    Anonymous,
    /// In the care team of the patient the path names.
    CareTeam,
    /// Another physician.
    OtherPhysician,
    /// An admin who is not in the care team.
    Admin,
    /// The patient's paired device (bearer token, no cookie).
    Device,
    /// The patient, through a patient-view link (cookie `telearm_patient_view`).
    Viewer,
}

const CALLERS: [Caller; 6] = [
    Caller::Anonymous,
    Caller::OtherPhysician,
    Caller::Admin,
    Caller::Device,
    Caller::Viewer,
    Caller::CareTeam,
];

/// Whether `caller` may use a route with `access`, and if not, the status it must get.
fn expected(access: Access, caller: Caller) -> Result<(), u16> {
    use Caller::*;
    match (access, caller) {
        (Access::Public, _) => Ok(()),
        (_, Anonymous) => Err(401),
        (Access::PatientView, Viewer) => Ok(()),
        (_, Viewer) => Err(401),
        (Access::Device, Device) => Ok(()),
        (Access::Device, _) => Err(401),
        // Patient-view routes take only a patient-view link's cookie (tests/patient_view.rs
        // covers the link holder); a physician's or a device's credentials are not one.
        (Access::PatientView, _) => Err(401),
        (_, Device) => Err(401),
        (Access::User, _) => Ok(()),
        (Access::CareTeam, CareTeam) => Ok(()),
        // 404, not 403: another physician cannot even learn that the id exists.
        (Access::CareTeam, _) => Err(404),
        (Access::Admin, Admin) => Ok(()),
        (Access::Admin, _) => Err(403),
    }
}

struct World {
    app: TestApp,
    care_team: Client,
    other: Client,
    admin: Client,
    device_token: String,
    patient: Uuid,
    device: Uuid,
    session: Uuid,
    link: Uuid,
    viewer_cookie: String,
}

async fn world() -> World {
    let app = TestApp::spawn().await;
    let mut care_team = app.user("alice", Role::Physician).await;
    let other = app.user("bob", Role::Physician).await;
    let admin = app.user("root", Role::Admin).await;
    let patient = care_team.create_patient("Ana").await;
    let (device, device_token) = care_team.pair(patient).await;
    let session = stream_session(app.addr(), &device_token, &elbow_stream(500, 90.0), 0).await;
    // A third physician, whom the care team adds when the care-team route is exercised.
    app.user("carol", Role::Physician).await;
    let r = care_team
        .post_json(
            &format!("/api/v1/patients/{patient}/patient-view-links"),
            &serde_json::json!({}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let link: Uuid = r.json()["id"].as_str().unwrap().parse().unwrap();
    let mut viewer = Client::new(app.addr());
    let r = viewer
        .post_json(
            "/api/v1/patient-view/open",
            &serde_json::json!({"token": r.json()["token"]}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let viewer_cookie = viewer.cookie.clone().unwrap();
    assert!(
        viewer_cookie.starts_with("telearm_patient_view="),
        "{viewer_cookie}"
    );
    World {
        app,
        care_team,
        other,
        admin,
        device_token,
        patient,
        device,
        session,
        link,
        viewer_cookie,
    }
}

/// A body the route accepts, so that what answers is the access check, not the parser.
fn valid_body(path: &str) -> serde_json::Value {
    let p = path.trim_start_matches("/api/v1");
    match p {
        "/auth/login" => serde_json::json!({"username": "nobody", "password": "wrong"}),
        "/patients" => serde_json::json!({"display_name": "New patient"}),
        "/pair" => serde_json::json!({"code": "AAAA-AAAA", "device_name": "pc"}),
        "/patient-view/open" => serde_json::json!({"token": "0".repeat(64)}),
        _ if p.ends_with("/care-team") => serde_json::json!({"username": "carol"}),
        _ if p.ends_with("/prescriptions") => serde_json::json!({
            "exercises": ["elbow_flexion"], "target_repetitions": 10, "sessions_per_week": 3,
            "targets": [{"joint": "elbow_flexion", "min_deg": 0, "max_deg": 120}]
        }),
        _ if p.ends_with("/clinical") => serde_json::json!({
            "diagnosis": "stroke", "icd10": "I63.9", "affected_side": "left",
            "dominant_side": "right", "language": "es"
        }),
        _ if p.ends_with("/notes") => serde_json::json!({"body": "doing well"}),
        "/patient-view/quickdash" => {
            serde_json::json!({"answers": [2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2]})
        }
        "/patient-view/pain" => serde_json::json!({"phase": "after", "score": 3}),
        "/patient-view/language" => serde_json::json!({"language": "es"}),
        _ => serde_json::json!({}),
    }
}

impl World {
    fn path(&self, spec: &RouteSpec) -> String {
        spec.path
            .replace("{patient_id}", &self.patient.to_string())
            .replace("{session_id}", &self.session.to_string())
            .replace("{device_id}", &self.device.to_string())
            .replace("{link_id}", &self.link.to_string())
    }

    fn client(&self, caller: Caller) -> Option<&Client> {
        match caller {
            Caller::CareTeam => Some(&self.care_team),
            Caller::OtherPhysician => Some(&self.other),
            Caller::Admin => Some(&self.admin),
            Caller::Anonymous | Caller::Device | Caller::Viewer => None,
        }
    }

    /// Calls `spec` as `caller` (with the CSRF header when `csrf`); returns the status.
    async fn call(&self, spec: &RouteSpec, caller: Caller, csrf: bool) -> (u16, String) {
        let path = self.path(spec);
        let mut head = format!("{} {path} HTTP/1.1\r\n", spec.method);
        if let Some(c) = self.client(caller) {
            head.push_str(&format!("Cookie: {}\r\n", c.cookie.as_deref().unwrap()));
            if csrf {
                head.push_str(&format!("X-CSRF-Token: {}\r\n", c.csrf.as_deref().unwrap()));
            }
        }
        if caller == Caller::Viewer {
            head.push_str(&format!("Cookie: {}\r\n", self.viewer_cookie));
        }
        if caller == Caller::Device {
            head.push_str(&format!("Authorization: Bearer {}\r\n", self.device_token));
        }
        if spec.websocket {
            head.push_str(
                "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n\
                 Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n",
            );
        }
        let body = if spec.method == "POST" {
            head.push_str("Content-Type: application/json\r\n");
            valid_body(spec.path).to_string()
        } else {
            String::new()
        };
        raw_request(self.app.addr(), &head, body.as_bytes()).await
    }
}

/// Routes in the order they are exercised: the revocation last (it ends the device).
fn ordered_routes() -> Vec<RouteSpec> {
    let mut routes = route_table();
    routes.sort_by_key(|r| r.path.ends_with("/revoke"));
    routes
}

#[tokio::test]
async fn every_route_refuses_every_caller_its_access_rule_excludes() {
    let w = world().await;
    let routes = ordered_routes();
    assert!(routes.len() >= 25, "route table too small: {routes:?}");
    let mut failures = Vec::new();
    let mut checked = 0;
    for spec in &routes {
        for caller in CALLERS {
            // Logging out would end the caller's session for the rest of the test.
            if spec.path.ends_with("/logout") && caller != Caller::Anonymous {
                continue;
            }
            let (status, text) = w.call(spec, caller, true).await;
            checked += 1;
            let ok = match expected(spec.access, caller) {
                // Public routes judge the request itself (a wrong password is a 401, a
                // wrong pairing code a 400); no role is refused, nothing fails.
                Ok(()) if spec.access == Access::Public => status < 500 && status != 403,
                // Allowed: any answer but a refusal.
                Ok(()) => !matches!(status, 401 | 403 | 404) && status < 500,
                Err(want) => status == want,
            };
            if !ok {
                failures.push(format!(
                    "{} {} ({:?}) as {caller:?}: got {status}, want {:?}\n  {}",
                    spec.method,
                    spec.path,
                    spec.access,
                    expected(spec.access, caller),
                    text.lines().last().unwrap_or("")
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    eprintln!(
        "checked {checked} route x caller pairs over {} routes",
        routes.len()
    );

    // After the revocation (the last route above) the device is locked out.
    let ingest = routes.iter().find(|r| r.access == Access::Device).unwrap();
    assert_eq!(w.call(ingest, Caller::Device, false).await.0, 401);
}

#[tokio::test]
async fn every_state_changing_route_needs_the_csrf_header() {
    let w = world().await;
    let mut n = 0;
    for spec in ordered_routes() {
        // The physician's state-changing routes; patient-view routes are covered by
        // tests/patient_view.rs with the link's own session.
        if spec.method == "GET"
            || matches!(
                spec.access,
                Access::Public | Access::Device | Access::PatientView
            )
        {
            continue;
        }
        let (status, text) = w.call(&spec, Caller::CareTeam, false).await;
        assert_eq!(
            status, 403,
            "{} {} without X-CSRF-Token: {text}",
            spec.method, spec.path
        );
        assert!(text.contains("CSRF") || text.contains("csrf"), "{text}");
        n += 1;
    }
    assert!(n >= 6, "only {n} state-changing routes");
    // The caller's session still works with the header (nothing above logged it out).
    let me = Client {
        addr: w.app.addr(),
        cookie: w.care_team.cookie.clone(),
        csrf: w.care_team.csrf.clone(),
    };
    let mut me = me;
    assert_eq!(me.get("/api/v1/auth/me").await.status, 200);
}

#[tokio::test]
async fn security_headers_are_on_every_kind_of_response() {
    let w = world().await;
    let mut anon = Client::new(w.app.addr());
    let mut alice = Client {
        addr: w.app.addr(),
        cookie: w.care_team.cookie.clone(),
        csrf: w.care_team.csrf.clone(),
    };
    let responses = [
        ("health", anon.get("/healthz").await),
        ("401", anon.get("/api/v1/patients").await),
        ("json", alice.get("/api/v1/patients").await),
        (
            "csv",
            alice
                .get(&format!("/api/v1/sessions/{}/stream.csv", w.session))
                .await,
        ),
        ("app", anon.get("/").await),
        ("missing", anon.get("/no/such/file.js").await),
    ];
    for (what, r) in &responses {
        let csp = r
            .header("content-security-policy")
            .unwrap_or_else(|| panic!("{what}: no CSP"));
        for directive in [
            "default-src 'self'",
            "script-src 'self'",
            "frame-ancestors 'none'",
            "object-src 'none'",
        ] {
            assert!(
                csp.contains(directive),
                "{what}: CSP {csp:?} lacks {directive}"
            );
        }
        assert!(
            !csp.contains("unsafe-inline") && !csp.contains("unsafe-eval"),
            "{csp}"
        );
        assert_eq!(
            r.header("x-content-type-options"),
            Some("nosniff"),
            "{what}"
        );
        assert_eq!(r.header("x-frame-options"), Some("DENY"), "{what}");
        assert_eq!(r.header("referrer-policy"), Some("no-referrer"), "{what}");
        // Plain HTTP: no HSTS (tests/tls.rs checks it is there under HTTPS).
        assert_eq!(r.header("strict-transport-security"), None, "{what}");
    }
}

#[tokio::test]
async fn a_session_id_chosen_by_an_attacker_is_never_adopted() {
    let app = TestApp::spawn().await;
    telearm_server::admin::create_account(
        &app.server.db,
        "alice",
        "alice",
        Role::Physician,
        PASSWORD,
    )
    .await
    .unwrap();
    let planted = "telearm_session=0123456789abcdef0123456789abcdef";
    let mut victim = Client::new(app.addr());
    victim.cookie = Some(planted.to_owned());
    let r = victim
        .post_json(
            "/api/v1/auth/login",
            &serde_json::json!({"username": "alice", "password": PASSWORD}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let issued = victim.cookie.clone().unwrap();
    assert_ne!(issued, planted, "login kept the planted session id");
    assert!(issued.starts_with("telearm_session="), "{issued}");
    assert_eq!(victim.get("/api/v1/auth/me").await.status, 200);
    let mut attacker = Client::new(app.addr());
    attacker.cookie = Some(planted.to_owned());
    assert_eq!(attacker.get("/api/v1/auth/me").await.status, 401);
    // A second login gives a new session id again (no reuse of the first).
    let mut again = Client::new(app.addr());
    again
        .post_json(
            "/api/v1/auth/login",
            &serde_json::json!({"username": "alice", "password": PASSWORD}),
        )
        .await;
    assert_ne!(again.cookie, victim.cookie);
}

#[tokio::test]
async fn static_files_cannot_escape_the_web_directory() {
    let dir = tempfile::tempdir().unwrap();
    let web = dir.path().join("web");
    std::fs::create_dir(&web).unwrap();
    std::fs::write(web.join("index.html"), "<!doctype html><title>app</title>").unwrap();
    std::fs::write(dir.path().join("secret.txt"), "TOP-SECRET-PATIENT-DATA").unwrap();
    let mut config = Config::new(dir.path().join("t.db"));
    config.listen = SocketAddr::from(([127, 0, 0, 1], 0));
    config.web_dir = Some(web);
    let server = telearm_server::spawn(config).await.unwrap();
    for attack in [
        "/../secret.txt",
        "/%2e%2e/secret.txt",
        "/%2E%2E%2Fsecret.txt",
        "/..%2fsecret.txt",
        "/assets/../../secret.txt",
        "/%2e%2e%5csecret.txt",
        "/....//secret.txt",
        "//secret.txt",
        "/%00/../secret.txt",
    ] {
        let (status, text) =
            raw_request(server.addr, &format!("GET {attack} HTTP/1.1\r\n"), b"").await;
        assert!(
            !text.contains("TOP-SECRET"),
            "{attack}: leaked the file outside the web dir ({status})"
        );
        assert!(status < 500, "{attack}: {status}");
    }
    let (status, text) = raw_request(server.addr, "GET / HTTP/1.1\r\n", b"").await;
    assert_eq!(status, 200);
    assert!(text.contains("<title>app</title>"));
    server.shutdown().await.unwrap();
}

/// Method + path with parameters normalised to `{}`, `/api/v1` included.
fn normalise(method: &str, path: &str) -> String {
    let mut out = String::new();
    let mut in_param = false;
    for c in path.chars() {
        match c {
            '{' => {
                in_param = true;
                out.push_str("{}");
            }
            '}' => in_param = false,
            _ if in_param => {}
            _ => out.push(c),
        }
    }
    format!("{method} {out}")
}

#[test]
fn docs_api_md_documents_exactly_the_routes_of_the_router() {
    let doc =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/api.md")).unwrap();
    // Rows of the route tables: "| `GET /patients/{id}` ...": paths relative to /api/v1,
    // except /healthz.
    let mut documented = BTreeSet::new();
    for line in doc.lines() {
        let Some(rest) = line.strip_prefix("| `") else {
            continue;
        };
        let Some((method, rest)) = rest.split_once(' ') else {
            continue;
        };
        if method != "GET" && method != "POST" {
            continue;
        }
        let path: String = rest
            .chars()
            .take_while(|c| *c != '`' && *c != '?' && *c != ' ')
            .collect();
        let full = if path == "/healthz" {
            path
        } else {
            format!("/api/v1{path}")
        };
        documented.insert(normalise(method, &full));
    }
    let served: BTreeSet<String> = route_table()
        .iter()
        .map(|r| normalise(r.method, r.path))
        .collect();
    let undocumented: Vec<_> = served.difference(&documented).collect();
    let stale: Vec<_> = documented.difference(&served).collect();
    assert!(
        undocumented.is_empty() && stale.is_empty(),
        "docs/api.md is out of date.\n  served but not documented: {undocumented:?}\n  \
         documented but not served: {stale:?}"
    );
}
