//! The socket under each connection: it tells the accept loop ([`super::conn`]) when the peer stops
//! taking our writes, and it gives hyper's own bodiless error answers the daemon's JSON envelope.

use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;

use tokio::io::{AsyncRead, AsyncWrite};

use crate::metrics::Metrics;

/// The connection's socket, watched for writes the peer does not take. hyper hands a body's bytes
/// to its write buffer and drops the body before they reach the socket, so only the socket can
/// tell that an HTTP/1 reader stopped reading.
///
/// It also gives hyper's own answers to requests it cannot parse (400, 414, 431, written with an
/// empty body just before hyper closes the connection) the daemon's JSON envelope: every response
/// of the daemon itself has a body, so an HTTP/1 4xx head with `content-length: 0` is hyper's.
pub(super) struct Watched<I> {
    pub(super) inner: I,
    pub(super) opened: Instant,
    pub(super) blocked: Arc<AtomicU64>,
    /// Our replacement for hyper's empty answer, and how much of it is written.
    pub(super) replacement: Option<(Vec<u8>, usize)>,
    pub(super) metrics: Arc<Metrics>,
}

/// hyper's automatic answers to unparseable requests: (status line, code, reason).
const HYPER_ANSWERS: [(&[u8], &str, &str); 3] = [
    (
        b"HTTP/1.1 400 ",
        "malformed",
        "the request could not be parsed as HTTP/1.1",
    ),
    (b"HTTP/1.1 414 ", "uri_too_long", "request target too long"),
    (
        b"HTTP/1.1 431 ",
        "headers_too_large",
        "request head over 64 kB or over 100 header fields",
    ),
];

/// The JSON answer standing in for hyper's empty one in `head`, if it is one.
///
/// Every write of every connection passes here (WebSocket frames too, after an upgrade), so the
/// status line is checked first and only a head's first kilobyte is searched: scanning each whole
/// buffer cost two cores for seconds when 300 readers that never read had 1.9 MB each pending.
pub(super) fn json_answer(buf: &[u8], metrics: &Metrics) -> Option<Vec<u8>> {
    let (line, code, reason) = HYPER_ANSWERS.iter().find(|(l, _, _)| buf.starts_with(l))?;
    let empty = buf[..buf.len().min(1024)]
        .windows(19)
        .any(|w| w.eq_ignore_ascii_case(b"content-length: 0\r\n"));
    if !empty {
        return None;
    }
    metrics.http_refusals.with_label_values(&[*code]).inc();
    let body = crate::api::Refusal {
        code: code.to_string(),
        reason: reason.to_string(),
    };
    let body = serde_json::to_string(&body).ok()?;
    let status = String::from_utf8_lossy(&line[9..12]).to_string();
    let status = axum::http::StatusCode::from_bytes(status.as_bytes()).ok()?;
    Some(
        format!(
            "HTTP/1.1 {} {}\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
            status.as_u16(),
            status.canonical_reason().unwrap_or(""),
            body.len()
        )
        .into_bytes(),
    )
}

impl<I: AsyncWrite + Unpin> Watched<I> {
    fn note<T>(&self, r: &Poll<T>) {
        match r {
            Poll::Pending => {
                let now = self.opened.elapsed().as_millis() as u64 + 1;
                let _ = self
                    .blocked
                    .compare_exchange(0, now, Ordering::Relaxed, Ordering::Relaxed);
            }
            Poll::Ready(_) => self.blocked.store(0, Ordering::Relaxed),
        }
    }

    /// Writes what is left of the replacement; Ready once it is all out.
    fn drain(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        while let Some((bytes, done)) = self.replacement.as_mut() {
            if *done >= bytes.len() {
                self.replacement = None;
                break;
            }
            let n = std::task::ready!(Pin::new(&mut self.inner).poll_write(cx, &bytes[*done..]))?;
            if n == 0 {
                return Poll::Ready(Err(std::io::ErrorKind::WriteZero.into()));
            }
            *done += n;
        }
        Poll::Ready(Ok(()))
    }

    /// Takes hyper's empty answer in `buf` as written and sends ours instead.
    fn replace(
        &mut self,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Option<Poll<std::io::Result<usize>>> {
        let json = json_answer(buf, &self.metrics)?;
        self.replacement = Some((json, 0));
        Some(match self.drain(cx) {
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            _ => Poll::Ready(Ok(buf.len())),
        })
    }
}

impl<I: AsyncRead + Unpin> AsyncRead for Watched<I> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl<I: AsyncWrite + Unpin> AsyncWrite for Watched<I> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        std::task::ready!(self.drain(cx))?;
        if let Some(r) = self.replace(cx, buf) {
            return r;
        }
        let r = Pin::new(&mut self.inner).poll_write(cx, buf);
        self.note(&r);
        r
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        std::task::ready!(self.drain(cx))?;
        if let Some(first) = bufs.iter().find(|b| !b.is_empty()) {
            if bufs.iter().filter(|b| !b.is_empty()).count() == 1 {
                if let Some(r) = self.replace(cx, first) {
                    return r;
                }
            }
        }
        let r = Pin::new(&mut self.inner).poll_write_vectored(cx, bufs);
        self.note(&r);
        r
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        std::task::ready!(self.drain(cx))?;
        let r = Pin::new(&mut self.inner).poll_flush(cx);
        self.note(&r);
        r
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        std::task::ready!(self.drain(cx))?;
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_hypers_empty_error_heads_are_replaced() {
        let m = Metrics::new("test");
        let hyper =
            b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-length: 0\r\ndate: x\r\n\r\n";
        let ours = json_answer(hyper, &m).expect("hyper's empty 431 is replaced");
        let text = String::from_utf8(ours).unwrap();
        assert!(text.starts_with("HTTP/1.1 431 "), "{text}");
        assert!(text.ends_with(r#"{"code":"headers_too_large","reason":"request head over 64 kB or over 100 header fields"}"#), "{text}");
        let with_body =
            b"HTTP/1.1 400 Bad Request\r\ncontent-length: 40\r\n\r\n{\"code\":\"malformed\"}";
        assert!(
            json_answer(with_body, &m).is_none(),
            "our own 400 has a body"
        );
        // a large write that is not an error head: refused at the status line, not scanned whole
        let mut tick = b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n".to_vec();
        tick.resize(2 << 20, b' ');
        assert!(json_answer(&tick, &m).is_none());
        let mut late = b"HTTP/1.1 400 Bad Request\r\n".to_vec();
        late.resize(4096, b'x');
        late.extend_from_slice(b"content-length: 0\r\n");
        assert!(
            json_answer(&late, &m).is_none(),
            "only a head's first kilobyte is searched"
        );
    }
}
