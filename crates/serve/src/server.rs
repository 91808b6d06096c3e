//! The server: one acceptor on 127.0.0.1, one thread per connection (at most
//! [`Limits::max_connections`]), and the simulation thread that owns the
//! [`Live`] simulation.
//!
//! The simulation never waits for a socket: after each step it replaces the
//! one published frame, and each viewer's thread sends the newest frame when
//! its socket has taken the last one — a slow browser gets fewer frames, not
//! late ones. Commands go the other way through a small queue per connection
//! (its [`Mailbox`], dropped with it) and are applied between two frames,
//! taking turns between the connections, for at most
//! [`Limits::command_budget`]; what they changed is published once, then each
//! is answered on the socket it came from. A connection whose queue is full is
//! told it is busy (docs/serve.md, "Limits").

use crate::http::{self, Gate};
use crate::{ServeError, frame};
use micelle_sim::SolverKind;
use micelle_sim::interactive::{Command, Live, LiveConfig, LiveStats};
use serde::Serialize;
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{Ipv4Addr, Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Sender};
use std::sync::{Arc, Condvar, Mutex, Weak};
use std::thread;
use std::time::{Duration, Instant};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::protocol::frame::CloseFrame;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::{Bytes, Message, WebSocket};

/// Frames a page that says how many it has drawn (`{"type": "drawn", "frames":
/// N}`) may have on the way: without this the sockets' and the browser's
/// buffers hold dozens of frames of a page that draws slowly, and every reply
/// waits behind them.
const MAX_IN_FLIGHT: u64 = 2;

/// How often a viewer gets the numbers (s).
const STATS_INTERVAL: Duration = Duration::from_millis(250);

/// How often the numbers are measured while running.
const MEASURE_INTERVAL: Duration = Duration::from_millis(200);

/// How long a thread sleeps when it has nothing to do, between looks at the
/// stop flag and its socket.
const IDLE: Duration = Duration::from_millis(4);

/// Messages a viewer's thread reads before it looks at its replies and frames
/// again.
const READ_BATCH: usize = 64;

/// A viewer socket's kernel send buffer (bytes; Linux doubles it): about two
/// frames of 8,000 particles.
const SEND_BUFFER: usize = 256 * 1024;

/// How long a connection refused for the limit is drained before it is closed
/// (closing with its request unread would reset the answer away).
const LINGER: Duration = Duration::from_secs(2);

/// Refused connections drained at once; beyond, the oldest is closed.
const MAX_LINGERING: usize = 256;

/// What one client, and all of them together, may hold or send. Each is a
/// flag of `micelle serve` (README, `serve`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Connections open at once: pages, scripts and viewers. One more is
    /// answered 503 at once, without a thread.
    pub max_connections: usize,
    /// Largest message a viewer may send, and the most an unfinished one may
    /// hold (bytes); a longer one closes its connection (1009, too big).
    pub max_message_bytes: usize,
    /// Commands of one connection waiting to be applied; one more is answered
    /// "busy" and dropped.
    pub max_queued: usize,
    /// Longest the simulation spends applying commands between two frames
    /// (at least one command is applied each time).
    pub command_budget: Duration,
}

impl Default for Limits {
    fn default() -> Limits {
        Limits {
            max_connections: 32,
            max_message_bytes: 4096,
            max_queued: 8,
            command_budget: Duration::from_millis(10),
        }
    }
}

/// Who may use the server.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// The page and the WebSocket need the token made at start (in the
    /// address printed).
    Token,
    /// Any program on this machine that names the server may use it; browsers
    /// still only from its own page (`--no-token`).
    Open,
}

/// What `micelle serve` runs.
pub struct ServeConfig {
    /// The scene, the models and their options.
    pub live: LiveConfig,
    /// The solver at the start.
    pub solver: SolverKind,
    /// Frames per second the simulation is held to (50: real time); 0 steps as
    /// fast as the solver can.
    pub fps: f64,
    /// What clients may hold and send.
    pub limits: Limits,
}

/// A bound, not yet running server.
pub struct Server {
    listener: TcpListener,
    gate: Gate,
}

/// What a server did, when it stops.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ServeSummary {
    /// Viewers that connected.
    pub viewers: usize,
    /// Frames the simulation stepped.
    pub frames: usize,
    /// Commands applied.
    pub commands: usize,
    /// Requests the gate refused (foreign Host or Origin, no token).
    pub refused_requests: usize,
    /// Connections refused for the limit.
    pub refused_connections: usize,
}

/// The one frame on offer, and the latest numbers.
struct Published {
    seq: u64,
    frame: Bytes,
    stats: Arc<LiveStats>,
    stats_seq: u64,
}

/// One connection's commands on their way to the simulation and the answers
/// on their way back. The connection holds it; the simulation only a weak
/// reference, so what waits in it goes with the connection.
#[derive(Default)]
struct Mailbox {
    commands: VecDeque<Command>,
    replies: VecDeque<String>,
}

struct Shared {
    latest: Mutex<Published>,
    changed: Condvar,
    /// The connections' mailboxes; `bell` rings when a command is posted.
    mailboxes: Mutex<Vec<Weak<Mutex<Mailbox>>>>,
    bell: Condvar,
    /// Viewers connected now, and since the start.
    viewers: AtomicUsize,
    viewers_seen: AtomicUsize,
    /// Connections open now (their threads).
    connections: AtomicUsize,
    refused_requests: AtomicUsize,
    stop: Arc<AtomicBool>,
    /// The scene message every viewer gets first.
    hello: String,
    gate: Gate,
    limits: Limits,
}

impl Shared {
    fn publish(&self, frame: Option<Bytes>, stats: Option<LiveStats>) {
        let Ok(mut p) = self.latest.lock() else {
            return;
        };
        if let Some(f) = frame {
            p.frame = f;
            p.seq += 1;
        }
        if let Some(s) = stats {
            p.stats = Arc::new(s);
            p.stats_seq += 1;
        }
        self.changed.notify_all();
    }

    /// A mailbox for a new connection.
    fn open_mailbox(&self) -> Arc<Mutex<Mailbox>> {
        let mailbox = Arc::new(Mutex::new(Mailbox::default()));
        if let Ok(mut list) = self.mailboxes.lock() {
            list.retain(|w| w.strong_count() > 0);
            list.push(Arc::downgrade(&mailbox));
        }
        mailbox
    }

    /// Queues `cmd` for the simulation; false (and `cmd` dropped) when the
    /// connection already has [`Limits::max_queued`] waiting.
    fn post(&self, mailbox: &Mutex<Mailbox>, cmd: Command) -> bool {
        match mailbox.lock() {
            Ok(mut m) if m.commands.len() < self.limits.max_queued => m.commands.push_back(cmd),
            _ => return false,
        }
        // Rung under the list's lock: the simulation looks for commands and
        // starts waiting under it, so the ring cannot fall between the two.
        let _list = self.mailboxes.lock();
        self.bell.notify_one();
        true
    }

    /// Waits up to `wait` for a command to be posted.
    fn wait_for_commands(&self, wait: Duration) {
        let Ok(list) = self.mailboxes.lock() else {
            return;
        };
        let pending = list
            .iter()
            .filter_map(Weak::upgrade)
            .any(|m| m.lock().is_ok_and(|m| !m.commands.is_empty()));
        if !pending && !wait.is_zero() {
            let _ = self.bell.wait_timeout(list, wait);
        }
    }

    /// The connections that are still open, starting with the one after
    /// `turn`'s, so that a budget cut short does not always favour the first.
    fn open_mailboxes(&self, turn: usize) -> Vec<Arc<Mutex<Mailbox>>> {
        let Ok(mut list) = self.mailboxes.lock() else {
            return Vec::new();
        };
        list.retain(|w| w.strong_count() > 0);
        let mut open: Vec<_> = list.iter().filter_map(Weak::upgrade).collect();
        if !open.is_empty() {
            let k = turn % open.len();
            open.rotate_left(k);
        }
        open
    }
}

/// Holds one of [`Limits::max_connections`] while its connection lasts.
struct Slot<'a>(&'a AtomicUsize);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A connection refused for the limit: answered at once, drained until its
/// client closes or [`LINGER`] is over.
struct Refused {
    stream: TcpStream,
    since: Instant,
}

impl Refused {
    fn new(stream: TcpStream, limit: usize) -> Option<Refused> {
        stream.set_nonblocking(true).ok()?;
        // A fresh socket's buffer takes the short answer whole.
        let _ = (&stream).write_all(http::too_many_connections(limit).as_bytes());
        let _ = stream.shutdown(Shutdown::Write);
        Some(Refused {
            stream,
            since: Instant::now(),
        })
    }

    /// Reads what arrived; false once it can be closed.
    fn drain(&mut self) -> bool {
        drain(&self.stream, self.since)
    }
}

/// Reads and drops what a closing client sent (its socket non-blocking);
/// false once the socket can be closed: the client left, or [`LINGER`] after
/// `since`. Closing with data unread would reset our last answer away.
fn drain(mut stream: &TcpStream, since: Instant) -> bool {
    let mut buf = [0u8; 16 * 1024];
    loop {
        match stream.read(&mut buf) {
            Ok(0) => return false,
            Ok(_) => {}
            Err(e) if e.kind() == ErrorKind::WouldBlock => return since.elapsed() < LINGER,
            Err(_) => return false,
        }
    }
}

impl Server {
    /// Binds 127.0.0.1:`port` (0: a free port); loopback only. With
    /// [`Access::Token`] a fresh token guards the page and the WebSocket.
    pub fn bind(port: u16, access: Access) -> Result<Server, ServeError> {
        let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, port));
        let listener = TcpListener::bind(addr).map_err(|e| ServeError::Bind { addr, error: e })?;
        let token = match access {
            Access::Token => Some(Gate::random_token()?),
            Access::Open => None,
        };
        let gate = Gate::new(listener.local_addr()?.port(), token);
        Ok(Server { listener, gate })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        Ok(self.listener.local_addr()?)
    }

    /// The address a user opens (with the token, if there is one).
    pub fn url(&self) -> String {
        self.gate.url()
    }

    /// The run's token, if it has one.
    pub fn token(&self) -> Option<&str> {
        self.gate.token()
    }

    /// Serves until `stop` is set: the page at `/`, the frames and commands at
    /// `/ws`. `log` gets one line per viewer, per refused request and per
    /// simulation error.
    pub fn run(
        self,
        config: ServeConfig,
        stop: Arc<AtomicBool>,
        log: &(dyn Fn(&str) + Sync),
    ) -> Result<ServeSummary, ServeError> {
        let (lo, hi) = config.live.bounds();
        let solvers: Vec<&str> = config.live.solvers().iter().map(|s| s.name()).collect();
        let hello = serde_json::json!({
            "type": "scene",
            "scene": config.live.start.scene_id,
            "box": [lo, hi],
            "particle_radius": micelle_core::PARTICLE_RADIUS,
            "solvers": solvers,
            "fps": config.fps,
        })
        .to_string();
        let limits = config.limits;
        let shared = Arc::new(Shared {
            latest: Mutex::new(Published {
                seq: 0,
                frame: Bytes::new(),
                stats: Arc::new(LiveStats::default()),
                stats_seq: 0,
            }),
            changed: Condvar::new(),
            mailboxes: Mutex::new(Vec::new()),
            bell: Condvar::new(),
            viewers: AtomicUsize::new(0),
            viewers_seen: AtomicUsize::new(0),
            connections: AtomicUsize::new(0),
            refused_requests: AtomicUsize::new(0),
            stop,
            hello,
            gate: self.gate.clone(),
            limits,
        });
        let (ready_tx, ready_rx) = mpsc::channel();
        let mut summary = ServeSummary::default();
        thread::scope(|scope| {
            let sim_shared = Arc::clone(&shared);
            let sim = scope.spawn(move || simulate(config, &sim_shared, ready_tx, log));
            // The simulation is made in its own thread (a solver is not Send);
            // serving starts once it stands.
            match ready_rx.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return Err(e),
                Err(_) => return Err(ServeError::Stopped("the simulation thread ended".into())),
            }
            self.listener.set_nonblocking(true)?;
            let mut refused: VecDeque<Refused> = VecDeque::new();
            let (mut over_limit, mut unlogged, mut logged_at) = (0usize, 0usize, None::<Instant>);
            while !shared.stop.load(Ordering::SeqCst) {
                refused.retain_mut(Refused::drain);
                match self.listener.accept() {
                    Ok((stream, peer)) => {
                        if shared.connections.load(Ordering::SeqCst) >= limits.max_connections {
                            over_limit += 1;
                            unlogged += 1;
                            if refused.len() == MAX_LINGERING {
                                refused.pop_front();
                            }
                            refused.extend(Refused::new(stream, limits.max_connections));
                            // One line a second at most, however many come.
                            if logged_at.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                                log(&format!(
                                    "refused {unlogged} connection(s) beyond --max-connections {}",
                                    limits.max_connections
                                ));
                                (unlogged, logged_at) = (0, Some(Instant::now()));
                            }
                            continue;
                        }
                        shared.connections.fetch_add(1, Ordering::SeqCst);
                        let shared = Arc::clone(&shared);
                        scope.spawn(move || {
                            let _slot = Slot(&shared.connections);
                            if let Err(e) = connection(stream, &shared, log) {
                                log(&format!("{peer}: {e}"));
                            }
                        });
                    }
                    Err(e) if e.kind() == ErrorKind::WouldBlock => thread::sleep(IDLE * 5),
                    Err(e) => log(&format!("accept: {e}")),
                }
            }
            shared.changed.notify_all();
            let (frames, commands) = sim
                .join()
                .map_err(|_| ServeError::Stopped("the simulation thread panicked".into()))??;
            summary = ServeSummary {
                viewers: shared.viewers_seen.load(Ordering::SeqCst),
                frames,
                commands,
                refused_requests: shared.refused_requests.load(Ordering::SeqCst),
                refused_connections: over_limit,
            };
            Ok(())
        })?;
        Ok(summary)
    }
}

/// The simulation thread: commands between frames (within the budget), steps
/// paced to `fps` while anyone watches, every frame published. Returns frames
/// stepped and commands applied.
fn simulate(
    config: ServeConfig,
    shared: &Shared,
    ready: Sender<Result<(), ServeError>>,
    log: &(dyn Fn(&str) + Sync),
) -> Result<(usize, usize), ServeError> {
    let mut live = match Live::new(config.live, config.solver) {
        Ok(l) => l,
        Err(e) => {
            let _ = ready.send(Err(e.into()));
            return Ok((0, 0));
        }
    };
    let _ = ready.send(Ok(()));
    let period = (config.fps > 0.0).then(|| Duration::from_secs_f64(1.0 / config.fps));
    let encode = |live: &Live| Bytes::from(frame::encode(&live.state().pos, &live.state().vel));
    shared.publish(Some(encode(&live)), Some(live.stats()));
    let mut published = live.version();
    let (mut frames, mut commands, mut turn) = (0usize, 0usize, 0usize);
    let mut next = Instant::now();
    let mut measured = Instant::now();
    let stepping = |live: &Live| shared.viewers.load(Ordering::SeqCst) > 0 && live.wants_step();
    while !shared.stop.load(Ordering::SeqCst) {
        // Nobody watching, paused, or early for the next frame: wait for a command.
        let wait = if stepping(&live) {
            period.map_or(Duration::ZERO, |_| {
                next.saturating_duration_since(Instant::now())
            })
        } else {
            IDLE * 10
        };
        shared.wait_for_commands(wait);
        let replies = apply_commands(&mut live, shared, &mut turn);
        if !replies.is_empty() {
            commands += replies.iter().filter(|(_, _, ok)| *ok).count();
            // What the commands changed, once for all of them, before their
            // replies: numbers sent after a reply show its change. A frame
            // only if the fluid changed (most commands change the numbers).
            let fresh = (live.version() != published).then(|| encode(&live));
            published = live.version();
            shared.publish(fresh, Some(live.stats()));
            measured = Instant::now();
            for (mailbox, reply, _) in replies {
                if let Ok(mut m) = mailbox.lock() {
                    m.replies.push_back(reply);
                }
            }
            shared.changed.notify_all();
        }
        if !stepping(&live) || period.is_some_and(|_| Instant::now() < next) {
            continue;
        }
        match live.advance() {
            Ok(true) => {
                frames += 1;
                let stats =
                    (measured.elapsed() >= MEASURE_INTERVAL || !live.wants_step()).then(|| {
                        measured = Instant::now();
                        live.stats()
                    });
                published = live.version();
                shared.publish(Some(encode(&live)), stats);
            }
            Ok(false) => {}
            Err(e) => {
                log(&e.to_string());
                shared.publish(None, Some(live.stats()));
            }
        }
        if let Some(p) = period {
            // A late frame is made up for by at most one period: after a slow
            // one the clock does not rush through the frames it missed.
            next += p;
            if let Some(floor) = Instant::now().checked_sub(p) {
                next = next.max(floor);
            }
        }
    }
    Ok((frames, commands))
}

/// Applies the waiting commands, one per connection in turn, until none wait
/// or [`Limits::command_budget`] is spent; returns each one's mailbox, answer,
/// and whether it was applied.
fn apply_commands(
    live: &mut Live,
    shared: &Shared,
    turn: &mut usize,
) -> Vec<(Arc<Mutex<Mailbox>>, String, bool)> {
    let start = Instant::now();
    let mut out = Vec::new();
    let open = shared.open_mailboxes(*turn);
    *turn = turn.wrapping_add(1);
    loop {
        let mut any = false;
        for mailbox in &open {
            let Some(cmd) = mailbox.lock().ok().and_then(|mut m| m.commands.pop_front()) else {
                continue;
            };
            any = true;
            let kind = cmd.kind();
            let (answer, ok) = match live.apply(cmd) {
                Ok(message) => (
                    serde_json::json!({"type": "ok", "command": kind, "message": message})
                        .to_string(),
                    true,
                ),
                Err(e) => (refusal(Some(kind), &e.to_string()), false),
            };
            out.push((Arc::clone(mailbox), answer, ok));
            if start.elapsed() >= shared.limits.command_budget {
                return out;
            }
        }
        if !any {
            return out;
        }
    }
}

/// One connection: a page or asset request, or the WebSocket.
fn connection(
    stream: TcpStream,
    shared: &Shared,
    log: &(dyn Fn(&str) + Sync),
) -> Result<(), ServeError> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    let peer = stream.peer_addr()?;
    match http::route(&stream, &shared.gate)? {
        http::Route::WebSocket => {
            let max = shared.limits.max_message_bytes;
            let config = WebSocketConfig::default()
                .read_buffer_size(16 * 1024)
                .max_message_size(Some(max))
                .max_frame_size(Some(max));
            let ws = tungstenite::accept_with_config(stream, Some(config))
                .map_err(|e| ServeError::WebSocket(format!("handshake: {e}")))?;
            // The kernel's own buffer would hold seconds of frames for a slow
            // viewer (it grows to megabytes): a few frames, and the newest is
            // never far behind.
            socket2::SockRef::from(ws.get_ref()).set_send_buffer_size(SEND_BUFFER)?;
            shared.viewers.fetch_add(1, Ordering::SeqCst);
            shared.viewers_seen.fetch_add(1, Ordering::SeqCst);
            log(&format!("viewer {peer} connected"));
            let r = viewer(ws, shared);
            shared.viewers.fetch_sub(1, Ordering::SeqCst);
            log(&format!("viewer {peer} left"));
            match r {
                Err(ServeError::Left) => Ok(()),
                r => r,
            }
        }
        http::Route::Refused(why) => {
            shared.refused_requests.fetch_add(1, Ordering::SeqCst);
            log(&format!("refused {peer}: {why}"));
            Ok(())
        }
        http::Route::Answered => Ok(()),
    }
}

/// Sends one message; false when the socket cannot take it now (it is kept and
/// goes out with the next flush: tungstenite queues a message before it
/// writes, so a full socket is no error).
fn send(ws: &mut WebSocket<TcpStream>, msg: Message) -> Result<bool, ServeError> {
    match ws.write(msg) {
        Ok(()) => flush(ws),
        Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => Ok(false),
        Err(e) => Err(ws_error(e)),
    }
}

/// Flushes; false while the socket is still full.
fn flush(ws: &mut WebSocket<TcpStream>) -> Result<bool, ServeError> {
    match ws.flush() {
        Ok(()) => Ok(true),
        Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => Ok(false),
        Err(e) => Err(ws_error(e)),
    }
}

/// A viewer that went away (a close frame, or a closed tab's reset) ends its
/// thread quietly; anything else is an error to log.
fn ws_error(e: tungstenite::Error) -> ServeError {
    use tungstenite::Error as E;
    match &e {
        E::ConnectionClosed
        | E::AlreadyClosed
        | E::Protocol(
            tungstenite::error::ProtocolError::ResetWithoutClosingHandshake
            | tungstenite::error::ProtocolError::SendAfterClosing,
        ) => ServeError::Left,
        E::Io(io)
            if matches!(
                io.kind(),
                ErrorKind::ConnectionReset
                    | ErrorKind::ConnectionAborted
                    | ErrorKind::BrokenPipe
                    | ErrorKind::UnexpectedEof
            ) =>
        {
            ServeError::Left
        }
        _ => ServeError::WebSocket(e.to_string()),
    }
}

/// A read that failed: a message over the limit is answered with a close
/// (1009, too big) before the connection ends. What the client still sends is
/// read and dropped for up to [`LINGER`], so that closing with it unread does
/// not reset the close frame away.
fn read_failed(ws: &mut WebSocket<TcpStream>, e: tungstenite::Error, max: usize) -> ServeError {
    if let tungstenite::Error::Capacity(c) = &e {
        let why = format!("message over {max} bytes (--max-message-bytes)");
        let _ = ws.close(Some(CloseFrame {
            code: CloseCode::Size,
            reason: why.clone().into(),
        }));
        let _ = ws.flush();
        let _ = ws.get_ref().shutdown(Shutdown::Write);
        let since = Instant::now();
        while drain(ws.get_ref(), since) {
            thread::sleep(IDLE);
        }
        return ServeError::WebSocket(format!("{why}: {c}; closed"));
    }
    ws_error(e)
}

/// The `error` reply to a message that changed nothing: its command's type
/// where it parsed, and why.
fn refusal(command: Option<&str>, message: &str) -> String {
    let mut v = serde_json::json!({"type": "error", "message": message});
    if let Some(c) = command {
        v["command"] = c.into();
    }
    v.to_string()
}

/// The N of a page's `{"type": "drawn", "frames": N}` (the frames it has
/// received and drawn so far): flow control between this thread and the page,
/// not a command to the simulation.
fn drawn_count(text: &str) -> Option<u64> {
    let v: serde_json::Value = serde_json::from_str(text).ok()?;
    let o = v.as_object().filter(|o| o.len() == 2)?;
    (o.get("type")?.as_str()? == "drawn").then_some(())?;
    o.get("frames")?.as_u64()
}

/// A viewer's text message: a `drawn` count (flow control, `counts` = frames
/// sent and drawn so far) or a command, posted to the connection's mailbox
/// (then counted in `unanswered` and answered later). Returns the answer due
/// now, if any: a refusal, or "busy".
fn take_text(
    text: &str,
    shared: &Shared,
    mailbox: &Mutex<Mailbox>,
    (sent_frames, drawn): (u64, &mut Option<u64>),
    unanswered: &mut usize,
) -> Option<String> {
    if let Some(n) = drawn_count(text) {
        // No page has drawn more frames than it was sent.
        if n > sent_frames {
            let why = format!("drawn: {n} frames, but {sent_frames} were sent");
            return Some(refusal(Some("drawn"), &why));
        }
        *drawn = Some(n.max(drawn.unwrap_or(0)));
        return None;
    }
    let cmd = match Command::parse(text) {
        Ok(cmd) => cmd,
        Err(e) => return Some(refusal(None, &e.to_string())),
    };
    let kind = cmd.kind();
    if shared.post(mailbox, cmd) {
        *unanswered += 1;
        return None;
    }
    let busy = format!(
        "busy: {} commands of this connection wait to be applied; this one was dropped",
        shared.limits.max_queued
    );
    Some(refusal(Some(kind), &busy))
}

/// A viewer's socket: its commands in, the newest frame and the numbers out.
fn viewer(mut ws: WebSocket<TcpStream>, shared: &Shared) -> Result<(), ServeError> {
    ws.get_mut().set_nonblocking(true)?;
    let mailbox = shared.open_mailbox();
    let mut flushed = send(&mut ws, Message::text(shared.hello.clone()))?;
    let (mut sent_seq, mut sent_stats) = (0u64, 0u64);
    // Frames sent, and how many of them the page said it has (None: it does
    // not say). A count, not one message per frame: a page that got two
    // frames between two drawings acknowledges both at once.
    let (mut sent_frames, mut drawn) = (0u64, None::<u64>);
    // Commands passed on and not yet answered: the simulation publishes what a
    // command changed and then answers, so a frame or numbers sent in between
    // would reach the page before the answer (and a page that waits for the
    // answer would take them for older ones). They wait for it.
    let mut unanswered = 0usize;
    let mut stats_at = Instant::now();
    let mut delivered: VecDeque<Instant> = Default::default();
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            let _ = ws.close(None);
            let _ = ws.flush();
            return Ok(());
        }
        let mut busy = false;
        // Its messages, while its socket takes the answers: a client that does
        // not read is not read either, and its sends wait in its own kernel.
        for _ in 0..READ_BATCH {
            if !flushed {
                break;
            }
            let msg = match ws.read() {
                Ok(m) => m,
                Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) => return Err(read_failed(&mut ws, e, shared.limits.max_message_bytes)),
            };
            busy = true;
            let answer = match msg {
                Message::Text(t) => take_text(
                    t.as_str(),
                    shared,
                    &mailbox,
                    (sent_frames, &mut drawn),
                    &mut unanswered,
                ),
                Message::Binary(_) => Some(refusal(None, "bad message: commands are JSON text")),
                // The page closes: the reply to its close frame is queued;
                // nothing may be sent after it.
                Message::Close(_) => {
                    let _ = ws.flush();
                    return Ok(());
                }
                _ => None,
            };
            if let Some(a) = answer {
                flushed = send(&mut ws, Message::text(a))?;
            }
        }
        let replies: Vec<String> = match mailbox.lock() {
            Ok(mut m) => m.replies.drain(..).collect(),
            Err(_) => return Err(ServeError::Stopped("a mailbox was poisoned".into())),
        };
        for r in replies {
            flushed = send(&mut ws, Message::text(r))?;
            unanswered = unanswered.saturating_sub(1);
            busy = true;
        }
        if !flushed {
            flushed = flush(&mut ws)?;
        }
        if unanswered > 0 || !flushed {
            if !busy {
                thread::sleep(IDLE);
            }
            continue;
        }
        let (frame, stats) = match shared.latest.lock() {
            Ok(p) => (
                (p.seq > sent_seq).then(|| (p.seq, p.frame.clone())),
                (p.stats_seq > sent_stats || stats_at.elapsed() >= STATS_INTERVAL)
                    .then(|| (p.stats_seq, Arc::clone(&p.stats))),
            ),
            Err(_) => return Err(ServeError::Stopped("the simulation thread panicked".into())),
        };
        // A new frame goes out only once the last one has left: a slow
        // browser skips frames instead of queueing them.
        let room = drawn.is_none_or(|d| sent_frames < d.saturating_add(MAX_IN_FLIGHT));
        if room && let Some((seq, bytes)) = frame {
            flushed = send(&mut ws, Message::Binary(bytes))?;
            sent_seq = seq;
            sent_frames += 1;
            let now = Instant::now();
            delivered.push_back(now);
            while delivered
                .front()
                .is_some_and(|t| now.duration_since(*t) > Duration::from_secs(1))
            {
                delivered.pop_front();
            }
            busy = true;
        }
        if let Some((seq, s)) = stats
            && stats_at.elapsed() >= STATS_INTERVAL / 5
        {
            let mut v = serde_json::to_value(&*s).unwrap_or_default();
            v["type"] = "stats".into();
            v["delivered_fps"] = delivered.len().into();
            flushed = send(&mut ws, Message::text(v.to_string()))?;
            sent_stats = seq;
            stats_at = Instant::now();
        }
        if !busy && let Ok(p) = shared.latest.lock() {
            let _ = shared.changed.wait_timeout(p, IDLE);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_drawn_count_is_flow_control() {
        assert_eq!(drawn_count(r#"{"type": "drawn", "frames": 12}"#), Some(12));
        for other in [
            r#"{"type": "drawn"}"#,
            r#"{"type": "drawn", "frames": -1}"#,
            r#"{"type": "drawn", "frames": 3, "x": 1}"#,
            r#"{"type": "step", "frames": 3}"#,
            "drawn",
        ] {
            assert_eq!(drawn_count(other), None, "{other}");
        }
    }
}
