//! A deliberately small HTTP/1.x subset: one request per connection, a
//! header size limit, a body size limit, an overall deadline for reading
//! the request, and `Connection: close` on every response. Anything else is
//! refused with a status and a one-line message.

use std::io::{Read, Write};
use std::time::{Duration, Instant};

/// Largest request head (request line + headers), bytes.
pub const MAX_HEAD: usize = 16 * 1024;
/// Largest request body, bytes (commands carry none).
pub const MAX_BODY: usize = 4 * 1024;
/// Most header lines.
pub const MAX_HEADERS: usize = 64;

/// A parsed request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    /// `GET`, `POST`, …
    pub method: String,
    /// The path, without the query.
    pub path: String,
    /// The raw query (after `?`), possibly empty.
    pub query: String,
    /// Header names in lower case, values trimmed.
    pub headers: Vec<(String, String)>,
}

impl Request {
    /// The first header named `name` (lower case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }

    /// The first query parameter `name` (no percent-decoding: tokens and
    /// the values used here are plain ASCII).
    pub fn query_param(&self, name: &str) -> Option<&str> {
        self.query.split('&').find_map(|kv| {
            let (k, v) = kv.split_once('=')?;
            (k == name).then_some(v)
        })
    }
}

/// Why a request was not read.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ReadRequestError {
    /// The client closed the connection before a whole head arrived.
    #[error("connection closed before the request was complete")]
    Closed,
    /// The head is larger than [`MAX_HEAD`].
    #[error("request head larger than {MAX_HEAD} bytes")]
    HeadTooLarge,
    /// The body is larger than [`MAX_BODY`].
    #[error("request body larger than {MAX_BODY} bytes")]
    BodyTooLarge,
    /// The client was too slow (read timeout or overall deadline).
    #[error("request not complete within {0:?}")]
    Timeout(Duration),
    /// The request is not valid HTTP/1.x.
    #[error("malformed request: {0}")]
    Malformed(&'static str),
}

impl ReadRequestError {
    /// The HTTP status for this error.
    pub fn status(&self) -> u16 {
        match self {
            Self::Closed | Self::Malformed(_) => 400,
            Self::HeadTooLarge => 431,
            Self::BodyTooLarge => 413,
            Self::Timeout(_) => 408,
        }
    }
}

/// Reads one request from `stream` within `deadline` (the stream's own read
/// timeout bounds each read; the deadline bounds them all, so a client
/// sending a byte now and then cannot hold the connection).
///
/// # Errors
/// [`ReadRequestError`].
pub fn read_request(
    stream: &mut impl Read,
    deadline: Duration,
) -> Result<Request, ReadRequestError> {
    let start = Instant::now();
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    let head_end = loop {
        if let Some(i) = find(&buf, b"\r\n\r\n") {
            break i;
        }
        if buf.len() > MAX_HEAD {
            return Err(ReadRequestError::HeadTooLarge);
        }
        if start.elapsed() > deadline {
            return Err(ReadRequestError::Timeout(deadline));
        }
        match stream.read(&mut chunk) {
            Ok(0) => return Err(ReadRequestError::Closed),
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                return Err(ReadRequestError::Timeout(deadline));
            }
            Err(_) => return Err(ReadRequestError::Closed),
        }
    };
    if head_end > MAX_HEAD {
        return Err(ReadRequestError::HeadTooLarge);
    }
    let request = parse_head(&buf[..head_end])?;
    let body_len = match request.header("content-length") {
        None => 0,
        Some(v) => v
            .parse::<usize>()
            .map_err(|_| ReadRequestError::Malformed("bad Content-Length"))?,
    };
    if request.header("transfer-encoding").is_some() {
        return Err(ReadRequestError::Malformed(
            "Transfer-Encoding is not supported",
        ));
    }
    if body_len > MAX_BODY {
        return Err(ReadRequestError::BodyTooLarge);
    }
    // The body is read and discarded (no endpoint takes one), so that the
    // client sees the response rather than a reset.
    let mut have = buf.len() - (head_end + 4);
    while have < body_len {
        if start.elapsed() > deadline {
            return Err(ReadRequestError::Timeout(deadline));
        }
        match stream.read(&mut chunk) {
            Ok(0) => return Err(ReadRequestError::Closed),
            Ok(n) => have += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return Err(ReadRequestError::Timeout(deadline)),
        }
    }
    Ok(request)
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Parses a request head (without the final blank line).
///
/// # Errors
/// [`ReadRequestError::Malformed`].
pub fn parse_head(head: &[u8]) -> Result<Request, ReadRequestError> {
    let bad = ReadRequestError::Malformed;
    let text = std::str::from_utf8(head).map_err(|_| bad("not UTF-8"))?;
    let mut lines = text.split("\r\n");
    let line = lines.next().ok_or(bad("empty request"))?;
    let mut parts = line.split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(bad("request line is not METHOD TARGET VERSION"));
    };
    if method.is_empty() || !method.bytes().all(|b| b.is_ascii_uppercase()) {
        return Err(bad("bad method"));
    }
    if version != "HTTP/1.1" && version != "HTTP/1.0" {
        return Err(bad("unsupported HTTP version"));
    }
    if !target.starts_with('/') || target.bytes().any(|b| b <= b' ' || b == 0x7f) {
        return Err(bad("bad request target"));
    }
    let (path, query) = target.split_once('?').unwrap_or((target, ""));
    let mut headers = Vec::new();
    for l in lines {
        if headers.len() >= MAX_HEADERS {
            return Err(bad("too many headers"));
        }
        let (name, value) = l.split_once(':').ok_or(bad("header line without ':'"))?;
        if name.is_empty()
            || name
                .bytes()
                .any(|b| !(b.is_ascii_alphanumeric() || b == b'-'))
        {
            return Err(bad("bad header name"));
        }
        headers.push((name.to_ascii_lowercase(), value.trim().to_string()));
    }
    Ok(Request {
        method: method.to_string(),
        path: path.to_string(),
        query: query.to_string(),
        headers,
    })
}

/// A response ready to be written.
#[derive(Debug, Clone)]
pub struct Response {
    /// Status code.
    pub status: u16,
    /// `Content-Type`.
    pub content_type: &'static str,
    /// Body.
    pub body: Body,
}

/// A response body: owned, shared, or static.
#[derive(Debug, Clone)]
pub enum Body {
    /// Built for this response.
    Owned(Vec<u8>),
    /// Shared with the live state (no copy).
    Shared(std::sync::Arc<Vec<u8>>),
    /// Compiled into the binary.
    Static(&'static [u8]),
}

impl Body {
    fn bytes(&self) -> &[u8] {
        match self {
            Self::Owned(v) => v,
            Self::Shared(v) => v,
            Self::Static(s) => s,
        }
    }
}

impl Response {
    /// A JSON response.
    pub fn json(status: u16, value: &impl serde::Serialize) -> Self {
        let body = serde_json::to_vec(value).unwrap_or_else(|e| {
            format!("{{\"error\":\"cannot encode the answer: {e}\"}}").into_bytes()
        });
        Self {
            status,
            content_type: "application/json",
            body: Body::Owned(body),
        }
    }

    /// `{"error": message}` with `status`.
    pub fn error(status: u16, message: &str) -> Self {
        Self::json(status, &serde_json::json!({ "error": message }))
    }

    /// The body bytes.
    pub fn bytes(&self) -> &[u8] {
        self.body.bytes()
    }

    /// Writes the response (and closes the exchange: `Connection: close`).
    ///
    /// # Errors
    /// The stream's write error (e.g. its write timeout for a slow reader).
    pub fn write_to(&self, out: &mut impl Write) -> std::io::Result<()> {
        let body = self.body.bytes();
        let head = format!(
            "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\nX-Frame-Options: DENY\r\nConnection: close\r\n\r\n",
            self.status,
            reason(self.status),
            self.content_type,
            body.len()
        );
        out.write_all(head.as_bytes())?;
        out.write_all(body)?;
        out.flush()
    }
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        409 => "Conflict",
        413 => "Payload Too Large",
        429 => "Too Many Requests",
        431 => "Request Header Fields Too Large",
        502 => "Bad Gateway",
        503 => "Service Unavailable",
        504 => "Gateway Timeout",
        _ => "Error",
    }
}

/// Compares two byte strings in time that depends only on their lengths.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    // black_box keeps the compiler from turning the fold into an early exit.
    std::hint::black_box(diff) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_a_request() {
        let r = parse_head(
            b"GET /api/state?token=abc&x=1 HTTP/1.1\r\nHost: a\r\nAuthorization: Bearer t",
        )
        .unwrap();
        assert_eq!(r.method, "GET");
        assert_eq!(r.path, "/api/state");
        assert_eq!(r.query_param("token"), Some("abc"));
        assert_eq!(r.query_param("y"), None);
        assert_eq!(r.header("authorization"), Some("Bearer t"));
    }

    #[test]
    fn refuses_malformed_heads() {
        for head in [
            &b""[..],
            b"GET",
            b"GET / HTTP/2.0",
            b"get / HTTP/1.1",
            b"GET  / HTTP/1.1",
            b"GET relative HTTP/1.1",
            b"GET / HTTP/1.1\r\nno colon",
            b"GET / HTTP/1.1\r\nBad Name: x",
            b"\xff\xfe / HTTP/1.1",
        ] {
            assert!(
                matches!(parse_head(head), Err(ReadRequestError::Malformed(_))),
                "{:?}",
                String::from_utf8_lossy(head)
            );
        }
    }

    #[test]
    fn limits_head_and_body() {
        let mut big = b"GET / HTTP/1.1\r\nX: ".to_vec();
        big.extend(std::iter::repeat_n(b'a', MAX_HEAD + 10));
        let e = read_request(&mut &big[..], Duration::from_secs(5)).unwrap_err();
        assert_eq!(e, ReadRequestError::HeadTooLarge);
        let body = format!(
            "POST / HTTP/1.1\r\nContent-Length: {}\r\n\r\n",
            MAX_BODY + 1
        );
        let e = read_request(&mut body.as_bytes(), Duration::from_secs(5)).unwrap_err();
        assert_eq!(e, ReadRequestError::BodyTooLarge);
        let e = read_request(&mut &b"GET / HTTP/1.1\r\n"[..], Duration::from_secs(5)).unwrap_err();
        assert_eq!(e, ReadRequestError::Closed);
    }

    #[test]
    fn constant_time_compare() {
        assert!(constant_time_eq(b"secret", b"secret"));
        assert!(!constant_time_eq(b"secret", b"secreT"));
        assert!(!constant_time_eq(b"secret", b"secre"));
    }
}
