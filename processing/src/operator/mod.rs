//! The operator's view: a small HTTP server with one built-in page (mission
//! status and progress per station, a WebGL view of the cloud and the part,
//! live counters, the inspection's histogram, per-region table and colour
//! map) and pause / resume / abort buttons that reach rt-control over
//! iceoryx2 request-response (see `docs/operator.md`).
//!
//! The server runs on its own threads: an acceptor and one short-lived
//! thread per connection (at most [`MAX_CONNECTIONS`]), each with read and
//! write timeouts and an overall deadline for the request, so a slow or
//! vanished browser costs one thread for a bounded time and never touches
//! the pipeline. The pipeline only publishes into [`LiveState`] (an `Arc`
//! swap under a brief lock).
//!
//! Security: loopback by default. Bound anywhere else it refuses to start
//! without a token; with a token every request must carry it
//! (`Authorization: Bearer TOKEN` or `?token=TOKEN`), compared in constant
//! time. Commands are rate-limited and logged. Files are served only from
//! the report directory, read-only, after the name is checked and the
//! canonical path is confirmed to lie inside it.
//!
//! ```
//! use mobiscan_processing::operator::OperatorServer;
//! use std::io::{Read, Write};
//! let report = tempfile::tempdir().unwrap();
//! let server = OperatorServer::builder()
//!     .bind("127.0.0.1:0".parse().unwrap())
//!     .report_dir(report.path())
//!     .create()
//!     .unwrap();
//! server.state().update(|s| s.mission.name = "doc".into());
//! let mut tcp = std::net::TcpStream::connect(server.local_addr()).unwrap();
//! tcp.write_all(b"GET /api/state HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
//! let mut answer = String::new();
//! tcp.read_to_string(&mut answer).unwrap();
//! assert!(answer.starts_with("HTTP/1.1 200"));
//! assert!(answer.contains("\"name\":\"doc\""));
//! ```

pub mod cell_means;
pub mod commands;
pub mod coverage;
pub mod files;
pub mod http;
pub mod lidar;
pub mod live;
pub mod state;

pub use state::{LiveState, Snapshot, StationSpan};

use commands::{Bridge, Job, RateLimit};
use http::{Body, Request, Response};
use mobiscan_shared::command::CommandKind;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, SystemTime};

/// Most connections served at once; more are answered 503 and closed.
pub const MAX_CONNECTIONS: usize = 32;
/// Each read from a client must make progress within this.
pub const READ_TIMEOUT: Duration = Duration::from_secs(5);
/// The whole request must arrive within this.
pub const REQUEST_DEADLINE: Duration = Duration::from_secs(10);
/// Each write to a client must make progress within this.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(10);
/// Shortest accepted token.
pub const MIN_TOKEN_LEN: usize = 16;

const PAGE: &str = include_str!("page.html");
const THREE: &[u8] = include_bytes!("assets/three.module.min.js");
const ORBIT: &[u8] = include_bytes!("assets/OrbitControls.js");

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum CreateError {
    /// Bound to a non-loopback address without a token.
    #[error(
        "operator page on {0}: a token is required when not bound to loopback (--operator-token)"
    )]
    TokenRequired(SocketAddr),
    /// The token is too short or has characters that cannot travel in a header.
    #[error("operator token: at least {MIN_TOKEN_LEN} characters of [A-Za-z0-9._~-]")]
    BadToken,
    /// The report directory is not a directory.
    #[error("{}: not a report directory: {source}", path.display())]
    ReportDir {
        /// The path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The address could not be bound.
    #[error("operator page: cannot bind {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
    /// The command bridge to rt-control could not start.
    #[error("operator commands: {0}")]
    Commands(String),
    /// A thread could not be started.
    #[error("operator page: cannot start a thread: {0}")]
    Thread(std::io::Error),
}

/// Builder for [`OperatorServer`].
#[derive(Debug)]
pub struct OperatorBuilder {
    bind: SocketAddr,
    token: Option<String>,
    report_dir: Option<PathBuf>,
    commands: Option<String>,
    poll: Duration,
    rate_per_second: f64,
    rate_burst: u32,
    state: Option<Arc<LiveState>>,
}

impl OperatorBuilder {
    /// Address to listen on (default `127.0.0.1:8080`).
    pub fn bind(mut self, addr: SocketAddr) -> Self {
        self.bind = addr;
        self
    }

    /// Token every request must carry (required off loopback).
    pub fn token(mut self, token: Option<String>) -> Self {
        self.token = token;
        self
    }

    /// Directory whose files are served read-only under `/report/`.
    pub fn report_dir(mut self, dir: impl AsRef<Path>) -> Self {
        self.report_dir = Some(dir.as_ref().to_path_buf());
        self
    }

    /// Forward commands to rt-control on this iceoryx2 service (normally
    /// [`mobiscan_shared::command::service_name`]) and poll its status; off
    /// by default (commands are then answered 503).
    pub fn commands(mut self, service: Option<String>) -> Self {
        self.commands = service;
        self
    }

    /// How often rt-control's status is polled (default 250 ms).
    pub fn poll(mut self, every: Duration) -> Self {
        self.poll = every;
        self
    }

    /// Command rate limit: `burst` at once, refilled at `per_second`
    /// (default 2 per second, burst 4).
    pub fn command_rate(mut self, per_second: f64, burst: u32) -> Self {
        self.rate_per_second = per_second;
        self.rate_burst = burst;
        self
    }

    /// Share this live state (default: a new one, see [`OperatorServer::state`]).
    pub fn state(mut self, state: Arc<LiveState>) -> Self {
        self.state = Some(state);
        self
    }

    /// Binds and starts serving.
    ///
    /// # Errors
    /// [`CreateError`].
    pub fn create(self) -> Result<OperatorServer, CreateError> {
        if let Some(t) = &self.token {
            let ok = t.len() >= MIN_TOKEN_LEN
                && t.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'~' | b'-'));
            if !ok {
                return Err(CreateError::BadToken);
            }
        } else if !self.bind.ip().is_loopback() {
            return Err(CreateError::TokenRequired(self.bind));
        }
        let report_dir = match &self.report_dir {
            Some(d) => {
                let meta = std::fs::metadata(d).map_err(|source| CreateError::ReportDir {
                    path: d.clone(),
                    source,
                })?;
                if !meta.is_dir() {
                    return Err(CreateError::ReportDir {
                        path: d.clone(),
                        source: std::io::Error::other("not a directory"),
                    });
                }
                Some(d.clone())
            }
            None => None,
        };
        let listener = TcpListener::bind(self.bind).map_err(|source| CreateError::Bind {
            addr: self.bind,
            source,
        })?;
        let local = listener.local_addr().map_err(|source| CreateError::Bind {
            addr: self.bind,
            source,
        })?;
        let state = self.state.unwrap_or_default();
        let bridge = match &self.commands {
            Some(service) => Some(
                Bridge::spawn(service, state.clone(), self.poll).map_err(CreateError::Commands)?,
            ),
            None => None,
        };
        let ctx = Arc::new(Context {
            token: self.token,
            report_dir,
            state: state.clone(),
            bridge,
            rate: RateLimit::new(self.rate_per_second, self.rate_burst),
            active: AtomicUsize::new(0),
            deviation: Mutex::new(None),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let stop_flag = stop.clone();
        let acceptor_ctx = ctx.clone();
        let handle = std::thread::Builder::new()
            .name("operator-http".into())
            .spawn(move || accept_loop(&listener, &acceptor_ctx, &stop_flag))
            .map_err(CreateError::Thread)?;
        tracing::info!("operator page at http://{local}/");
        Ok(OperatorServer {
            local,
            state,
            stop,
            handle: Some(handle),
            _ctx: ctx,
        })
    }
}

/// The running server; stops accepting and joins on drop.
#[derive(Debug)]
pub struct OperatorServer {
    local: SocketAddr,
    state: Arc<LiveState>,
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
    _ctx: Arc<Context>,
}

impl OperatorServer {
    /// Starts a builder (loopback `127.0.0.1:8080`, no token, no commands).
    pub fn builder() -> OperatorBuilder {
        OperatorBuilder {
            bind: SocketAddr::from(([127, 0, 0, 1], 8080)),
            token: None,
            report_dir: None,
            commands: None,
            poll: Duration::from_millis(250),
            rate_per_second: 2.0,
            rate_burst: 4,
            state: None,
        }
    }

    /// The address actually bound (the port when 0 was asked for).
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// The live state the page shows.
    pub fn state(&self) -> &Arc<LiveState> {
        &self.state
    }
}

impl Drop for OperatorServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Wake the blocking accept with a connection of our own.
        let mut wake = self.local;
        if wake.ip().is_unspecified() {
            wake.set_ip(match wake {
                SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
                SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
            });
        }
        let _ = TcpStream::connect_timeout(&wake, Duration::from_secs(1));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

type DeviationCache = Option<(SystemTime, u64, Arc<Vec<u8>>)>;

#[derive(Debug)]
struct Context {
    token: Option<String>,
    report_dir: Option<PathBuf>,
    state: Arc<LiveState>,
    bridge: Option<Bridge>,
    rate: RateLimit,
    active: AtomicUsize,
    deviation: Mutex<DeviationCache>,
}

fn accept_loop(listener: &TcpListener, ctx: &Arc<Context>, stop: &AtomicBool) {
    for stream in listener.incoming() {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let Ok(mut stream) = stream else { continue };
        let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
        if ctx.active.fetch_add(1, Ordering::AcqRel) >= MAX_CONNECTIONS {
            ctx.active.fetch_sub(1, Ordering::AcqRel);
            let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
            let _ = Response::error(503, "too many connections").write_to(&mut stream);
            continue;
        }
        let conn_ctx = ctx.clone();
        let spawned = std::thread::Builder::new()
            .name("operator-conn".into())
            .spawn(move || {
                serve_connection(stream, &conn_ctx);
                conn_ctx.active.fetch_sub(1, Ordering::AcqRel);
            });
        if spawned.is_err() {
            ctx.active.fetch_sub(1, Ordering::AcqRel);
        }
    }
}

fn serve_connection(mut stream: TcpStream, ctx: &Context) {
    let peer = stream
        .peer_addr()
        .map_or_else(|_| "?".to_string(), |a| a.to_string());
    let _ = stream.set_read_timeout(Some(READ_TIMEOUT));
    let _ = stream.set_nodelay(true);
    let response = match http::read_request(&mut stream, REQUEST_DEADLINE) {
        Ok(request) => route(&request, ctx, &peer),
        Err(http::ReadRequestError::Closed) => return,
        Err(e) => {
            tracing::debug!("operator page: {peer}: {e}");
            Response::error(e.status(), &e.to_string())
        }
    };
    let _ = response.write_to(&mut stream);
    let _ = stream.shutdown(std::net::Shutdown::Both);
}

fn authorized(request: &Request, ctx: &Context) -> bool {
    let Some(token) = &ctx.token else { return true };
    let given = request
        .header("authorization")
        .and_then(|v| v.strip_prefix("Bearer "))
        .or_else(|| request.query_param("token"));
    given.is_some_and(|g| http::constant_time_eq(g.as_bytes(), token.as_bytes()))
}

fn stat(path: &Path) -> Response {
    Response {
        status: 200,
        content_type: files::content_type(path),
        body: Body::Owned(Vec::new()),
    }
}

fn route(request: &Request, ctx: &Context, peer: &str) -> Response {
    if !authorized(request, ctx) {
        tracing::warn!(
            "operator page: {peer}: {} {} refused: missing or wrong token",
            request.method,
            request.path
        );
        return Response::error(401, "missing or wrong token");
    }
    let path = request.path.as_str();
    let get = request.method == "GET";
    if let Some(name) = path.strip_prefix("/api/command/") {
        if request.method != "POST" {
            return Response::error(405, "commands are POST");
        }
        return command(name, ctx, peer);
    }
    if !get {
        return Response::error(405, "only GET here");
    }
    let asset = |content_type: &'static str, bytes: &'static [u8]| Response {
        status: 200,
        content_type,
        body: Body::Static(bytes),
    };
    match path {
        "/" | "/index.html" => {
            // Module imports carry no Authorization header: the import map
            // gets the (already checked, URL-safe) token as a query.
            let query = ctx
                .token
                .as_ref()
                .map_or_else(String::new, |t| format!("?token={t}"));
            Response {
                status: 200,
                content_type: "text/html; charset=utf-8",
                body: Body::Owned(PAGE.replace("__TOKEN_QUERY__", &query).into_bytes()),
            }
        }
        "/assets/three.module.min.js" => asset("text/javascript", THREE),
        "/assets/OrbitControls.js" => asset("text/javascript", ORBIT),
        "/api/state" => {
            let mut snapshot = (*ctx.state.snapshot()).clone();
            snapshot.report_ready = ctx
                .report_dir
                .as_ref()
                .is_some_and(|d| d.join("report.json").is_file());
            Response::json(200, &snapshot)
        }
        "/api/cloud" => Response {
            status: 200,
            content_type: "application/octet-stream",
            body: Body::Shared(ctx.state.cloud()),
        },
        "/api/part" => {
            let part = ctx.state.part();
            if part.is_empty() {
                Response::error(404, "no part mesh")
            } else {
                Response {
                    status: 200,
                    content_type: "application/octet-stream",
                    body: Body::Shared(part),
                }
            }
        }
        "/api/coverage/regions" => shared_or_404(ctx.state.coverage_regions(), "no part mesh"),
        "/api/coverage" => shared_or_404(ctx.state.coverage(), "no part mesh"),
        "/api/lidar" => shared_or_404(ctx.state.lidar(), "no LiDAR scan yet"),
        "/api/report" => report_file(ctx, "report.json"),
        "/api/deviation" => deviation(ctx),
        _ => match path.strip_prefix("/report/") {
            Some(name) => report_file(ctx, name),
            None => Response::error(404, "no such page"),
        },
    }
}

fn report_file(ctx: &Context, name: &str) -> Response {
    let Some(dir) = &ctx.report_dir else {
        return Response::error(404, "no report directory");
    };
    match files::resolve(dir, name) {
        Ok(full) => match std::fs::read(&full) {
            Ok(bytes) => Response {
                body: Body::Owned(bytes),
                ..stat(&full)
            },
            Err(e) => Response::error(404, &format!("{name}: {e}")),
        },
        Err(e) => Response::error(e.status(), &e.to_string()),
    }
}

fn deviation(ctx: &Context) -> Response {
    let Some(dir) = &ctx.report_dir else {
        return Response::error(404, "no report directory");
    };
    let (Ok(ply), Ok(json)) = (
        files::resolve(dir, "deviation.ply"),
        files::resolve(dir, "report.json"),
    ) else {
        return Response::error(404, "no inspection report yet");
    };
    let Ok(meta) = std::fs::metadata(&ply) else {
        return Response::error(404, "no inspection report yet");
    };
    let key = (
        meta.modified().unwrap_or(SystemTime::UNIX_EPOCH),
        meta.len(),
    );
    let mut cache = ctx.deviation.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some((t, n, bytes)) = cache.as_ref()
        && (*t, *n) == key
    {
        return binary(bytes.clone());
    }
    let tolerance = std::fs::read(&json)
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v.get("tolerance_mm").and_then(serde_json::Value::as_f64))
        .unwrap_or(f64::NAN);
    match files::deviation_binary(&ply, tolerance) {
        Ok(bytes) => {
            let bytes = Arc::new(bytes);
            *cache = Some((key.0, key.1, bytes.clone()));
            binary(bytes)
        }
        Err(e) => Response::error(500, &e.to_string()),
    }
}

fn shared_or_404(bytes: Arc<Vec<u8>>, missing: &str) -> Response {
    if bytes.is_empty() {
        Response::error(404, missing)
    } else {
        binary(bytes)
    }
}

fn binary(bytes: Arc<Vec<u8>>) -> Response {
    Response {
        status: 200,
        content_type: "application/octet-stream",
        body: Body::Shared(bytes),
    }
}

fn command(name: &str, ctx: &Context, peer: &str) -> Response {
    let kind = match CommandKind::parse(name) {
        Some(CommandKind::Status) => {
            return Response::error(400, "status is GET /api/state, not a command");
        }
        Some(k) => k,
        None => {
            tracing::warn!("operator command {name:?} from {peer} refused: unknown");
            return Response::error(
                400,
                &format!("unknown command {name:?} (pause, resume, abort)"),
            );
        }
    };
    if !ctx.rate.try_take() {
        tracing::warn!("operator command {name} from {peer} refused: rate limit");
        return Response::error(429, "too many commands: wait a moment");
    }
    let Some(bridge) = &ctx.bridge else {
        return Response::error(503, "commands are off (no rt-control link configured)");
    };
    let (reply, answer) = std::sync::mpsc::sync_channel(1);
    if bridge.submit(Job { kind, reply }).is_err() {
        return Response::error(503, "command link busy: try again");
    }
    match answer.recv_timeout(commands::ANSWER_TIMEOUT * 2) {
        Ok(Ok(a)) => {
            let ack = commands::ack(kind, &a);
            tracing::info!(
                "operator command {name} from {peer}: {} ({}), phase {}",
                if ack.accepted { "accepted" } else { "refused" },
                ack.message,
                ack.phase
            );
            ctx.state.update(|s| s.last_command = Some(ack.clone()));
            Response::json(if ack.accepted { 200 } else { 409 }, &ack)
        }
        Ok(Err(e)) => {
            tracing::warn!("operator command {name} from {peer}: {e}");
            Response::error(502, &e)
        }
        Err(_) => Response::error(504, "rt-control did not answer in time"),
    }
}
