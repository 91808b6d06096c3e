//! The server: one acceptor on 127.0.0.1, one thread per connection, and the
//! simulation thread that owns the [`Live`] simulation.
//!
//! The simulation never waits for a socket: after each step it replaces the
//! one published frame, and each viewer's thread sends the newest frame when
//! its socket has taken the last one — a slow browser gets fewer frames, not
//! late ones. Commands go the other way through a channel and are applied
//! between two steps; each is answered on the socket it came from.

use crate::{ServeError, frame, http};
use micelle_sim::interactive::{Command, Live, LiveConfig, LiveStats, SolverChoice};
use serde::Serialize;
use std::io::ErrorKind;
use std::net::{Ipv4Addr, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Condvar, Mutex};
use std::thread;
use std::time::{Duration, Instant};
use tungstenite::{Bytes, Message, WebSocket};

/// Frames a page that says how many it has drawn (`{"type": "drawn", "frames":
/// N}`) may have on the way: without this the sockets' and the browser's
/// buffers hold dozens of frames of a page that draws slowly, and every reply
/// waits behind them.
const MAX_IN_FLIGHT: u64 = 2;

/// How often a viewer gets the numbers (s).
const STATS_INTERVAL: Duration = Duration::from_millis(250);

/// How often the plausibility numbers are measured while running (they need a
/// neighbour search of their own).
const MEASURE_INTERVAL: Duration = Duration::from_millis(200);

/// How long a thread sleeps when it has nothing to do, between looks at the
/// stop flag and its socket.
const IDLE: Duration = Duration::from_millis(4);

/// What `micelle serve` runs.
pub struct ServeConfig {
    /// The scene, the models and their options.
    pub live: LiveConfig,
    /// The solver at the start.
    pub solver: SolverChoice,
    /// Frames per second the simulation is held to (50: real time); 0 steps as
    /// fast as the solver can.
    pub fps: f64,
}

/// A bound, not yet running server.
pub struct Server {
    listener: TcpListener,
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
}

/// The one frame on offer, and the latest numbers.
struct Published {
    seq: u64,
    frame: Bytes,
    stats: Arc<LiveStats>,
    stats_seq: u64,
}

struct Shared {
    latest: Mutex<Published>,
    changed: Condvar,
    /// Viewers connected now, and since the start.
    viewers: AtomicUsize,
    viewers_seen: AtomicUsize,
    stop: Arc<AtomicBool>,
    /// The scene message every viewer gets first.
    hello: String,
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
}

/// A command from a viewer, with the way back to it.
type Envelope = (Command, Sender<String>);

impl Server {
    /// Binds 127.0.0.1:`port` (0: a free port); loopback only.
    pub fn bind(port: u16) -> Result<Server, ServeError> {
        let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, port));
        let listener = TcpListener::bind(addr).map_err(|e| ServeError::Bind { addr, error: e })?;
        Ok(Server { listener })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        Ok(self.listener.local_addr()?)
    }

    /// Serves until `stop` is set: the page at `/`, the frames and commands at
    /// `/ws`. `log` gets one line per viewer and per simulation error.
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
        let shared = Arc::new(Shared {
            latest: Mutex::new(Published {
                seq: 0,
                frame: Bytes::new(),
                stats: Arc::new(LiveStats::default()),
                stats_seq: 0,
            }),
            changed: Condvar::new(),
            viewers: AtomicUsize::new(0),
            viewers_seen: AtomicUsize::new(0),
            stop,
            hello,
        });
        let (tx, rx) = mpsc::channel::<Envelope>();
        let (ready_tx, ready_rx) = mpsc::channel();
        let mut summary = ServeSummary::default();
        thread::scope(|scope| {
            let sim_shared = Arc::clone(&shared);
            let sim = scope.spawn(move || simulate(config, &sim_shared, rx, ready_tx, log));
            // The simulation is made in its own thread (a solver is not Send);
            // serving starts once it stands.
            match ready_rx.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return Err(e),
                Err(_) => return Err(ServeError::Stopped("the simulation thread ended".into())),
            }
            self.listener.set_nonblocking(true)?;
            while !shared.stop.load(Ordering::SeqCst) {
                match self.listener.accept() {
                    Ok((stream, peer)) => {
                        let (shared, tx) = (Arc::clone(&shared), tx.clone());
                        scope.spawn(move || {
                            if let Err(e) = connection(stream, &shared, tx, log) {
                                log(&format!("{peer}: {e}"));
                            }
                        });
                    }
                    Err(e) if e.kind() == ErrorKind::WouldBlock => thread::sleep(IDLE * 5),
                    Err(e) => log(&format!("accept: {e}")),
                }
            }
            shared.changed.notify_all();
            drop(tx);
            let (frames, commands) = sim
                .join()
                .map_err(|_| ServeError::Stopped("the simulation thread panicked".into()))??;
            summary = ServeSummary {
                viewers: shared.viewers_seen.load(Ordering::SeqCst),
                frames,
                commands,
            };
            Ok(())
        })?;
        Ok(summary)
    }
}

/// The simulation thread: commands between steps, steps paced to `fps` while
/// anyone watches, every frame published. Returns frames stepped and commands
/// applied.
fn simulate(
    config: ServeConfig,
    shared: &Shared,
    rx: Receiver<Envelope>,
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
    let (mut frames, mut commands) = (0usize, 0usize);
    let mut next = Instant::now();
    let mut measured = Instant::now();
    while !shared.stop.load(Ordering::SeqCst) {
        let viewers = shared.viewers.load(Ordering::SeqCst);
        // Nobody watching, paused, or early for the next frame: wait for a command.
        let idle = viewers == 0 || !live.wants_step();
        let wait = if idle {
            Some(IDLE * 10)
        } else {
            period.map(|_| next.saturating_duration_since(Instant::now()))
        };
        let cmd = match wait {
            Some(w) if !w.is_zero() => match rx.recv_timeout(w) {
                Ok(c) => Some(c),
                Err(RecvTimeoutError::Timeout) => None,
                Err(RecvTimeoutError::Disconnected) => break,
            },
            _ => rx.try_recv().ok(),
        };
        if let Some((cmd, reply)) = cmd {
            let kind = cmd.kind();
            let answer = match live.apply(cmd) {
                Ok(message) => {
                    commands += 1;
                    serde_json::json!({"type": "ok", "command": kind, "message": message})
                        .to_string()
                }
                Err(e) => refusal(Some(kind), &e.to_string()),
            };
            // Commands change what a paused viewer sees at once; published
            // before the reply, so that numbers sent after it show the change.
            shared.publish(Some(encode(&live)), Some(live.stats()));
            let _ = reply.send(answer);
            measured = Instant::now();
            continue;
        }
        if idle || period.is_some_and(|_| Instant::now() < next) {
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

/// One connection: a page or asset request, or the WebSocket.
fn connection(
    stream: TcpStream,
    shared: &Shared,
    tx: Sender<Envelope>,
    log: &(dyn Fn(&str) + Sync),
) -> Result<(), ServeError> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    match http::route(&stream)? {
        http::Route::WebSocket => {
            let peer = stream.peer_addr()?;
            let ws = tungstenite::accept(stream)
                .map_err(|e| ServeError::WebSocket(format!("handshake: {e}")))?;
            shared.viewers.fetch_add(1, Ordering::SeqCst);
            shared.viewers_seen.fetch_add(1, Ordering::SeqCst);
            log(&format!("viewer {peer} connected"));
            let r = viewer(ws, shared, tx);
            shared.viewers.fetch_sub(1, Ordering::SeqCst);
            log(&format!("viewer {peer} left"));
            match r {
                Err(ServeError::Left) => Ok(()),
                r => r,
            }
        }
        http::Route::Answered => Ok(()),
    }
}

/// Sends one message; false when the socket cannot take it now (it is kept and
/// goes out with the next flush).
fn send(ws: &mut WebSocket<TcpStream>, msg: Message) -> Result<bool, ServeError> {
    ws.write(msg).map_err(ws_error)?;
    flush(ws)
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

/// A viewer's socket: its commands in, the newest frame and the numbers out.
fn viewer(
    mut ws: WebSocket<TcpStream>,
    shared: &Shared,
    tx: Sender<Envelope>,
) -> Result<(), ServeError> {
    ws.get_mut().set_nonblocking(true)?;
    let (reply_tx, reply_rx) = mpsc::channel::<String>();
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
    let mut delivered: std::collections::VecDeque<Instant> = Default::default();
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            let _ = ws.close(None);
            let _ = ws.flush();
            return Ok(());
        }
        let mut busy = false;
        match ws.read() {
            Ok(Message::Text(t)) if let Some(n) = drawn_count(t.as_str()) => {
                busy = true;
                drawn = Some(n.max(drawn.unwrap_or(0)));
            }
            Ok(Message::Text(t)) => {
                busy = true;
                match Command::parse(t.as_str()) {
                    Ok(cmd) => {
                        if tx.send((cmd, reply_tx.clone())).is_err() {
                            return Ok(());
                        }
                        unanswered += 1;
                    }
                    Err(e) => {
                        flushed = send(&mut ws, Message::text(refusal(None, &e.to_string())))?;
                    }
                }
            }
            Ok(Message::Binary(_)) => {
                let m = refusal(None, "bad message: commands are JSON text");
                flushed = send(&mut ws, Message::text(m))?;
            }
            // The page closes: the reply to its close frame is queued; nothing
            // may be sent after it.
            Ok(Message::Close(_)) => {
                let _ = ws.flush();
                return Ok(());
            }
            Ok(_) => busy = true,
            Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => {}
            Err(e) => return Err(ws_error(e)),
        }
        while let Ok(r) = reply_rx.try_recv() {
            flushed = send(&mut ws, Message::text(r))?;
            unanswered = unanswered.saturating_sub(1);
            busy = true;
        }
        if !flushed {
            flushed = flush(&mut ws)?;
        }
        if unanswered > 0 {
            thread::sleep(IDLE);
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
        let room = drawn.is_none_or(|d| sent_frames < d + MAX_IN_FLIGHT);
        if flushed
            && room
            && let Some((seq, bytes)) = frame
        {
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
