//! The editor's HTTP side: the page's three files, compiled into the binary, and its JSON API,
//! served one request at a time (saves never interleave) on 127.0.0.1.
//!
//! | request | answer |
//! |---|---|
//! | `GET /`, `/app.js`, `/app.css` | the page |
//! | `GET /api/session` | [`Session::overview`] |
//! | `GET /api/scene/<n>` | [`Session::scene`] |
//! | `POST /api/check` `{key, row, record}` | `{ok: true}` or `{error}` ([`Session::check`]) |
//! | `POST /api/save` `{files: [FileEdit]}` | `{saved: [Saved]}`; 409 / 422 `{refusal}` |
//!
//! Requests whose `Host` is not this address (a page elsewhere reaching the port by DNS
//! rebinding) are refused, and so are POSTs that are not `application/json` (which a page of
//! another origin cannot send without the browser asking first).

use std::io::Read as _;

use serde::Deserialize;
use tiny_http::{Header, Method, Response, Server};

use super::{EditedRow, FileEdit, Session};

const INDEX: &str = include_str!("page/index.html");
const APP_JS: &str = include_str!("page/app.js");
const APP_CSS: &str = include_str!("page/app.css");

/// The largest request body read (a label file of ~100 000 rows).
const MAX_BODY: u64 = 64 << 20;

/// Serve `session` on 127.0.0.1:`port` (0: a free port) until the process is stopped; prints
/// the page's address first.
///
/// # Errors
/// When the port cannot be bound.
pub fn serve(mut session: Session, port: u16) -> Result<(), String> {
    let server = Server::http(("127.0.0.1", port))
        .map_err(|e| format!("cannot listen on 127.0.0.1:{port}: {e}"))?;
    let addr = server
        .server_addr()
        .to_ip()
        .ok_or("the server has no IP address")?;
    {
        use std::io::Write as _;
        let mut out = std::io::stdout().lock();
        let _ = writeln!(
            out,
            "affmap label: editing the labels of {} at http://{addr}/ (Ctrl-C to stop)",
            session.file.display()
        );
        let _ = out.flush();
    }
    let hosts = [
        format!("127.0.0.1:{}", addr.port()),
        format!("localhost:{}", addr.port()),
    ];
    for mut req in server.incoming_requests() {
        let host_ok = req
            .headers()
            .iter()
            .find(|h| h.field.equiv("Host"))
            .is_some_and(|h| hosts.iter().any(|x| h.value.as_str() == x));
        let (status, ctype, body) = if host_ok {
            answer(&mut session, &mut req)
        } else {
            (403, "text/plain", "wrong Host for affmap label".to_owned())
        };
        let header = Header::from_bytes("Content-Type", format!("{ctype}; charset=utf-8"))
            .map_err(|()| "bad header".to_owned())?;
        let nocache = Header::from_bytes("Cache-Control", "no-store")
            .map_err(|()| "bad header".to_owned())?;
        let resp = Response::from_string(body)
            .with_status_code(status)
            .with_header(header)
            .with_header(nocache);
        // A browser that went away mid-answer is no reason to stop serving.
        let _ = req.respond(resp);
    }
    Ok(())
}

#[derive(Deserialize)]
struct CheckBody {
    key: usize,
    row: usize,
    record: EditedRow,
}

#[derive(Deserialize)]
struct SaveBody {
    files: Vec<FileEdit>,
}

fn json(v: &serde_json::Value) -> String {
    serde_json::to_string(v).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
}

fn answer(session: &mut Session, req: &mut tiny_http::Request) -> (u16, &'static str, String) {
    let url = req.url().split('?').next().unwrap_or("").to_owned();
    let error = |code: u16, m: String| {
        (
            code,
            "application/json",
            json(&serde_json::json!({ "error": m })),
        )
    };
    match (req.method(), url.as_str()) {
        (Method::Get, "/" | "/index.html") => (200, "text/html", INDEX.to_owned()),
        (Method::Get, "/app.js") => (200, "text/javascript", APP_JS.to_owned()),
        (Method::Get, "/app.css") => (200, "text/css", APP_CSS.to_owned()),
        (Method::Get, "/api/session") => match session.overview() {
            Ok(v) => (200, "application/json", json(&v)),
            Err(e) => error(500, e),
        },
        (Method::Get, u) if u.starts_with("/api/scene/") => {
            match u["/api/scene/".len()..].parse::<usize>() {
                Ok(n) => match session.scene(n) {
                    Ok(v) => (200, "application/json", json(&v)),
                    Err(e) => error(404, e),
                },
                Err(_) => error(404, format!("no scene {u}")),
            }
        }
        (Method::Post, "/api/check" | "/api/save") => {
            let is_json = req
                .headers()
                .iter()
                .find(|h| h.field.equiv("Content-Type"))
                .is_some_and(|h| h.value.as_str().starts_with("application/json"));
            if !is_json {
                return error(415, "POST bodies are application/json".into());
            }
            let mut body = String::new();
            if let Err(e) = req.as_reader().take(MAX_BODY).read_to_string(&mut body) {
                return error(400, format!("unreadable request body: {e}"));
            }
            if url == "/api/check" {
                match serde_json::from_str::<CheckBody>(&body) {
                    Ok(c) => match session.check(c.key, c.row, &c.record) {
                        Ok(()) => (
                            200,
                            "application/json",
                            json(&serde_json::json!({ "ok": true })),
                        ),
                        Err(e) => error(422, e),
                    },
                    Err(e) => error(400, format!("not a check request: {e}")),
                }
            } else {
                match serde_json::from_str::<SaveBody>(&body) {
                    Ok(s) => match session.save(&s.files) {
                        Ok(saved) => (
                            200,
                            "application/json",
                            json(&serde_json::json!({ "saved": saved })),
                        ),
                        Err(r) => (
                            if r.conflict { 409 } else { 422 },
                            "application/json",
                            json(&serde_json::json!({ "refusal": r, "error": r.message })),
                        ),
                    },
                    Err(e) => error(400, format!("not a save request: {e}")),
                }
            }
        }
        _ => (404, "text/plain", format!("no {url}")),
    }
}
