//! `micelle serve`: a simulation live in a browser. A local HTTP server on
//! 127.0.0.1 serves one page (three.js, built into the binary) and streams the
//! frames of a [`micelle_sim::interactive::Live`] simulation over a WebSocket at
//! `/ws`, while the page sends the user's commands back (docs/serve.md).
//!
//! - [`server`]: the acceptor, the viewers' threads, the simulation thread.
//! - [`http`]: the page and its assets, the way to the WebSocket.
//! - [`frame`]: the binary frame message.

#![warn(missing_docs)]

pub mod frame;
pub mod http;
pub mod server;

pub use server::{Access, Limits, ServeConfig, ServeSummary, Server};

use std::net::SocketAddr;

/// What can go wrong while serving.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServeError {
    /// The port could not be bound.
    #[error("cannot listen on {addr}: {error}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The system's error.
        error: std::io::Error,
    },
    /// A socket failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// The WebSocket protocol failed.
    #[error("websocket: {0}")]
    WebSocket(String),
    /// The simulation could not start or stopped.
    #[error(transparent)]
    Sim(#[from] micelle_sim::SimError),
    /// A frame message that does not decode.
    #[error("bad frame message: {0}")]
    Frame(String),
    /// The viewer closed its page (not an error to report).
    #[error("the viewer left")]
    Left,
    /// A thread of the server ended early.
    #[error("{0}")]
    Stopped(String),
}
