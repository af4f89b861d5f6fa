//! Accepting connections under a per-listener limit (`--max-connections`) and closing them
//! lingering, for the HTTP and gRPC listeners alike.

use std::future::Future as _;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The next connection, once one of `slots` is free (the connection keeps it until dropped). An
/// accept error (out of file descriptors and the like) is logged and retried after a short back-off
/// instead of spinning. None when `slots` was closed.
pub async fn accept(listener: &TcpListener, slots: &Arc<Semaphore>, what: &str) -> Option<Conn> {
    let permit = slots.clone().acquire_owned().await.ok()?;
    loop {
        match listener.accept().await {
            Ok((stream, _)) => {
                let _ = stream.set_nodelay(true);
                return Some(Conn {
                    stream,
                    _permit: permit,
                    linger: None,
                });
            }
            Err(e) => {
                tracing::warn!(error = %e, "accepting a {what} connection failed");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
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
pub struct Conn {
    stream: TcpStream,
    _permit: OwnedSemaphorePermit,
    /// Set once the write half is shut: when the lingering ends, and the bytes read while lingering.
    linger: Option<(Pin<Box<tokio::time::Sleep>>, usize)>,
}

impl Conn {
    pub fn stream(&self) -> &TcpStream {
        &self.stream
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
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
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// A connection as the listeners accept it, and its client.
    async fn pair() -> (Conn, TcpStream) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let client = TcpStream::connect(listener.local_addr().unwrap())
            .await
            .unwrap();
        let slots = Arc::new(Semaphore::new(1));
        let conn = accept(&listener, &slots, "test").await.unwrap();
        (conn, client)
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
