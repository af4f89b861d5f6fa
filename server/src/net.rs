//! Accepting connections under a per-listener limit (`--max-connections`), holding each to a
//! deadline until it is useful, and closing them lingering, for the HTTP and gRPC listeners alike.
//!
//! A connection is useful while it has a request in progress (from its headers to the end of its
//! answer). Until then it has a deadline, whatever its protocol (HTTP/1.1 or HTTP/2): its first
//! bytes within `--handshake-timeout-s`, its first request's headers within `--header-timeout-s`, and
//! after its last answer, its next request within `--idle-timeout-s`. A connection past its deadline
//! is closed (its reads fail), which frees its place among `--max-connections`; keep-alive pings that
//! an idle HTTP/2 client answers do not count as a request.

use std::future::Future as _;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use std::time::{Duration, Instant};

use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::gauge::Gauge;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::metrics::Metrics;

/// What a listener's connections are held to until they are useful (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Deadlines {
    /// The first bytes (an HTTP/1.1 request line or the HTTP/2 preface) must arrive within this.
    pub first_bytes: Duration,
    /// The first request's headers must arrive within this of the connection's start.
    pub first_request: Duration,
    /// A connection without a request in progress is closed this long after its last answer.
    pub idle: Duration,
}

/// Why a connection was closed before it was useful (the `reason` label of
/// `bi3d_connection_timeouts_total`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Expiry {
    /// Nothing arrived within `--handshake-timeout-s`.
    Handshake,
    /// No request's headers arrived within `--header-timeout-s`.
    Header,
    /// No new request within `--idle-timeout-s` of the last answer.
    Idle,
}

impl Expiry {
    pub fn as_str(self) -> &'static str {
        match self {
            Expiry::Handshake => "handshake",
            Expiry::Header => "header",
            Expiry::Idle => "idle",
        }
    }

    fn flag(self) -> &'static str {
        match self {
            Expiry::Handshake => "--handshake-timeout-s",
            Expiry::Header => "--header-timeout-s",
            Expiry::Idle => "--idle-timeout-s",
        }
    }
}

/// One listener: its `--max-connections` places, the deadlines its connections are held to, and
/// its connection metrics.
#[derive(Clone)]
pub struct Listener {
    slots: Arc<Semaphore>,
    deadlines: Deadlines,
    open: Gauge,
    expired: [Counter; 3],
    what: &'static str,
}

impl Listener {
    /// `what`: the listener's name in logs and in the `listener` label ("http", "grpc").
    pub fn new(
        what: &'static str,
        max_connections: usize,
        deadlines: Deadlines,
        metrics: &Metrics,
    ) -> Listener {
        let (open, expired) = metrics.connections(what);
        Listener {
            slots: Arc::new(Semaphore::new(max_connections)),
            deadlines,
            open,
            expired,
            what,
        }
    }

    /// The next connection, once one of the places is free (the connection keeps it until dropped).
    /// An accept error (out of file descriptors and the like) is logged and retried after a short
    /// back-off instead of spinning. None when the places were closed.
    pub async fn accept(&self, listener: &TcpListener) -> Option<Conn> {
        let permit = self.slots.clone().acquire_owned().await.ok()?;
        loop {
            match listener.accept().await {
                Ok((stream, _)) => {
                    let _ = stream.set_nodelay(true);
                    self.open.inc();
                    return Some(Conn {
                        stream,
                        _place: Place {
                            _permit: permit,
                            open: self.open.clone(),
                        },
                        linger: None,
                        watch: Watch {
                            deadlines: self.deadlines,
                            requests: Requests::default(),
                            accepted: Instant::now(),
                            spoke: false,
                            timer: Box::pin(tokio::time::sleep(self.deadlines.first_bytes)),
                            expired: None,
                            counters: self.expired.clone(),
                        },
                        first: ([0; 3], 0),
                        wrote_for: 0,
                        write_waits: false,
                        ended: None,
                    });
                }
                Err(e) => {
                    let what = self.what;
                    tracing::warn!(error = %e, "accepting a {what} connection failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }
    }
}

/// A connection's place among `--max-connections`, and its count in the open-connections gauge.
struct Place {
    _permit: OwnedSemaphorePermit,
    open: Gauge,
}

impl Drop for Place {
    fn drop(&mut self) {
        self.open.dec();
    }
}

/// The requests a connection has in progress, shared by the connection and the service that runs
/// them (each holds a [`InProgress`] from its headers to the end of its answer).
#[derive(Clone, Default)]
pub struct Requests(Arc<RequestsState>);

#[derive(Default)]
struct RequestsState {
    open: AtomicUsize,
    /// Whether any request has started on the connection.
    started: AtomicBool,
    /// How many requests have started (which one a write belongs to, see [`Conn`]).
    begun: AtomicU64,
    /// Whether the latest request may be sent an interim (1xx) answer: an HTTP/1.1 request.
    interim: AtomicBool,
    /// When the last request ended (None before the first).
    idle_since: Mutex<Option<Instant>>,
    /// The connection's reader, woken when its last request ends so it sets its idle deadline.
    reader: Mutex<Option<Waker>>,
}

impl Requests {
    /// A request has started (its headers arrived); it is in progress until the guard is dropped.
    pub fn begin(&self) -> InProgress {
        self.begin_version(http::Version::HTTP_2)
    }

    /// [`Requests::begin`] for a request of this HTTP version (an HTTP/1.1 one may be sent an
    /// interim answer, see [`Conn`]).
    pub fn begin_version(&self, version: http::Version) -> InProgress {
        self.0
            .interim
            .store(version == http::Version::HTTP_11, Ordering::Release);
        self.0.begun.fetch_add(1, Ordering::AcqRel);
        self.0.open.fetch_add(1, Ordering::AcqRel);
        self.0.started.store(true, Ordering::Release);
        InProgress(self.0.clone())
    }

    fn in_progress(&self) -> bool {
        self.0.open.load(Ordering::Acquire) > 0
    }

    fn register(&self, waker: &Waker) {
        let mut r = self.0.reader.lock().unwrap_or_else(|p| p.into_inner());
        match r.as_ref() {
            Some(w) if w.will_wake(waker) => {}
            _ => *r = Some(waker.clone()),
        }
    }
}

/// One request in progress on a connection (see [`Requests::begin`]).
pub struct InProgress(Arc<RequestsState>);

impl Drop for InProgress {
    fn drop(&mut self) {
        if self.0.open.fetch_sub(1, Ordering::AcqRel) == 1 {
            *self.0.idle_since.lock().unwrap_or_else(|p| p.into_inner()) = Some(Instant::now());
        }
        let reader = self
            .0
            .reader
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take();
        if let Some(w) = reader {
            w.wake();
        }
    }
}

/// What the gRPC server's requests learn of their connection (tonic puts it in each request's
/// extensions): the peer, and the connection's requests in progress, for [`Track`].
#[derive(Clone)]
pub struct ConnInfo {
    pub remote: Option<std::net::SocketAddr>,
    pub requests: Requests,
}

/// A gRPC service whose requests are marked in progress on their connection ([`Requests::begin`])
/// from the call to the end of the answer's body, through the [`ConnInfo`] tonic puts in each
/// request's extensions.
#[derive(Clone)]
pub struct Track<S> {
    inner: S,
}

impl<S> Track<S> {
    /// A layer that tracks each request through the [`ConnInfo`] of its extensions.
    pub fn layer() -> tower::layer::LayerFn<fn(S) -> Track<S>> {
        tower::layer::layer_fn(|inner| Track { inner })
    }
}

impl<S, B, RB> tower::Service<http::Request<B>> for Track<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
{
    type Response = http::Response<Tracked<RB>>;
    type Error = S::Error;
    type Future = TrackedAnswer<RB, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let request = req
            .extensions()
            .get::<ConnInfo>()
            .map(|c| c.requests.begin_version(req.version()));
        tracked(self.inner.call(req), request)
    }
}

/// A connection's HTTP service (hyper's), whose requests are marked in progress on the connection
/// ([`Requests::begin`]) the moment hyper hands them over, to the end of the answer's body.
///
/// That moment matters for [`Conn`]'s hold-back of an HTTP/1.1 client's end of input: hyper reads
/// on after a request's body (to notice a client that goes), and a tower service adapted to hyper
/// is only called when its answer is first polled, after that read. A client that sent its whole
/// request and half-closed at once would have its end of input seen outside any request, and its
/// connection closed unanswered.
pub struct Begin<S> {
    inner: S,
    requests: Requests,
}

impl<S> Begin<S> {
    pub fn new(inner: S, requests: Requests) -> Begin<S> {
        Begin { inner, requests }
    }
}

impl<S, B, RB> hyper::service::Service<http::Request<B>> for Begin<S>
where
    S: hyper::service::Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
{
    type Response = http::Response<Tracked<RB>>;
    type Error = S::Error;
    type Future = TrackedAnswer<RB, S::Error>;

    fn call(&self, req: http::Request<B>) -> Self::Future {
        let request = self.requests.begin_version(req.version());
        tracked(self.inner.call(req), Some(request))
    }
}

/// An answer to come, its body [`Tracked`].
type TrackedAnswer<RB, E> =
    Pin<Box<dyn std::future::Future<Output = Result<http::Response<Tracked<RB>>, E>> + Send>>;

/// An answer whose body keeps `request` in progress until it is done with.
fn tracked<F, RB, E>(answer: F, request: Option<InProgress>) -> TrackedAnswer<RB, E>
where
    F: std::future::Future<Output = Result<http::Response<RB>, E>> + Send + 'static,
{
    Box::pin(async move {
        let response = answer.await?;
        Ok(response.map(|body| Tracked {
            body,
            _request: request,
        }))
    })
}

/// An answer's body, its request in progress until the body is done with.
pub struct Tracked<B> {
    body: B,
    _request: Option<InProgress>,
}

impl<B: http_body::Body + Unpin> http_body::Body for Tracked<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<B::Data>, B::Error>>> {
        Pin::new(&mut self.body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

/// A connection's deadline until it is useful (see the module doc), checked whenever its reader
/// waits for bytes.
struct Watch {
    deadlines: Deadlines,
    requests: Requests,
    accepted: Instant,
    /// Whether any byte has arrived.
    spoke: bool,
    timer: Pin<Box<tokio::time::Sleep>>,
    expired: Option<Expiry>,
    counters: [Counter; 3],
}

impl Watch {
    /// The deadline now, and what it is for; None while a request is in progress.
    fn deadline(&self) -> Option<(Instant, Expiry)> {
        let s = &self.requests.0;
        if s.open.load(Ordering::Acquire) > 0 {
            return None;
        }
        let d = &self.deadlines;
        if !self.spoke {
            return Some((self.accepted + d.first_bytes, Expiry::Handshake));
        }
        if !s.started.load(Ordering::Acquire) {
            return Some((self.accepted + d.first_request, Expiry::Header));
        }
        let since = s.idle_since.lock().unwrap_or_else(|p| p.into_inner());
        Some((since.unwrap_or(self.accepted) + d.idle, Expiry::Idle))
    }

    /// Ready with the expiry once the connection's deadline has passed; registers for the wake-ups
    /// that move the deadline (a request ending, the timer).
    fn poll_expired(&mut self, cx: &mut Context<'_>) -> Poll<Expiry> {
        if let Some(e) = self.expired {
            return Poll::Ready(e);
        }
        // registered before the deadline is read, so a request that ends in between wakes us
        self.requests.register(cx.waker());
        let Some((at, why)) = self.deadline() else {
            return Poll::Pending;
        };
        let at = tokio::time::Instant::from_std(at);
        if self.timer.deadline() != at {
            self.timer.as_mut().reset(at);
        }
        std::task::ready!(self.timer.as_mut().poll(cx));
        self.expired = Some(why);
        self.counters[why as usize].inc();
        tracing::debug!(
            reason = why.as_str(),
            "closing a connection that was not used in time"
        );
        Poll::Ready(why)
    }
}

/// How long a closing connection keeps reading what the client still sends (see [`Conn`]).
const LINGER: Duration = Duration::from_secs(2);
/// The most a closing connection reads from a client that keeps sending before it gives up: as much
/// as the default `--max-body-bytes`, so the rest of an upload refused at its limit is read and its
/// 413 reaches the client (the read loop yields to other tasks through tokio's cooperative budget).
const LINGER_MAX_BYTES: usize = 64 << 20;

/// An accepted connection, holding its place among `--max-connections` until it is dropped.
///
/// Its shutdown is a lingering close: after the server's last bytes it sends FIN, then reads and
/// discards what the client still sends (window updates, ping acks, the rest of a stream's frames)
/// until the client closes too, for at most [`LINGER`]. Closing a socket with unread bytes makes the
/// kernel answer with a reset, and a reset can destroy the replies the client has not read yet: a
/// stream's final status on shutdown would reach the client as "connection reset".
///
/// An HTTP/1.1 client's end of input while its request is in progress is held back from the server
/// until the request ends: a client that half-closes after its request reads its answer, and one
/// that closed altogether has its request cancelled. TCP does not tell the two apart until the
/// server writes: a closed socket answers bytes with a reset, a half-closed one takes them. So if
/// nothing of the answer has been written yet, the connection writes an interim `100 Continue`
/// (which HTTP/1.1 clients must accept before any answer, and skip), and watches for the reset; a
/// reset ends the connection, and with it the request.
pub struct Conn {
    stream: TcpStream,
    _place: Place,
    /// Set once the write half is shut: when the lingering ends, and the bytes read while lingering.
    linger: Option<(Pin<Box<tokio::time::Sleep>>, usize)>,
    watch: Watch,
    /// The connection's first bytes (up to three), which tell HTTP/2 (`PRI`) from HTTP/1.1.
    first: ([u8; 3], usize),
    /// Which request (its number among those begun) the last bytes written belong to.
    wrote_for: u64,
    /// Whether the last write had to wait for room (part of an answer is still to go).
    write_waits: bool,
    /// Set at an HTTP/1.1 client's end of input during a request: when to look for a reset next,
    /// and how many looks so far.
    ended: Option<(Pin<Box<tokio::time::Sleep>>, usize)>,
}

/// The interim answer that tells a half-closed client from a closed one (see [`Conn`]).
const PROBE: &[u8] = b"HTTP/1.1 100 Continue\r\n\r\n";
/// When to look for the client's reset after its end of input: soon (a reset takes a round trip),
/// then every second until the request ends.
const LOOKS: [Duration; 5] = [
    Duration::from_millis(2),
    Duration::from_millis(10),
    Duration::from_millis(50),
    Duration::from_millis(250),
    Duration::from_secs(1),
];

impl Conn {
    pub fn stream(&self) -> &TcpStream {
        &self.stream
    }

    /// The connection's requests in progress: the service that runs them marks each
    /// ([`Requests::begin`]), and the connection has no deadline while one is.
    pub fn requests(&self) -> Requests {
        self.watch.requests.clone()
    }
}

impl AsyncRead for Conn {
    /// The client's bytes; once the connection is past its deadline (and only while it waits for
    /// bytes), an error that ends it.
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        if let Some(why) = this.watch.expired {
            return Poll::Ready(Err(expired(why)));
        }
        if this.ended.is_some() {
            return this.poll_ended(cx);
        }
        let before = buf.filled().len();
        let room = buf.remaining() > 0;
        if let Poll::Ready(r) = Pin::new(&mut this.stream).poll_read(cx, buf) {
            let got = &buf.filled()[before..];
            let (first, seen) = &mut this.first;
            for &b in got.iter().take(3 - *seen) {
                first[*seen] = b;
                *seen += 1;
            }
            this.watch.spoke |= !got.is_empty();
            if r.is_ok() && got.is_empty() && room && this.holds_end_back() {
                this.end_during_request()?;
                return this.poll_ended(cx);
            }
            return Poll::Ready(r);
        }
        this.watch.poll_expired(cx).map(|why| Err(expired(why)))
    }
}

impl Conn {
    /// Whether an end of input now is an HTTP/1.1 client's during its request (see [`Conn`]).
    fn holds_end_back(&self) -> bool {
        let (first, seen) = &self.first;
        *seen == 3 && first != b"PRI" && self.watch.requests.in_progress()
    }

    /// The client's end of input has come during its request: if nothing of the answer has gone
    /// yet, the interim answer that a closed socket resets.
    fn end_during_request(&mut self) -> std::io::Result<()> {
        let s = &self.watch.requests.0;
        let answering = self.wrote_for == s.begun.load(Ordering::Acquire);
        if !answering && s.interim.load(Ordering::Acquire) {
            // nothing waits to be written, so there is room for it; were there none, the answer's
            // own bytes would draw the reset
            match self.stream.try_write(PROBE) {
                Ok(_) => self.wrote_for = s.begun.load(Ordering::Acquire),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) => return Err(e),
            }
        }
        self.ended = Some((Box::pin(tokio::time::sleep(LOOKS[0])), 0));
        Ok(())
    }

    /// After an HTTP/1.1 client's end of input during its request: an error once the client is seen
    /// to have reset the connection, the end of input once the request has ended (and its answer
    /// is written), else waiting.
    fn poll_ended(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        loop {
            if let Some(e) = self.stream.take_error()? {
                return Poll::Ready(Err(e));
            }
            self.watch.requests.register(cx.waker());
            if !self.watch.requests.in_progress() && !self.write_waits {
                return Poll::Ready(Ok(()));
            }
            let (timer, looks) = self.ended.as_mut().expect("set at the end of input");
            std::task::ready!(timer.as_mut().poll(cx));
            *looks += 1;
            let next = LOOKS[(*looks).min(LOOKS.len() - 1)];
            timer.as_mut().reset(tokio::time::Instant::now() + next);
        }
    }

    /// Notes a write's outcome: which request the bytes belong to, and whether it had to wait.
    fn wrote<T>(&mut self, r: Poll<std::io::Result<T>>) -> Poll<std::io::Result<T>> {
        match &r {
            Poll::Ready(Ok(_)) => {
                self.write_waits = false;
                self.wrote_for = self.watch.requests.0.begun.load(Ordering::Acquire);
            }
            Poll::Pending => self.write_waits = true,
            Poll::Ready(Err(_)) => {}
        }
        r
    }
}

fn expired(why: Expiry) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::TimedOut,
        format!("the connection was not used within {}", why.flag()),
    )
}

impl AsyncWrite for Conn {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let r = Pin::new(&mut self.stream).poll_write(cx, buf);
        self.wrote(r)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }
    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        if this.linger.is_none() {
            std::task::ready!(Pin::new(&mut this.stream).poll_shutdown(cx))?;
            this.linger = Some((Box::pin(tokio::time::sleep(LINGER)), 0));
        }
        let (until, read) = this.linger.as_mut().expect("set above");
        let mut scratch = [0u8; 8192];
        loop {
            let mut buf = ReadBuf::new(&mut scratch);
            match Pin::new(&mut this.stream).poll_read(cx, &mut buf) {
                // the client closed: nothing is left unread
                Poll::Ready(Ok(())) if buf.filled().is_empty() => return Poll::Ready(Ok(())),
                Poll::Ready(Ok(())) => {
                    *read += buf.filled().len();
                    if *read > LINGER_MAX_BYTES {
                        return Poll::Ready(Ok(()));
                    }
                }
                // a client that reset the connection has nothing more to read
                Poll::Ready(Err(_)) => return Poll::Ready(Ok(())),
                Poll::Pending => break,
            }
        }
        // a client that neither sends nor closes is closed on when the lingering ends
        until.as_mut().poll(cx).map(Ok)
    }
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        let r = Pin::new(&mut self.stream).poll_write_vectored(cx, bufs);
        self.wrote(r)
    }
    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    const PATIENT: Deadlines = Deadlines {
        first_bytes: Duration::from_secs(60),
        first_request: Duration::from_secs(60),
        idle: Duration::from_secs(60),
    };

    /// A connection as the listeners accept it (held to `deadlines`), and its client.
    async fn pair_with(deadlines: Deadlines) -> (Conn, TcpStream) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let client = TcpStream::connect(listener.local_addr().unwrap())
            .await
            .unwrap();
        let l = Listener::new("test", 1, deadlines, &Metrics::new());
        let conn = l.accept(&listener).await.unwrap();
        (conn, client)
    }

    async fn pair() -> (Conn, TcpStream) {
        pair_with(PATIENT).await
    }

    /// Reads until the connection fails or the client closes; how long it took and whether it
    /// failed with the expiry.
    async fn read_until_closed(conn: &mut Conn) -> (Duration, bool) {
        let t = Instant::now();
        let mut buf = [0u8; 64];
        loop {
            match conn.read(&mut buf).await {
                Ok(0) => return (t.elapsed(), false),
                Ok(_) => {}
                Err(e) => return (t.elapsed(), e.kind() == std::io::ErrorKind::TimedOut),
            }
        }
    }

    #[tokio::test]
    async fn a_silent_connection_is_closed_at_its_handshake_deadline() {
        let (mut conn, _client) = pair_with(Deadlines {
            first_bytes: Duration::from_millis(200),
            ..PATIENT
        })
        .await;
        let (took, expired) = read_until_closed(&mut conn).await;
        assert!(expired && took < Duration::from_secs(2), "{took:?}");
    }

    #[tokio::test]
    async fn a_connection_without_a_request_is_closed_at_its_header_deadline() {
        let (mut conn, mut client) = pair_with(Deadlines {
            first_bytes: Duration::from_millis(100),
            first_request: Duration::from_millis(400),
            ..PATIENT
        })
        .await;
        // it speaks in time (an HTTP/2 preface, say) but never starts a request
        client.write_all(b"PRI * HTTP/2.0").await.unwrap();
        let (took, expired) = read_until_closed(&mut conn).await;
        assert!(expired, "{took:?}");
        assert!(took >= Duration::from_millis(300), "{took:?}");
    }

    #[tokio::test]
    async fn a_request_in_progress_holds_off_the_deadline_and_its_end_starts_the_idle_one() {
        let idle = Duration::from_millis(300);
        let (mut conn, mut client) = pair_with(Deadlines {
            first_bytes: Duration::from_millis(100),
            first_request: Duration::from_millis(100),
            idle,
        })
        .await;
        client.write_all(b"x").await.unwrap();
        let requests = conn.requests();
        let request = requests.begin();
        let mut buf = [0u8; 1];
        assert_eq!(conn.read(&mut buf).await.unwrap(), 1);
        // far past every deadline, the request still holds the connection open
        assert!(
            tokio::time::timeout(Duration::from_millis(600), conn.read(&mut buf))
                .await
                .is_err(),
            "a connection with a request in progress was closed"
        );
        let ended = Instant::now();
        drop(request);
        let (_, expired) = read_until_closed(&mut conn).await;
        let took = ended.elapsed();
        assert!(expired && took >= idle && took < idle * 4, "{took:?}");
    }

    #[tokio::test]
    async fn a_half_closed_client_keeps_its_request_and_a_closed_one_ends_it() {
        for closes in [false, true] {
            let (mut conn, mut client) = pair().await;
            client.write_all(b"GET / HTTP/1.1\r\n\r\n").await.unwrap();
            let request = conn.requests().begin_version(http::Version::HTTP_11);
            let mut buf = [0u8; 64];
            assert_eq!(conn.read(&mut buf).await.unwrap(), 18);
            if !closes {
                client.shutdown().await.unwrap();
                // its end of input waits while the request is in progress
                assert!(
                    tokio::time::timeout(Duration::from_millis(500), conn.read(&mut buf))
                        .await
                        .is_err(),
                    "a half-closed client's end of input ended its request"
                );
                // it got the interim answer, and the answer after it
                let mut interim = [0u8; PROBE.len()];
                client.read_exact(&mut interim).await.unwrap();
                assert_eq!(&interim[..], PROBE);
                conn.write_all(b"HTTP/1.1 204 No Content\r\n\r\n")
                    .await
                    .unwrap();
                drop(request);
                let n = tokio::time::timeout(Duration::from_secs(2), conn.read(&mut buf))
                    .await
                    .expect("the end of input once the request ended")
                    .unwrap();
                assert_eq!(n, 0);
                drop(conn);
                let mut rest = Vec::new();
                client.read_to_end(&mut rest).await.unwrap_or_default();
                assert!(rest.starts_with(b"HTTP/1.1 204"), "{rest:?}");
            } else {
                drop(client);
                let t = Instant::now();
                let r = tokio::time::timeout(Duration::from_secs(2), conn.read(&mut buf))
                    .await
                    .expect("a closed client is noticed during its request");
                assert!(r.is_err(), "{r:?}");
                assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
                drop(request);
            }
        }
    }

    /// A client that sends its whole request and half-closes at once, before the server reads a
    /// byte, is answered: the request is in progress from the moment hyper has its head, before
    /// hyper reads on past the body and finds the end of input.
    #[tokio::test]
    async fn a_request_sent_whole_with_the_end_of_input_is_answered() {
        use hyper_util::service::TowerToHyperService;
        let router = axum::Router::new().route(
            "/echo",
            axum::routing::post(|body: String| async move {
                tokio::time::sleep(Duration::from_millis(100)).await;
                body
            }),
        );
        for _ in 0..5 {
            let (conn, mut client) = pair().await;
            client
                .write_all(b"POST /echo HTTP/1.1\r\nhost: x\r\ncontent-length: 5\r\n\r\nhello")
                .await
                .unwrap();
            client.shutdown().await.unwrap();
            // everything, the end of input too, is waiting before the server's first read
            tokio::time::sleep(Duration::from_millis(50)).await;
            let service = Begin::new(TowerToHyperService::new(router.clone()), conn.requests());
            let serving = tokio::spawn(
                hyper_util::server::conn::auto::Builder::new(hyper_util::rt::TokioExecutor::new())
                    .serve_connection(hyper_util::rt::TokioIo::new(conn), service)
                    .into_owned(),
            );
            let mut answer = Vec::new();
            tokio::time::timeout(Duration::from_secs(5), client.read_to_end(&mut answer))
                .await
                .expect("the answer, then the server's close")
                .unwrap_or_default();
            let answer = String::from_utf8_lossy(&answer);
            let answer = answer
                .strip_prefix("HTTP/1.1 100 Continue\r\n\r\n")
                .unwrap_or_else(|| panic!("no interim answer first: {answer:?}"));
            assert!(answer.starts_with("HTTP/1.1 200"), "{answer:?}");
            assert!(answer.ends_with("hello"), "{answer:?}");
            let _ = serving.await;
        }
    }

    #[tokio::test]
    async fn an_http2_client_s_end_of_input_is_not_held_back() {
        let (mut conn, mut client) = pair().await;
        client.write_all(b"PRI * HTTP/2.0\r\n").await.unwrap();
        let _request = conn.requests().begin();
        let mut buf = [0u8; 64];
        assert_eq!(conn.read(&mut buf).await.unwrap(), 16);
        client.shutdown().await.unwrap();
        let n = tokio::time::timeout(Duration::from_secs(2), conn.read(&mut buf))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(n, 0);
    }

    #[tokio::test]
    async fn a_reply_survives_closing_on_a_client_that_is_still_sending() {
        let (mut conn, mut client) = pair().await;
        // bytes the server never reads, as a client's window updates after the last reply
        client.write_all(&[7u8; 1000]).await.unwrap();
        let reply: Vec<u8> = (0..200_000u32).map(|i| (i % 251) as u8).collect();
        let sent = reply.clone();
        let server = tokio::spawn(async move {
            // let the client's bytes arrive before the close
            tokio::time::sleep(Duration::from_millis(50)).await;
            conn.write_all(&sent).await.unwrap();
            conn.shutdown().await.unwrap();
        });
        // the client reads only after the server would have closed (and, unlingered, reset)
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut got = Vec::new();
        client
            .read_to_end(&mut got)
            .await
            .expect("the reply and then end-of-stream, not a reset");
        assert!(
            got == reply,
            "{} of {} bytes, or altered",
            got.len(),
            reply.len()
        );
        drop(client);
        tokio::time::timeout(Duration::from_secs(10), server)
            .await
            .expect("the close ends once the client has closed")
            .unwrap();
    }

    #[tokio::test]
    async fn closing_on_a_silent_client_ends_after_the_linger() {
        let (mut conn, _client) = pair().await;
        let started = std::time::Instant::now();
        tokio::time::timeout(LINGER * 5, conn.shutdown())
            .await
            .expect("the close does not wait for a client that never closes")
            .unwrap();
        assert!(started.elapsed() >= LINGER, "{:?}", started.elapsed());
    }

    #[tokio::test]
    async fn closing_on_a_client_that_never_stops_sending_ends() {
        let (mut conn, mut client) = pair().await;
        let flood = tokio::spawn(async move {
            let chunk = [0u8; 65536];
            while client.write_all(&chunk).await.is_ok() {}
        });
        tokio::time::timeout(LINGER * 5, conn.shutdown())
            .await
            .expect("the close gives up on a client that keeps sending")
            .unwrap();
        drop(conn);
        tokio::time::timeout(Duration::from_secs(10), flood)
            .await
            .expect("the client's writes fail once the server has closed")
            .unwrap();
    }
}
