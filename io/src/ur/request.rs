//! One Modbus request to the controller, bounded in time, with its failure typed: the bridge's
//! link and `plyfollow ur check` both go through here, so a timeout, a transport error, a
//! Modbus exception and a short answer read the same in both.

use std::net::SocketAddr;
use std::time::Duration;

use thiserror::Error;
use tokio_modbus::client::{Context, Reader, Writer};

/// Why a request (or the connection it needs) failed.
#[derive(Debug, Error)]
pub enum RequestFailure {
    /// No answer in time.
    #[error("no answer within {0:?}")]
    TimedOut(Duration),
    /// The transport or the protocol failed.
    #[error(transparent)]
    Modbus(#[from] tokio_modbus::Error),
    /// The controller answered with a Modbus exception.
    #[error("exception {0:?}")]
    Exception(tokio_modbus::ExceptionCode),
    /// Fewer (or more) registers than asked for.
    #[error("{found} registers answered, {asked} asked")]
    Length {
        /// Registers answered.
        found: usize,
        /// Registers asked for.
        asked: u16,
    },
    /// The address could not be resolved or connected to.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// There is no connection to send it on.
    #[error("not connected")]
    NotConnected,
    /// The answer does not fit the request (the answer, formatted): a bug in whatever carries
    /// the bridge's requests.
    #[error("an answer that does not fit the request: {0}")]
    Mismatch(String),
}

/// A failed request: which one, and why.
#[derive(Debug, Error)]
#[error("{what}")]
pub struct RequestError {
    /// Which request, e.g. `reading 400–405`.
    pub what: String,
    /// Why.
    #[source]
    pub cause: RequestFailure,
}

impl RequestError {
    /// `what` failed because of `cause`.
    pub fn new(what: impl Into<String>, cause: impl Into<RequestFailure>) -> RequestError {
        RequestError {
            what: what.into(),
            cause: cause.into(),
        }
    }
}

/// A read in words, as its failures name it: `reading 400–405`.
pub fn reading(first: u16, count: u16) -> String {
    format!("reading {first}–{}", first.saturating_add(count.saturating_sub(1)))
}

/// Reads `count` holding registers from `first` (function 3), within `timeout`.
pub async fn read(ctx: &mut Context, first: u16, count: u16, timeout: Duration) -> Result<Vec<u16>, RequestError> {
    let what = reading(first, count);
    let words = answer(
        tokio::time::timeout(timeout, ctx.read_holding_registers(first, count)).await,
        timeout,
    )
    .map_err(|c| RequestError::new(what.clone(), c))?;
    if words.len() != usize::from(count) {
        return Err(RequestError::new(
            what,
            RequestFailure::Length {
                found: words.len(),
                asked: count,
            },
        ));
    }
    Ok(words)
}

/// Writes `words` from `first` in one request (function 16), within `timeout`.
pub async fn write(ctx: &mut Context, first: u16, words: &[u16], timeout: Duration) -> Result<(), RequestError> {
    let what = format!("writing {first}–{}", first + words.len() as u16 - 1);
    answer(
        tokio::time::timeout(timeout, ctx.write_multiple_registers(first, words)).await,
        timeout,
    )
    .map_err(|c| RequestError::new(what, c))
}

/// Resolves `address` and connects to it, each step within `timeout`. The socket sends each
/// request at once (`TCP_NODELAY`): a request is one small segment, and Nagle's algorithm
/// would hold it back while an earlier segment waits for its (delayed) acknowledgement.
pub async fn connect(address: &str, timeout: Duration) -> Result<(SocketAddr, Context), RequestError> {
    let resolving = |c: RequestFailure| RequestError::new(format!("resolving {address}"), c);
    let addr = tokio::time::timeout(timeout, tokio::net::lookup_host(address))
        .await
        .map_err(|_| resolving(RequestFailure::TimedOut(timeout)))?
        .map_err(|e| resolving(e.into()))?
        .next()
        .ok_or_else(|| resolving(std::io::Error::other("no address").into()))?;
    let connecting = |c: RequestFailure| RequestError::new(format!("connecting to {addr}"), c);
    let stream = tokio::time::timeout(timeout, tokio::net::TcpStream::connect(addr))
        .await
        .map_err(|_| connecting(RequestFailure::TimedOut(timeout)))?
        .map_err(|e| connecting(e.into()))?;
    stream.set_nodelay(true).map_err(|e| connecting(e.into()))?;
    Ok((addr, tokio_modbus::client::tcp::attach(stream)))
}

/// One failure type out of a request's timeout, transport and exception layers.
fn answer<T>(r: Result<tokio_modbus::Result<T>, tokio::time::error::Elapsed>, timeout: Duration) -> Result<T, RequestFailure> {
    match r {
        Err(_) => Err(RequestFailure::TimedOut(timeout)),
        Ok(Err(e)) => Err(e.into()),
        Ok(Ok(Err(code))) => Err(RequestFailure::Exception(code)),
        Ok(Ok(Ok(v))) => Ok(v),
    }
}
