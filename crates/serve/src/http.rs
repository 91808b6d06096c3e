//! The HTTP side: the page, its script and three.js, all built into the
//! binary, the way to the WebSocket, and the [`Gate`] every request passes
//! first. A request is read with `peek`, so that a WebSocket upgrade reaches
//! the handshake untouched.
//!
//! The gate is what keeps other web pages out (docs/serve.md, "Who may
//! connect"): a page the user visits can open a socket to 127.0.0.1 or have
//! its own name resolve there (DNS rebinding), so a request must name this
//! server in `Host`, a browser's `Origin` must be this server's, and the page
//! and the WebSocket need the run's token (in the query, or the cookie the
//! page got with it).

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

/// How long a client may take to send its request head.
const HEAD_TIMEOUT: Duration = Duration::from_secs(5);

/// Headers on every answer: no type sniffing, no framing by other sites, and
/// the token in the address never sent on as a referrer.
const SAFE_HEADERS: &str = "X-Content-Type-Options: nosniff\r\nX-Frame-Options: DENY\r\nContent-Security-Policy: frame-ancestors 'none'\r\nReferrer-Policy: no-referrer\r\nCache-Control: no-store\r\n";

/// What became of a request.
#[derive(Debug, PartialEq, Eq)]
pub enum Route {
    /// `GET /ws` asking for a WebSocket, through the gate: nothing was read yet.
    WebSocket,
    /// A file or an error status was sent.
    Answered,
    /// The gate refused it (403 sent); why, for the log.
    Refused(String),
}

/// Who may use the server: requests that name it (`Host`), come from its own
/// page or from no browser (`Origin`), and, where it has one, carry its token.
#[derive(Clone, Debug)]
pub struct Gate {
    port: u16,
    token: Option<String>,
}

impl Gate {
    /// The gate of a server on 127.0.0.1:`port`; `token` None lets anyone on
    /// this machine in (`micelle serve --no-token`).
    pub fn new(port: u16, token: Option<String>) -> Gate {
        Gate { port, token }
    }

    /// A fresh token from the system's random source: 128 bits, hex.
    pub fn random_token() -> Result<String, ServeError> {
        let mut bytes = [0u8; 16];
        getrandom::fill(&mut bytes)
            .map_err(|e| ServeError::Stopped(format!("no random token: {e}")))?;
        Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
    }

    /// The run's token, if it has one.
    pub fn token(&self) -> Option<&str> {
        self.token.as_deref()
    }

    /// The address a user opens: the page, with the token.
    pub fn url(&self) -> String {
        match &self.token {
            Some(t) => format!("http://127.0.0.1:{}/?token={t}", self.port),
            None => format!("http://127.0.0.1:{}/", self.port),
        }
    }

    /// The names this server answers to (a browser writes the port unless it
    /// is 80).
    fn is_own_host(&self, host: &str) -> bool {
        let host = host.to_ascii_lowercase();
        ["127.0.0.1", "localhost"].iter().any(|name| {
            host == format!("{name}:{}", self.port) || (self.port == 80 && host == *name)
        })
    }

    /// The origins of this server's own page.
    fn is_own_origin(&self, origin: &str) -> bool {
        origin
            .to_ascii_lowercase()
            .strip_prefix("http://")
            .is_some_and(|h| self.is_own_host(h))
    }

    /// The cookie that carries the token; named after the port, since cookies
    /// of 127.0.0.1 are shared by all its ports.
    fn cookie_name(&self) -> String {
        format!("micelle_token_{}", self.port)
    }

    /// Whether the query or the cookie holds the token (always, without one).
    fn has_token(&self, query: &str, cookies: &[&str]) -> bool {
        let Some(token) = &self.token else {
            return true;
        };
        let name = self.cookie_name();
        let from_query = query.split('&').filter_map(|kv| kv.strip_prefix("token="));
        let from_cookie = cookies
            .iter()
            .flat_map(|c| c.split(';'))
            .filter_map(|kv| kv.trim().strip_prefix(name.as_str())?.strip_prefix('='));
        from_query
            .chain(from_cookie)
            .any(|t| same_secret(t.as_bytes(), token.as_bytes()))
    }

    /// The cookie a page gets with the token, so that it reloads without it;
    /// `SameSite=Strict`: no other site's page sends it.
    fn cookie(&self) -> Option<String> {
        self.token.as_ref().map(|t| {
            format!(
                "Set-Cookie: {}={t}; Path=/; HttpOnly; SameSite=Strict\r\n",
                self.cookie_name()
            )
        })
    }
}

/// Compares two secrets in time that does not depend on where they differ.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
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

/// What the gate and the router need of a request head.
struct Head {
    len: usize,
    method: String,
    path: String,
    query: String,
    host: Option<String>,
    origin: Option<String>,
    cookies: Vec<String>,
    upgrade: bool,
    /// `Sec-WebSocket-Key` present and `Sec-WebSocket-Version: 13`.
    websocket_key: bool,
}

impl Head {
    fn parse(req: &httparse::Request, len: usize) -> Head {
        let header = |name: &str| {
            req.headers
                .iter()
                .find(|h| h.name.eq_ignore_ascii_case(name))
                .map(|h| String::from_utf8_lossy(h.value).trim().to_owned())
        };
        let target = req.path.unwrap_or("/");
        let (path, query) = target.split_once('?').unwrap_or((target, ""));
        Head {
            len,
            method: req.method.unwrap_or("").to_owned(),
            path: path.to_owned(),
            query: query.to_owned(),
            host: header("host"),
            origin: header("origin"),
            cookies: req
                .headers
                .iter()
                .filter(|h| h.name.eq_ignore_ascii_case("cookie"))
                .map(|h| String::from_utf8_lossy(h.value).into_owned())
                .collect(),
            upgrade: header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket")),
            websocket_key: header("sec-websocket-key").is_some_and(|k| !k.is_empty())
                && header("sec-websocket-version").as_deref() == Some("13"),
        }
    }

    /// Why the gate refuses this request, if it does. The page and the
    /// WebSocket need the token; the two scripts are the same public files for
    /// every run and need only the right Host and Origin.
    fn refusal(&self, gate: &Gate) -> Option<String> {
        let quoted = |s: &str| format!("{:?}", s.chars().take(80).collect::<String>());
        match &self.host {
            None => return Some("no Host header".into()),
            Some(h) if !gate.is_own_host(h) => return Some(format!("foreign Host {}", quoted(h))),
            Some(_) => {}
        }
        if let Some(o) = &self.origin
            && !gate.is_own_origin(o)
        {
            return Some(format!("foreign Origin {}", quoted(o)));
        }
        let needs_token = matches!(self.path.as_str(), "/" | "/index.html" | "/ws");
        let cookies: Vec<&str> = self.cookies.iter().map(String::as_str).collect();
        (needs_token && !gate.has_token(&self.query, &cookies))
            .then(|| format!("no token for {}", quoted(&self.path)))
    }
}

/// Reads a request head, passes it through the gate and answers it, unless it
/// asks for the WebSocket.
pub fn route(stream: &TcpStream, gate: &Gate) -> Result<Route, ServeError> {
    let mut buf = vec![0u8; MAX_HEAD];
    let deadline = Instant::now() + HEAD_TIMEOUT;
    let head = loop {
        let n = stream.peek(&mut buf)?;
        if n == 0 {
            return Ok(Route::Answered);
        }
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf[..n]) {
            Ok(httparse::Status::Complete(len)) => break Head::parse(&req, len),
            Ok(httparse::Status::Partial) if n < MAX_HEAD && Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(2));
            }
            Ok(httparse::Status::Partial) => {
                return answer(
                    stream,
                    0,
                    "431 Request Header Fields Too Large",
                    "request head too large or too slow\n",
                );
            }
            Err(e) => {
                return answer(stream, n, "400 Bad Request", &format!("bad request: {e}\n"));
            }
        }
    };
    if let Some(why) = head.refusal(gate) {
        answer(
            stream,
            head.len,
            "403 Forbidden",
            "refused: only this server's own page, opened at the address `micelle serve` printed (with its token), may use it\n",
        )?;
        return Ok(Route::Refused(why));
    }
    if head.path == "/ws" {
        if head.method != "GET" || !head.upgrade {
            return answer(
                stream,
                head.len,
                "426 Upgrade Required",
                "/ws is a WebSocket\n",
            );
        }
        if !head.websocket_key {
            return answer(
                stream,
                head.len,
                "400 Bad Request",
                "a WebSocket upgrade needs Sec-WebSocket-Key and Sec-WebSocket-Version: 13\n",
            );
        }
        return Ok(Route::WebSocket);
    }
    if head.method != "GET" && head.method != "HEAD" {
        return answer(stream, head.len, "405 Method Not Allowed", "only GET\n");
    }
    if head.path == "/favicon.ico" {
        return reply(
            stream,
            head.len,
            "204 No Content",
            "image/x-icon",
            "",
            "",
            false,
        );
    }
    let cookie = match head.path.as_str() {
        "/" | "/index.html" => gate.cookie().unwrap_or_default(),
        _ => String::new(),
    };
    match asset(&head.path) {
        Some((kind, body)) => reply(
            stream,
            head.len,
            "200 OK",
            kind,
            body,
            &cookie,
            head.method == "HEAD",
        ),
        None => answer(stream, head.len, "404 Not Found", "no such page\n"),
    }
}

/// A plain-text status answer.
fn answer(stream: &TcpStream, len: usize, status: &str, body: &str) -> Result<Route, ServeError> {
    reply(
        stream,
        len,
        status,
        "text/plain; charset=utf-8",
        body,
        "",
        false,
    )
}

/// Takes the `len` bytes of the request head off the socket and sends a reply;
/// `head_only` (a HEAD request) leaves the body out but says its length.
fn reply(
    stream: &TcpStream,
    len: usize,
    status: &str,
    kind: &str,
    body: &str,
    extra: &str,
    head_only: bool,
) -> Result<Route, ServeError> {
    let mut head = vec![0u8; len];
    (&*stream).read_exact(&mut head)?;
    (&*stream).write_all(response_head(status, kind, body.len(), extra).as_bytes())?;
    if !head_only {
        (&*stream).write_all(body.as_bytes())?;
    }
    Ok(Route::Answered)
}

/// The status line and headers of every answer (`extra`: more header lines).
fn response_head(status: &str, kind: &str, body_len: usize, extra: &str) -> String {
    format!(
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {body_len}\r\n{SAFE_HEADERS}{extra}Connection: close\r\n\r\n"
    )
}

/// The answer to a connection beyond the limit, written by the acceptor
/// without reading the request.
pub fn too_many_connections(limit: usize) -> String {
    let body = format!(
        "too many connections: {limit} are open (micelle serve --max-connections); try again later\n"
    );
    let kind = "text/plain; charset=utf-8";
    response_head(
        "503 Service Unavailable",
        kind,
        body.len(),
        "Retry-After: 5\r\n",
    ) + &body
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head(lines: &[&str]) -> Head {
        let text = format!("{}\r\n\r\n", lines.join("\r\n"));
        let mut headers = [httparse::EMPTY_HEADER; 16];
        let mut req = httparse::Request::new(&mut headers);
        let len = match req.parse(text.as_bytes()).unwrap() {
            httparse::Status::Complete(n) => n,
            httparse::Status::Partial => panic!("partial"),
        };
        Head::parse(&req, len)
    }

    #[test]
    fn the_gate_lets_in_only_this_servers_page_with_its_token() {
        let gate = Gate::new(8123, Some("abc123".into()));
        let ok = |lines: &[&str]| head(lines).refusal(&gate);
        assert_eq!(
            ok(&["GET /?token=abc123 HTTP/1.1", "Host: 127.0.0.1:8123"]),
            None
        );
        assert_eq!(
            ok(&[
                "GET /ws?x=1&token=abc123 HTTP/1.1",
                "Host: LOCALHOST:8123",
                "Origin: http://localhost:8123"
            ]),
            None
        );
        assert_eq!(
            ok(&[
                "GET / HTTP/1.1",
                "Host: 127.0.0.1:8123",
                "Cookie: a=b; micelle_token_8123=abc123"
            ]),
            None
        );
        // The scripts need no token, only the right names.
        assert_eq!(
            ok(&["GET /viewer.js HTTP/1.1", "Host: 127.0.0.1:8123"]),
            None
        );
        for (lines, why) in [
            (
                &["GET /?token=abc123 HTTP/1.1", "Host: evil.example"][..],
                "foreign Host",
            ),
            (
                &["GET /?token=abc123 HTTP/1.1", "Host: 127.0.0.1:8124"],
                "foreign Host",
            ),
            (&["GET /?token=abc123 HTTP/1.1"], "no Host"),
            (
                &[
                    "GET /ws?token=abc123 HTTP/1.1",
                    "Host: 127.0.0.1:8123",
                    "Origin: http://evil.example",
                ],
                "foreign Origin",
            ),
            (
                &[
                    "GET /ws?token=abc123 HTTP/1.1",
                    "Host: 127.0.0.1:8123",
                    "Origin: null",
                ],
                "foreign Origin",
            ),
            (
                &[
                    "GET /ws?token=abc123 HTTP/1.1",
                    "Host: 127.0.0.1:8123",
                    "Origin: https://127.0.0.1:8123",
                ],
                "foreign Origin",
            ),
            (
                &[
                    "GET /viewer.js HTTP/1.1",
                    "Host: 127.0.0.1:8123",
                    "Origin: http://evil.example",
                ],
                "foreign Origin",
            ),
            (&["GET /ws HTTP/1.1", "Host: 127.0.0.1:8123"], "no token"),
            (
                &["GET /?token=abc124 HTTP/1.1", "Host: 127.0.0.1:8123"],
                "no token",
            ),
            (
                &["GET /?token=abc12 HTTP/1.1", "Host: 127.0.0.1:8123"],
                "no token",
            ),
            (
                &[
                    "GET / HTTP/1.1",
                    "Host: 127.0.0.1:8123",
                    "Cookie: micelle_token_8124=abc123",
                ],
                "no token",
            ),
        ] {
            let r = ok(lines).unwrap_or_else(|| panic!("{lines:?} let in"));
            assert!(r.contains(why), "{lines:?}: {r}");
        }
        // Without a token only the names are checked.
        let open = Gate::new(80, None);
        assert_eq!(
            head(&["GET /ws HTTP/1.1", "Host: localhost"]).refusal(&open),
            None
        );
        assert!(
            head(&["GET /ws HTTP/1.1", "Host: evil.example"])
                .refusal(&open)
                .is_some()
        );
    }

    #[test]
    fn tokens_are_fresh_and_compared_whole() {
        let (a, b) = (Gate::random_token().unwrap(), Gate::random_token().unwrap());
        assert_eq!(a.len(), 32);
        assert_ne!(a, b);
        assert!(same_secret(a.as_bytes(), a.clone().as_bytes()));
        assert!(!same_secret(a.as_bytes(), b.as_bytes()));
        assert!(!same_secret(a.as_bytes(), &a.as_bytes()[..31]));
    }
}
