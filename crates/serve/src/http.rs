//! The HTTP side: the page, its script and three.js, all built into the
//! binary, and the way to the WebSocket. A request is read with `peek`, so that
//! a WebSocket upgrade reaches the handshake untouched.

use crate::ServeError;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// The page.
pub const INDEX_HTML: &str = include_str!("../web/index.html");
/// The page's script.
pub const VIEWER_JS: &str = include_str!("../web/viewer.js");
/// three.js r182 with its OrbitControls, one ES module (`scripts/vendor_three.sh`).
pub const THREE_JS: &str = include_str!("../web/three.module.min.js");

/// Largest request head accepted (bytes).
const MAX_HEAD: usize = 16 * 1024;

/// What became of a request.
#[derive(Debug, PartialEq, Eq)]
pub enum Route {
    /// `GET /ws` asking for a WebSocket: nothing was read yet.
    WebSocket,
    /// A file or an error status was sent.
    Answered,
}

/// The file at `path`: its type and body.
pub fn asset(path: &str) -> Option<(&'static str, &'static str)> {
    match path {
        "/" | "/index.html" => Some(("text/html; charset=utf-8", INDEX_HTML)),
        "/viewer.js" => Some(("text/javascript; charset=utf-8", VIEWER_JS)),
        "/three.module.min.js" => Some(("text/javascript; charset=utf-8", THREE_JS)),
        _ => None,
    }
}

/// Reads a request head and answers it, unless it asks for the WebSocket.
pub fn route(stream: &TcpStream) -> Result<Route, ServeError> {
    let mut buf = vec![0u8; MAX_HEAD];
    let deadline = Instant::now() + Duration::from_secs(5);
    let (len, path, method, upgrade) = loop {
        let n = stream.peek(&mut buf)?;
        if n == 0 {
            return Ok(Route::Answered);
        }
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf[..n]) {
            Ok(httparse::Status::Complete(len)) => {
                let upgrade = req.headers.iter().any(|h| {
                    h.name.eq_ignore_ascii_case("upgrade")
                        && String::from_utf8_lossy(h.value).eq_ignore_ascii_case("websocket")
                });
                let path = req
                    .path
                    .unwrap_or("/")
                    .split('?')
                    .next()
                    .unwrap_or("/")
                    .to_owned();
                break (len, path, req.method.unwrap_or("").to_owned(), upgrade);
            }
            Ok(httparse::Status::Partial) if n < MAX_HEAD && Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(2));
            }
            Ok(httparse::Status::Partial) => {
                return answer(
                    stream,
                    0,
                    "431 Request Header Fields Too Large",
                    "text/plain",
                    "request head too large or too slow\n",
                );
            }
            Err(e) => {
                return answer(
                    stream,
                    n,
                    "400 Bad Request",
                    "text/plain",
                    &format!("bad request: {e}\n"),
                );
            }
        }
    };
    if path == "/ws" {
        if method == "GET" && upgrade {
            return Ok(Route::WebSocket);
        }
        return answer(
            stream,
            len,
            "426 Upgrade Required",
            "text/plain",
            "/ws is a WebSocket\n",
        );
    }
    if method != "GET" && method != "HEAD" {
        return answer(
            stream,
            len,
            "405 Method Not Allowed",
            "text/plain",
            "only GET\n",
        );
    }
    if path == "/favicon.ico" {
        return answer(stream, len, "204 No Content", "image/x-icon", "");
    }
    match asset(&path) {
        Some((kind, body)) if method == "HEAD" => {
            answer_head(stream, len, "200 OK", kind, body.len())
        }
        Some((kind, body)) => answer(stream, len, "200 OK", kind, body),
        None => answer(
            stream,
            len,
            "404 Not Found",
            "text/plain",
            &format!("no such page: {path}\n"),
        ),
    }
}

/// Takes the `len` bytes of the request head off the socket and sends a reply.
fn answer(
    stream: &TcpStream,
    len: usize,
    status: &str,
    kind: &str,
    body: &str,
) -> Result<Route, ServeError> {
    answer_head(stream, len, status, kind, body.len())?;
    (&*stream).write_all(body.as_bytes())?;
    Ok(Route::Answered)
}

fn answer_head(
    stream: &TcpStream,
    len: usize,
    status: &str,
    kind: &str,
    body_len: usize,
) -> Result<Route, ServeError> {
    let mut head = vec![0u8; len];
    (&*stream).read_exact(&mut head)?;
    let reply = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {body_len}\r\nCache-Control: no-cache\r\nConnection: close\r\n\r\n"
    );
    (&*stream).write_all(reply.as_bytes())?;
    Ok(Route::Answered)
}
