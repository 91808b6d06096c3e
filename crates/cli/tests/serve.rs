//! `micelle serve` end to end, on loopback: the binary on a free port, a
//! WebSocket client that takes frames at 6,000 particles, sends every command
//! the page sends and sees each one act in the frames, then Ctrl-C (SIGINT).
//! Every wait is bounded; a watchdog kills the server if the test hangs.

use micelle_serve::frame::{self, Frame};
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tungstenite::{Message, WebSocket};

/// The longest any one wait may take.
const WAIT: Duration = Duration::from_secs(60);

struct Server {
    child: Child,
    port: u16,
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
        // The watchdog: a hung test must not leave a server behind.
        let pid = child.id();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs(600));
            let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
        });
        Server {
            child,
            port,
            stdout,
        }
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
    fn connect(port: u16) -> Viewer {
        let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
        stream.set_read_timeout(Some(WAIT)).unwrap();
        let (ws, _) = tungstenite::client(format!("ws://127.0.0.1:{port}/ws"), stream).unwrap();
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
        let t = Instant::now();
        loop {
            if let Some(i) = self
                .texts
                .iter()
                .position(|v| v["type"] == "ok" || v["type"] == "error")
            {
                let v = self.texts.remove(i);
                return v;
            }
            assert!(t.elapsed() < WAIT, "no reply to {msg}");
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
    let server = Server::start(&["--random", "1", "--fps", "0"]);
    let mut v = Viewer::connect(server.port);
    let scene = v.text("scene");
    assert!(scene["solvers"].as_array().unwrap().len() == 3, "{scene}");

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
    let mut again = Viewer::connect(server.port);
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

#[test]
fn the_page_and_its_assets_are_served_and_other_paths_are_not() {
    use std::io::{Read, Write};
    let server = Server::start(&["--random", "2", "--solver", "dfsph"]);
    let get = |path: &str| -> String {
        let mut s = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
        s.set_read_timeout(Some(WAIT)).unwrap();
        write!(s, "GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    };
    let page = get("/");
    assert!(
        page.starts_with("HTTP/1.1 200"),
        "{}",
        &page[..40.min(page.len())]
    );
    assert!(page.contains("<script type=\"module\" src=\"/viewer.js\">"));
    assert!(get("/viewer.js").contains("./three.module.min.js"));
    assert!(get("/three.module.min.js").contains("Three.js Authors"));
    assert!(get("/etc/passwd").starts_with("HTTP/1.1 404"));
    assert!(get("/ws").starts_with("HTTP/1.1 426"));
    server.interrupt();
}

#[test]
fn serve_refuses_bad_flags_in_one_line() {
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
