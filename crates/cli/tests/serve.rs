//! `micelle serve` end to end, on loopback: the binary on a free port, a
//! WebSocket client that takes frames at 6,000 particles, sends every command
//! the page sends and sees each one act in the frames, then Ctrl-C (SIGINT);
//! and the server under attack from this machine: foreign pages and names,
//! floods of commands, oversized and unfinished messages, more connections than
//! allowed, a slow reader, numbers out of range. Every wait and every loop is
//! bounded; a watchdog kills the server if the test hangs. The tests run one at
//! a time (they measure frame rates on a machine they share).

use micelle_serve::frame::{self, Frame};
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};
use tungstenite::{Message, WebSocket};

/// One server test at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// The longest any one wait may take.
const WAIT: Duration = Duration::from_secs(60);

struct Server {
    child: Child,
    port: u16,
    /// The run's token ("" with --no-token).
    token: String,
    stdout: BufReader<std::process::ChildStdout>,
}

impl Server {
    fn start(args: &[&str]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_micelle"))
            .args(["serve", "--port", "0"])
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("starts");
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        let port = line
            .split("127.0.0.1:")
            .nth(1)
            .and_then(|r| r.split('/').next())
            .and_then(|p| p.parse().ok())
            .unwrap_or_else(|| panic!("no address in {line:?}"));
        let token = line
            .split("?token=")
            .nth(1)
            .map(|r| r.split(' ').next().unwrap_or("").to_owned())
            .unwrap_or_default();
        // The watchdog: a hung test must not leave a server behind.
        let pid = child.id();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs(600));
            let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
        });
        Server {
            child,
            port,
            token,
            stdout,
        }
    }

    /// The WebSocket's address, with the token.
    fn ws_url(&self) -> String {
        format!("ws://127.0.0.1:{}/ws?token={}", self.port, self.token)
    }

    /// A line of /proc/PID/status (VmRSS in kB, Threads) of the server.
    fn status(&self, key: &str) -> u64 {
        let s = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        s.lines()
            .find_map(|l| l.strip_prefix(key)?.strip_prefix(':'))
            .and_then(|v| v.split_whitespace().next()?.parse().ok())
            .unwrap_or_else(|| panic!("no {key} in /proc status"))
    }

    /// One raw HTTP exchange: `request` as written, the answer to its end.
    fn raw(&self, request: &[u8]) -> String {
        use std::io::{Read, Write};
        let mut s = TcpStream::connect(("127.0.0.1", self.port)).unwrap();
        s.set_read_timeout(Some(WAIT)).unwrap();
        s.write_all(request).unwrap();
        let mut out = Vec::new();
        let _ = s.read_to_end(&mut out);
        String::from_utf8_lossy(&out).into_owned()
    }

    /// Ctrl-C: the server must end by itself, successfully, and say so.
    fn interrupt(mut self) -> String {
        let pid = self.child.id().to_string();
        assert!(
            Command::new("kill")
                .args(["-INT", &pid])
                .status()
                .unwrap()
                .success()
        );
        let t = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            assert!(
                t.elapsed() < Duration::from_secs(20),
                "no exit after SIGINT"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        assert!(status.success(), "exit status {status}");
        let mut rest = String::new();
        std::io::Read::read_to_string(&mut self.stdout, &mut rest).unwrap();
        rest
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
    }
}

/// A viewer: frames and text messages as they come.
struct Viewer {
    ws: WebSocket<TcpStream>,
    /// Text messages not yet looked at.
    texts: Vec<Value>,
    /// Frames received so far.
    received: u64,
    last_stats: Option<Value>,
}

impl Viewer {
    fn connect(server: &Server) -> Viewer {
        let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
        stream.set_read_timeout(Some(WAIT)).unwrap();
        let (ws, _) = tungstenite::client(server.ws_url(), stream).unwrap();
        Viewer {
            ws,
            texts: Vec::new(),
            received: 0,
            last_stats: None,
        }
    }

    fn send(&mut self, msg: &str) {
        self.ws.send(Message::text(msg)).unwrap();
    }

    /// The next message: a frame, or a text (kept).
    fn next(&mut self) -> Option<Frame> {
        match self.ws.read().expect("a message within the wait") {
            Message::Binary(b) => {
                self.received += 1;
                Some(frame::decode(&b).unwrap())
            }
            Message::Text(t) => {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["type"] == "stats" {
                    self.last_stats = Some(v.clone());
                }
                self.texts.push(v);
                None
            }
            _ => None,
        }
    }

    fn frame(&mut self) -> Frame {
        let t = Instant::now();
        loop {
            if let Some(f) = self.next() {
                return f;
            }
            assert!(t.elapsed() < WAIT, "no frame");
        }
    }

    /// The first text message of `kind` (`ok`, `error`, `scene`), frames skipped.
    fn text(&mut self, kind: &str) -> Value {
        let t = Instant::now();
        loop {
            if let Some(i) = self.texts.iter().position(|v| v["type"] == kind) {
                let v = self.texts.remove(i);
                self.texts.clear();
                return v;
            }
            assert!(t.elapsed() < WAIT, "no {kind} message");
            self.next();
        }
    }

    /// Sends a command and returns its reply (`ok` or `error`).
    fn command(&mut self, msg: &str) -> Value {
        self.send(msg);
        self.command_reply()
    }

    /// The next reply (`ok` or `error`) to a command sent before.
    fn command_reply(&mut self) -> Value {
        let t = Instant::now();
        loop {
            if let Some(i) = self
                .texts
                .iter()
                .position(|v| v["type"] == "ok" || v["type"] == "error")
            {
                return self.texts.remove(i);
            }
            assert!(t.elapsed() < WAIT, "no reply");
            self.next();
        }
    }

    fn ok(&mut self, msg: &str) -> String {
        let r = self.command(msg);
        assert_eq!(r["type"], "ok", "{msg} -> {r}");
        r["message"].as_str().unwrap().to_owned()
    }

    /// Stats that came after the frame now being shown (waits for a fresh one).
    fn stats(&mut self) -> Value {
        self.last_stats = None;
        let t = Instant::now();
        while self.last_stats.is_none() {
            assert!(t.elapsed() < WAIT, "no stats");
            self.next();
        }
        self.last_stats.clone().unwrap()
    }

    /// The frames that come within `d` (stats come four times a second, so the
    /// wait ends on time).
    fn frames_within(&mut self, d: Duration) -> Vec<Frame> {
        let t = Instant::now();
        let mut out = Vec::new();
        while t.elapsed() < d {
            out.extend(self.next());
        }
        out
    }

    /// The next frame and those that follow within `d`.
    fn frames_for(&mut self, d: Duration) -> Vec<Frame> {
        let mut out = vec![self.frame()];
        out.extend(self.frames_within(d));
        out
    }

    /// `n` frames and the rate they came at (frames per second).
    fn frames(&mut self, n: usize) -> (Vec<Frame>, f64) {
        let first = self.frame();
        let t = Instant::now();
        let mut out = vec![first];
        while out.len() < n {
            out.push(self.frame());
        }
        let fps = (n - 1) as f64 / t.elapsed().as_secs_f64();
        (out, fps)
    }
}

fn centre(f: &Frame) -> [f64; 3] {
    let n = f.pos.len() as f64;
    std::array::from_fn(|a| f.pos.iter().map(|p| p[a] as f64).sum::<f64>() / n)
}

fn within(f: &Frame, c: [f32; 3], r: f32) -> usize {
    f.pos
        .iter()
        .filter(|p| (0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f32>() < r * r)
        .count()
}

#[test]
fn serve_streams_frames_applies_every_command_and_stops_on_ctrl_c() {
    let _serial = serial();
    let server = Server::start(&["--random", "1", "--fps", "0"]);
    let mut v = Viewer::connect(&server);
    let scene = v.text("scene");
    let solvers: Vec<&str> = scene["solvers"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|s| s.as_str())
        .collect();
    assert_eq!(solvers, ["micelle", "cconv", "dfsph", "pbf"], "{scene}");

    // At least 100 frames of 6,000 particles from micelle + NN-RK2.
    let (frames, micelle_fps) = v.frames(120);
    let first = frames[0].clone();
    assert!(
        frames
            .iter()
            .all(|f| f.pos.len() == 6000 && f.speed.len() == 6000)
    );
    assert!(frames[0].pos != frames[119].pos, "the fluid does not move");
    let s = v.stats();
    assert_eq!(s["solver"], "micelle+rk2");
    assert_eq!(s["particles"], 6000);
    println!(
        "delivered: micelle+rk2 {micelle_fps:.1} frames/s at 6,000 particles (solver {:.1} ms per frame)",
        s["ms_per_frame"].as_f64().unwrap()
    );
    // CConv on the same fluid, for the rate beside it.
    v.ok(r#"{"type": "solver", "value": "cconv"}"#);
    let (frames, cconv_fps) = v.frames(40);
    assert!(frames.iter().all(|f| f.pos.len() == 6000));
    let s = v.stats();
    assert_eq!(s["solver"], "cconv");
    println!(
        "delivered: cconv {cconv_fps:.1} frames/s at 6,000 particles (solver {:.1} ms per frame)",
        s["ms_per_frame"].as_f64().unwrap()
    );
    v.ok(r#"{"type": "solver", "value": "micelle"}"#);

    // Tilting: gravity toward +x moves the centre of mass toward +x.
    let before = centre(&v.frame());
    v.ok(r#"{"type": "gravity", "value": [6.0, -7.76, 0.0]}"#);
    let after = v.frames_for(Duration::from_millis(1500));
    let moved = centre(after.last().unwrap())[0] - before[0];
    assert!(moved > 0.03, "centre of mass moved {moved} m toward +x");
    assert_eq!(v.stats()["gravity"][0], 6.0);
    v.ok(r#"{"type": "gravity", "value": [0.0, -9.81, 0.0]}"#);

    // Pause: no new frames (or only the one in flight), the same positions.
    v.ok(r#"{"type": "pause"}"#);
    let held = v.frames_for(Duration::from_millis(600));
    let last = held.last().unwrap().clone();
    assert!(held.len() <= 2, "{} frames while paused", held.len());
    let s = v.stats();
    assert_eq!(s["paused"], true);
    let paused_at = s["frame"].as_u64().unwrap();

    // Bad messages: an error each, and nothing changes.
    for bad in [
        "not json",
        r#"{"type": "warp"}"#,
        r#"{"type": "gravity", "value": [1.0, 2.0]}"#,
        r#"{"type": "gravity", "value": [0.0, -1000.0, 0.0]}"#,
        r#"{"type": "gravity", "value": [0.0, -9.81, 0.0], "extra": 1}"#,
        r#"{"type": "solver", "value": "sph"}"#,
        r#"{"type": "push", "position": [0.0, 0.0, 0.0], "radius": 5.0}"#,
        r#"{"type": "emit", "size": 100.0}"#,
        r#"{"type": "step", "count": 2}"#,
    ] {
        let r = v.command(bad);
        assert_eq!(r["type"], "error", "{bad} -> {r}");
        assert!(!r["message"].as_str().unwrap().is_empty());
    }
    let s = v.stats();
    assert_eq!(s["frame"].as_u64().unwrap(), paused_at);
    assert!(
        (s["gravity"][1].as_f64().unwrap() + 9.81).abs() < 1e-6,
        "{s}"
    );
    assert!(s["sphere"].is_null());
    assert_eq!(s["particles"], 6000);
    for f in v.frames_within(Duration::from_millis(300)) {
        assert_eq!(f.pos, last.pos, "a bad message changed the frame");
    }

    // Step: exactly one frame on while paused.
    assert!(v.command(r#"{"type": "resume", "x": 1}"#)["type"] == "error");
    v.ok(r#"{"type": "step"}"#);
    let stepped = v.frames_for(Duration::from_millis(600));
    let one = stepped.last().unwrap();
    assert_ne!(one.pos, last.pos, "step did not move the fluid");
    assert_eq!(v.stats()["frame"].as_u64().unwrap(), paused_at + 1);

    // Emit: a body of fluid is added, above the pool.
    let m = v.ok(r#"{"type": "emit"}"#);
    let with = v.frame();
    let added = with.pos.len() - 6000;
    assert!(added > 100, "{m}: {added} particles");
    let top = with.pos[6000..]
        .iter()
        .map(|p| p[1])
        .fold(f32::MAX, f32::min);
    assert!(
        top > centre(one)[1] as f32,
        "dropped below the pool's centre"
    );

    // Push: a sphere put into the pool clears its inside. It goes where the
    // fluid is densest (the centre of mass of a sloshing pool may be in the air).
    v.ok(r#"{"type": "resume"}"#);
    let f0 = v.frame();
    let r = 0.2;
    let at = f0
        .pos
        .iter()
        .step_by(10)
        .copied()
        .max_by_key(|&p| within(&f0, p, 0.8 * r))
        .unwrap();
    let inside0 = within(&f0, at, 0.8 * r);
    v.ok(&format!(
        r#"{{"type": "push", "position": [{}, {}, {}], "radius": {r}}}"#,
        at[0], at[1], at[2]
    ));
    let pushed = v.frames_for(Duration::from_millis(2500));
    let inside1 = within(pushed.last().unwrap(), at, 0.8 * r);
    assert!(
        inside0 > 30,
        "the sphere's place {at:?} held {inside0} particles (box {scene})"
    );
    assert!(
        inside1 * 4 < inside0,
        "inside the sphere: {inside0} -> {inside1}"
    );
    let s = v.stats();
    let c = &s["sphere"][0];
    assert!((c[0].as_f64().unwrap() as f32 - at[0]).abs() < 1e-4, "{s}");
    v.ok(r#"{"type": "release"}"#);
    assert!(v.stats()["sphere"].is_null());

    // Switch to CConv: the fluid carries over, and the frames go on.
    v.ok(r#"{"type": "solver", "value": "cconv"}"#);
    let (frames, _) = v.frames(10);
    assert!(frames.iter().all(|f| f.pos.len() == 6000 + added));
    assert_eq!(v.stats()["solver"], "cconv");

    // And to DFSPH.
    v.ok(r#"{"type": "solver", "value": "dfsph"}"#);
    let (frames, _) = v.frames(4);
    assert!(frames.iter().all(|f| f.pos.len() <= 6000 + added));
    let s = v.stats();
    assert_eq!(s["solver"], "dfsph");
    assert!(s["error"].is_null(), "{s}");

    // And to PBF: the planes of the box put back any particle out of it.
    let n = frames.last().map_or(0, |f| f.pos.len());
    v.ok(r#"{"type": "solver", "value": "pbf"}"#);
    let (frames, _) = v.frames(4);
    assert!(frames.iter().all(|f| f.pos.len() == n));
    let s = v.stats();
    assert_eq!(s["solver"], "pbf");
    assert!(s["error"].is_null(), "{s}");

    // Reset: frame 0 of the scene again, default gravity, no sphere.
    v.ok(r#"{"type": "solver", "value": "micelle"}"#);
    v.ok(r#"{"type": "pause"}"#);
    v.ok(r#"{"type": "reset"}"#);
    let f = v.frame();
    assert_eq!(f.pos.len(), 6000);
    let s = v.stats();
    assert_eq!(s["frame"], 0);
    assert_eq!(s["solver"], "micelle+rk2");
    // The first frames seen were frame 0 or a few frames after it.
    let (c, c0) = (centre(&f), centre(&first));
    assert!(
        (0..3).all(|a| (c[a] - c0[a]).abs() < 0.02),
        "{c:?} against {c0:?}"
    );

    // Closing the page ends its connection only: a new page is served.
    v.ws.close(None).unwrap();
    while v.ws.read().is_ok() {}
    let mut again = Viewer::connect(&server);
    assert_eq!(again.text("scene")["scene"], "sim_0001");
    assert_eq!(again.frame().pos.len(), 6000);
    again.ok(r#"{"type": "resume"}"#);

    // A page that says how many frames it has drawn has at most two more on the
    // way; frames stop until it says so again, and resume when it does.
    let _ = again.frames(3);
    let drawn = |n: u64| format!(r#"{{"type": "drawn", "frames": {n}}}"#);
    again.send(&drawn(again.received));
    let in_flight = again.frames_within(Duration::from_millis(1500)).len();
    assert!(in_flight <= 4, "{in_flight} frames after \"drawn\"");
    for _ in 0..3 {
        again.send(&drawn(again.received));
        let more = again.frames_within(Duration::from_millis(800)).len();
        assert!((1..=2).contains(&more), "{more} frames after \"drawn\"");
    }
    let said = server.interrupt();
    assert!(said.contains("stopped after"), "{said}");
}

/// A request head for `path` with `headers`, Host first unless one is given.
fn request(server: &Server, path: &str, headers: &[&str]) -> Vec<u8> {
    let mut r = format!("GET {path} HTTP/1.1\r\n");
    if !headers
        .iter()
        .any(|h| h.to_ascii_lowercase().starts_with("host:"))
    {
        r += &format!("Host: 127.0.0.1:{}\r\n", server.port);
    }
    for h in headers {
        r += &format!("{h}\r\n");
    }
    (r + "\r\n").into_bytes()
}

/// The headers of a WebSocket upgrade.
const UPGRADE: [&str; 4] = [
    "Upgrade: websocket",
    "Connection: Upgrade",
    "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
    "Sec-WebSocket-Version: 13",
];

/// A client's text frame (masked, as a browser sends it).
fn masked_text(text: &str) -> Vec<u8> {
    let mask = [0x11u8, 0x22, 0x33, 0x44];
    let mut f = vec![0x81, 0x80 | text.len() as u8];
    f.extend_from_slice(&mask);
    f.extend(text.bytes().enumerate().map(|(i, b)| b ^ mask[i % 4]));
    f
}

#[test]
fn the_page_and_its_assets_are_served_and_other_paths_are_not() {
    let _serial = serial();
    let server = Server::start(&["--random", "2", "--solver", "dfsph"]);
    let get = |path: &str| server.raw(&request(&server, path, &[]));
    let page = get(&format!("/?token={}", server.token));
    assert!(
        page.starts_with("HTTP/1.1 200"),
        "{}",
        &page[..40.min(page.len())]
    );
    assert!(page.contains("<script type=\"module\" src=\"/viewer.js\">"));
    assert!(page.contains("X-Content-Type-Options: nosniff"));
    // The page's cookie carries the token on: a reload without it works.
    let cookie = page
        .lines()
        .find_map(|l| l.strip_prefix("Set-Cookie: "))
        .and_then(|c| c.split(';').next())
        .unwrap()
        .to_owned();
    assert!(cookie.ends_with(&server.token), "{cookie}");
    let again = server.raw(&request(&server, "/", &[&format!("Cookie: {cookie}")]));
    assert!(again.starts_with("HTTP/1.1 200"), "{again}");
    assert!(get("/viewer.js").contains("./three.module.min.js"));
    assert!(get("/three.module.min.js").contains("Three.js Authors"));
    // A missing page names no path back (nothing a browser could run).
    let missing = get("/etc/passwd<script>");
    assert!(missing.starts_with("HTTP/1.1 404"), "{missing}");
    assert!(
        missing.contains("nosniff") && !missing.contains("passwd"),
        "{missing}"
    );
    assert!(get("/ws").starts_with("HTTP/1.1 403"), "no token");
    let ws = format!("/ws?token={}", server.token);
    assert!(get(&ws).starts_with("HTTP/1.1 426"));
    // An upgrade without its key gets an answer, not a silent close.
    let keyless = server.raw(&request(&server, &ws, &UPGRADE[..2]));
    assert!(keyless.starts_with("HTTP/1.1 400"), "{keyless}");
    assert!(keyless.contains("Sec-WebSocket-Key"), "{keyless}");
    server.interrupt();
}

#[test]
fn foreign_pages_names_and_missing_tokens_are_refused_and_never_act() {
    let _serial = serial();
    let server = Server::start(&["--random", "1", "--fps", "10"]);
    let token = format!("?token={}", server.token);
    let ws = format!("/ws{token}");
    // A command pipelined behind each refused upgrade: it must never act.
    let tilt = masked_text(r#"{"type": "gravity", "value": [7.0, -5.0, 0.0]}"#);
    let own = format!("Origin: http://127.0.0.1:{}", server.port);
    let evil_host = "Host: evil.example".to_owned();
    let cases: Vec<(String, Vec<&str>)> = vec![
        (ws.clone(), vec!["Origin: http://evil.example"]),
        (ws.clone(), vec!["Origin: null"]),
        (ws.clone(), vec![evil_host.as_str()]),
        (ws.clone(), vec![evil_host.as_str(), own.as_str()]),
        ("/ws".into(), vec![own.as_str()]),
        ("/ws?token=0123".into(), vec![own.as_str()]),
    ];
    for (path, extra) in &cases {
        let mut headers = extra.clone();
        headers.extend(UPGRADE);
        let mut bytes = request(&server, path, &headers);
        bytes.extend(&tilt);
        let answer = server.raw(&bytes);
        assert!(
            answer.starts_with("HTTP/1.1 403"),
            "{path} {extra:?}: {answer}"
        );
    }
    for (path, extra) in [
        (format!("/{token}"), vec![evil_host.as_str()]),
        ("/".into(), vec![]),
        (format!("/{token}"), vec!["Origin: http://evil.example"]),
    ] {
        let answer = server.raw(&request(&server, &path, &extra));
        assert!(
            answer.starts_with("HTTP/1.1 403"),
            "{path} {extra:?}: {answer}"
        );
    }
    // The server's own page, by either of its names, gets in.
    for origin in [
        format!("http://127.0.0.1:{}", server.port),
        format!("http://localhost:{}", server.port),
    ] {
        use tungstenite::client::IntoClientRequest;
        let mut req = server.ws_url().into_client_request().unwrap();
        req.headers_mut().insert("Origin", origin.parse().unwrap());
        let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
        stream.set_read_timeout(Some(WAIT)).unwrap();
        let (mut ws, r) = tungstenite::client(req, stream).unwrap();
        assert_eq!(r.status(), 101, "{origin}");
        ws.close(None).unwrap();
    }
    // None of the refused commands acted.
    let mut v = Viewer::connect(&server);
    let s = v.stats();
    let g: Vec<f64> = (0..3).map(|a| s["gravity"][a].as_f64().unwrap()).collect();
    assert!(
        g[0] == 0.0 && (g[1] + 9.81).abs() < 1e-5 && g[2] == 0.0,
        "{s}"
    );
    drop(v);
    let said = server.interrupt();
    assert!(said.contains("9 requests"), "{said}");
}

#[test]
fn a_server_without_a_token_still_refuses_foreign_pages() {
    let _serial = serial();
    let server = Server::start(&["--random", "1", "--fps", "10", "--no-token"]);
    assert!(server.token.is_empty());
    let mut v = Viewer::connect(&server);
    assert_eq!(v.text("scene")["scene"], "sim_0001");
    let mut headers = vec!["Origin: http://evil.example"];
    headers.extend(UPGRADE);
    let answer = server.raw(&request(&server, "/ws", &headers));
    assert!(answer.starts_with("HTTP/1.1 403"), "{answer}");
    drop(v);
    server.interrupt();
}

/// A viewer that floods commands from another thread: its own reader drains
/// the socket (as a page would), its writer sends `n` commands, then it goes.
fn flood(server: &Server, n: usize) -> std::thread::JoinHandle<()> {
    let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    stream.set_read_timeout(Some(WAIT)).unwrap();
    let (mut ws, _) = tungstenite::client(server.ws_url(), stream).unwrap();
    std::thread::spawn(move || {
        let mut reader = ws.get_ref().try_clone().unwrap();
        let drain = std::thread::spawn(move || {
            let mut buf = vec![0u8; 1 << 16];
            while std::io::Read::read(&mut reader, &mut buf).is_ok_and(|k| k > 0) {}
        });
        for k in 0..n {
            let g = -9.0 - (k % 7) as f64 * 0.1;
            let msg = format!(r#"{{"type": "gravity", "value": [0.0, {g}, 0.0]}}"#);
            if ws.write(Message::text(msg)).is_err() {
                break;
            }
        }
        let _ = ws.flush();
        let _ = ws.get_ref().shutdown(std::net::Shutdown::Both);
        let _ = drain.join();
    })
}

#[test]
fn a_flood_of_commands_slows_no_other_viewer_and_ends_with_its_senders() {
    let _serial = serial();
    // 2,000 particles: the solver's time per frame, which grows as the fluid
    // settles, stays well inside the 40 ms period at that size, so the rate
    // measures the server, not the fluid's phase.
    let server = Server::start(&["--random", "1", "--particles", "2000", "--fps", "25"]);
    let mut v = Viewer::connect(&server);
    let rate = |v: &mut Viewer, d: Duration| v.frames_for(d).len() as f64 / d.as_secs_f64();
    let _ = v.frames_for(Duration::from_millis(1500));
    let quiet = rate(&mut v, Duration::from_secs(3));
    // Ten clients send 10,000 commands each as fast as they can.
    let t = Instant::now();
    let floods: Vec<_> = (0..10).map(|_| flood(&server, 10_000)).collect();
    let mut during = 0usize;
    while floods.iter().any(|f| !f.is_finished()) || t.elapsed() < Duration::from_secs(2) {
        assert!(t.elapsed() < WAIT, "the flood did not end");
        during += v.frames_within(Duration::from_millis(250)).len();
    }
    let flood_s = t.elapsed().as_secs_f64();
    for f in floods {
        f.join().unwrap();
    }
    let during = during as f64 / flood_s;
    // Within a second of the flooders leaving, every frame again: the best of
    // the three seconds after that one (a shared 2-core machine has slow
    // seconds of its own, flood or not).
    let _ = v.frames_within(Duration::from_secs(1));
    let after = (0..3)
        .map(|_| v.frames_within(Duration::from_secs(1)).len() as f64)
        .fold(0.0, f64::max);
    println!(
        "viewer frames/s: quiet {quiet:.1}, during a {flood_s:.1} s flood of 10 x 10,000 commands {during:.1}, after {after:.1}"
    );
    assert!(quiet > 5.0, "quiet {quiet:.1} frames/s");
    assert!(
        during >= 0.8 * quiet,
        "{during:.1} of {quiet:.1} frames/s during the flood"
    );
    assert!(
        after >= 0.9 * quiet,
        "{after:.1} of {quiet:.1} frames/s after it"
    );
    // The viewer's own commands are answered at once again.
    let t = Instant::now();
    v.ok(r#"{"type": "gravity", "value": [0.0, -9.81, 0.0]}"#);
    assert!(
        t.elapsed() < Duration::from_millis(500),
        "{:?}",
        t.elapsed()
    );
    drop(v);
    let said = server.interrupt();
    println!("{said}");
}

#[test]
fn a_burst_of_solver_switches_is_mostly_answered_busy() {
    let _serial = serial();
    let server = Server::start(&["--random", "1", "--fps", "10", "--max-queued-commands", "2"]);
    let mut v = Viewer::connect(&server);
    v.ok(r#"{"type": "pause"}"#);
    // Switches of solver take a while each: most of a burst waits, the rest is busy.
    for k in 0..40 {
        let to = if k % 2 == 0 { "dfsph" } else { "micelle" };
        v.send(&format!(r#"{{"type": "solver", "value": "{to}"}}"#));
    }
    let replies: Vec<Value> = (0..40).map(|_| v.command_reply()).collect();
    let busy = replies
        .iter()
        .filter(|r| r["type"] == "error" && r["message"].as_str().unwrap().starts_with("busy"))
        .count();
    assert!(busy >= 30, "{busy} of 40 answered busy: {replies:?}");
    assert!(
        replies.iter().all(|r| r["command"] == "solver"),
        "{replies:?}"
    );
    drop(v);
    server.interrupt();
}

/// A socket that reads at most `rate` bytes per second.
struct Throttled {
    stream: TcpStream,
    start: Instant,
    read: usize,
    rate: f64,
}

impl std::io::Read for Throttled {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let due = self.read as f64 / self.rate;
        let now = self.start.elapsed().as_secs_f64();
        if due > now {
            std::thread::sleep(Duration::from_secs_f64(due - now));
        }
        let k = buf.len().min(8192);
        let n = self.stream.read(&mut buf[..k])?;
        self.read += n;
        Ok(n)
    }
}

impl std::io::Write for Throttled {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.stream.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.stream.flush()
    }
}

#[test]
fn a_slow_viewer_gets_fewer_frames_and_stays_connected() {
    let _serial = serial();
    let server = Server::start(&["--random", "1", "--particles", "12000", "--fps", "0"]);
    let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    // A small window, so that the server, not the kernel, holds what waits.
    socket2::SockRef::from(&stream)
        .set_recv_buffer_size(64 * 1024)
        .unwrap();
    stream.set_read_timeout(Some(WAIT)).unwrap();
    let slow = Throttled {
        stream,
        start: Instant::now(),
        read: 0,
        rate: 0.5e6,
    };
    let (mut ws, _) = tungstenite::client(server.ws_url(), slow).unwrap();
    let mut fast = Viewer::connect(&server);
    let t = Instant::now();
    let (mut frames, mut first_frame, mut last_frame) = (0usize, None, 0u64);
    while t.elapsed() < Duration::from_secs(10) {
        match ws.read().expect("the slow viewer stays connected") {
            Message::Binary(b) => {
                assert_eq!(b.len(), 4 + 16 * 12_000);
                frames += 1;
            }
            Message::Text(text) => {
                let v: Value = serde_json::from_str(text.as_str()).unwrap();
                if v["type"] == "stats" {
                    let f = v["frame"].as_u64().unwrap();
                    first_frame.get_or_insert(f);
                    last_frame = f;
                }
            }
            _ => {}
        }
    }
    let stepped = last_frame - first_frame.unwrap_or(0);
    // The fast viewer was not read meanwhile: what waited for it goes first.
    let _ = fast.frames_within(Duration::from_secs(1));
    let s = fast.stats();
    println!(
        "slow viewer at 0.5 MB/s: {frames} frames of 192 kB in 10 s while the simulation stepped {stepped} (solver {:.1} ms per frame)",
        s["ms_per_frame"].as_f64().unwrap()
    );
    assert!(frames >= 10, "{frames} frames in 10 s");
    assert!(
        frames as f64 * 192_004.0 <= 0.5e6 * 10.0 + 1e6,
        "read more than 0.5 MB/s: {frames}"
    );
    assert!(
        stepped as usize > 2 * frames,
        "{frames} frames sent of {stepped}"
    );
    // The fast viewer beside it was not held back to its pace.
    let (_, fps) = fast.frames(20);
    assert!(
        fps > 1.5 * frames as f64 / 10.0,
        "fast viewer {fps:.1} frames/s"
    );
    drop(ws);
    drop(fast);
    server.interrupt();
}

#[test]
fn oversized_messages_and_extra_connections_are_refused_at_their_limits() {
    use std::io::{Read, Write};
    let _serial = serial();
    let server = Server::start(&["--random", "1", "--fps", "10", "--max-connections", "6"]);
    let mut v = Viewer::connect(&server);
    let _ = v.frames(3);
    let rss0 = server.status("VmRSS");
    let threads0 = server.status("Threads");
    // One frame that says it is 64 MiB, unfinished (FIN clear): closed at its
    // header with 1009, before it holds anything.
    // The handshake by hand, read to the end of its head only: a WebSocket
    // client would buffer the server's first frames and lose them with its
    // stream.
    let mut raw = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    raw.set_read_timeout(Some(WAIT)).unwrap();
    let ws_path = format!("/ws?token={}", server.token);
    raw.write_all(&request(&server, &ws_path, &UPGRADE))
        .unwrap();
    let mut reply = Vec::new();
    while !reply.ends_with(b"\r\n\r\n") {
        let mut b = [0u8; 1];
        raw.read_exact(&mut b).unwrap();
        reply.push(b[0]);
    }
    assert!(
        reply.starts_with(b"HTTP/1.1 101"),
        "{}",
        String::from_utf8_lossy(&reply)
    );
    let mut head = vec![0x01u8, 0x80 | 127];
    head.extend((64u64 << 20).to_be_bytes());
    head.extend([1, 2, 3, 4]);
    raw.write_all(&head).unwrap();
    // Some of its body; the server stops reading at the header.
    let _ = raw.write_all(&vec![0u8; 1 << 20]);
    let mut answer = Vec::new();
    let _ = raw.read_to_end(&mut answer);
    // The server's frames in order (unmasked): its hello, maybe frames, then
    // the close frame with code 1009 (0x03f1) and the reason.
    let mut close = None;
    let mut at = 0usize;
    while at + 2 <= answer.len() {
        let (op, len7) = (answer[at] & 0x0f, (answer[at + 1] & 0x7f) as usize);
        let (len, head) = match len7 {
            126 => (
                u16::from_be_bytes([answer[at + 2], answer[at + 3]]) as usize,
                4,
            ),
            127 => (
                u64::from_be_bytes(answer[at + 2..at + 10].try_into().unwrap()) as usize,
                10,
            ),
            n => (n, 2),
        };
        let body = answer.get(at + head..at + head + len);
        if op == 8 {
            close = body;
            break;
        }
        at += head + len;
    }
    let close = close.unwrap_or_else(|| panic!("no close frame in {} bytes", answer.len()));
    assert_eq!(&close[..2], &[0x03, 0xf1], "{close:?}");
    assert!(
        String::from_utf8_lossy(&close[2..]).contains("4096"),
        "{close:?}"
    );
    // Small fragments of a message that never ends: closed when they pass 4 KiB.
    let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    stream.set_read_timeout(Some(WAIT)).unwrap();
    let (mut ws, _) = tungstenite::client(server.ws_url(), stream).unwrap();
    use tungstenite::protocol::frame::Frame;
    use tungstenite::protocol::frame::coding::{CloseCode, Data, OpCode};
    let mut closed = None;
    for k in 0..64 {
        let op = OpCode::Data(if k == 0 { Data::Text } else { Data::Continue });
        if ws
            .send(Message::Frame(Frame::message(vec![b'a'; 1000], op, false)))
            .is_err()
        {
            break;
        }
        if k == 10 {
            closed = loop {
                match ws.read() {
                    Ok(Message::Close(c)) => break c,
                    Ok(_) => {}
                    Err(e) => panic!("no close frame: {e}"),
                }
            };
            break;
        }
    }
    let closed = closed.expect("closed with a frame");
    assert_eq!(closed.code, CloseCode::Size, "{closed:?}");
    let rss1 = server.status("VmRSS");
    assert!(rss1 < rss0 + 50_000, "RSS {rss0} -> {rss1} kB");
    // Their slots come back once they go (the server drains a closed socket
    // until its client leaves, for 2 s at most).
    drop((raw, ws));
    std::thread::sleep(Duration::from_millis(500));
    // Five more viewers fill the six connections; a seventh is refused in words.
    let mut more: Vec<Viewer> = (0..5).map(|_| Viewer::connect(&server)).collect();
    for m in &mut more {
        m.text("scene");
    }
    let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    stream.set_read_timeout(Some(WAIT)).unwrap();
    match tungstenite::client(server.ws_url(), stream) {
        Err(tungstenite::HandshakeError::Failure(tungstenite::Error::Http(r))) => {
            assert_eq!(r.status(), 503);
            let body =
                String::from_utf8_lossy(r.body().as_deref().unwrap_or_default()).into_owned();
            assert!(body.contains("too many connections"), "{body}");
        }
        other => panic!("a seventh connection: {:?}", other.map(|_| ())),
    }
    // Hundreds of idle sockets take no thread each.
    let idle: Vec<TcpStream> = (0..300)
        .map(|_| TcpStream::connect(("127.0.0.1", server.port)).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let threads1 = server.status("Threads");
    assert!(threads1 <= threads0 + 8, "threads {threads0} -> {threads1}");
    drop(idle);
    // A slot given back is a slot to take.
    more.pop();
    let t = Instant::now();
    let mut back = loop {
        let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
        stream.set_read_timeout(Some(WAIT)).unwrap();
        if let Ok((ws, _)) = tungstenite::client(server.ws_url(), stream) {
            break ws;
        }
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "no slot after a viewer left"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(back.read().is_ok());
    assert!(
        v.frames(3).0.len() == 3,
        "the first viewer still gets frames"
    );
    drop((v, more, back));
    let said = server.interrupt();
    assert!(said.contains("connections refused"), "{said}");
}

#[test]
fn counts_and_speeds_out_of_range_are_refused_in_one_line() {
    let _serial = serial();
    let server = Server::start(&["--random", "1", "--fps", "25"]);
    let mut v = Viewer::connect(&server);
    let _ = v.frames(5);
    v.ok(r#"{"type": "pause"}"#);
    let before = v.stats();
    let r = v.command(r#"{"type": "drawn", "frames": 18446744073709551615}"#);
    assert_eq!(
        (r["type"].as_str(), r["command"].as_str()),
        (Some("error"), Some("drawn")),
        "{r}"
    );
    let r = v.command(r#"{"type": "emit", "velocity": [1e38, 0, 0]}"#);
    assert_eq!(r["type"], "error", "{r}");
    let m = r["message"].as_str().unwrap();
    assert!(m.contains("10 m/s") && !m.contains('\n'), "{m}");
    let after = v.stats();
    for key in ["frame", "particles", "gravity", "error"] {
        assert_eq!(before[key], after[key], "{key}");
    }
    // Frames still come (the count was not taken for flow control).
    v.ok(r#"{"type": "resume"}"#);
    let (frames, _) = v.frames(10);
    assert!(frames.iter().all(|f| f.pos.len() == 6000));
    drop(v);
    server.interrupt();
}

#[test]
fn serve_refuses_bad_flags_in_one_line() {
    let _serial = serial();
    let out = Command::new(env!("CARGO_BIN_EXE_micelle"))
        .args(["serve", "--port", "0", "--model", "no/such.safetensors"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("no/such.safetensors"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_micelle"))
        .args(["serve", "--port", "0", "--fps", "-1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}
