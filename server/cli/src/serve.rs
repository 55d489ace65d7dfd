//! `hcg-server serve`: its flags, the gRPC service bound behind the accept loop (and TLS and the
//! token check when asked for), grpc.health.v1 (open to probes without the token), the
//! housekeeping that frees the pools of closed connections, expired sessions and idle pools,
//! and a shutdown on SIGINT or SIGTERM that waits for every pool to be freed.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail, ensure};
use hcg_core::EnvConfig;
use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, ServerTlsConfig};
use tonic_health::ServingStatus;

use crate::service::accept::{self, ConnectionLimits, KEEPALIVE_ANSWER};
use crate::service::auth::{self, Token};
use crate::service::budget::{ByteLimits, MAX_REPLY_CEILING_MB, MB, mb};
use crate::service::connection::Deadlines;
use crate::service::options::Limits;
use crate::service::oversize::OversizeAsExhausted;
use crate::service::proto::simulator_service_server::SimulatorServiceServer;
use crate::service::registry::Registry;
use crate::service::runner::PoolRunner;
use crate::service::session::{self, SessionLimits, Sessions};
use crate::service::simulator::SimulatorService;
use crate::service::teardown::{self, LivePools};

/// The flags of `serve`.
#[derive(clap::Args)]
pub struct ServeFlags {
    /// Address to listen on; port 0 picks a free port (printed as "listening on ADDR").
    #[arg(long, default_value = "127.0.0.1:50051")]
    address: SocketAddr,
    /// Allow an address other than loopback. Anyone who reaches it can use the server: add a
    /// token (--token-file or HCG_TOKEN), and TLS (--tls-cert, --tls-key) off a trusted network.
    #[arg(long)]
    allow_remote: bool,
    /// PEM certificate chain for TLS (with --tls-key).
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key for TLS (with --tls-cert).
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// File holding the token every request must carry (`authorization: Bearer <token>`);
    /// without this flag, the HCG_TOKEN environment variable, if set.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Simulation threads shared by every pool (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    #[arg(long, default_value_t = Limits::default().max_envs_per_pool)]
    max_envs_per_pool: usize,
    /// Envs over all pools and clients.
    #[arg(long, default_value_t = Limits::default().max_envs_total)]
    max_envs_total: usize,
    /// MB (2^20 bytes) one reply may hold, estimated before the work (default: an eighth of
    /// --max-memory-mb, at most 512).
    #[arg(long)]
    max_reply_mb: Option<u64>,
    /// MB all pools together may use, estimated from their options (default: three quarters of
    /// this machine's memory, or of its cgroup's limit).
    #[arg(long)]
    max_memory_mb: Option<u64>,
    /// MB one request may hold (tonic refuses larger ones, as RESOURCE_EXHAUSTED).
    #[arg(long, default_value_t = 256)]
    max_request_mb: u64,
    /// Seconds a pool may stay unused before it is closed.
    #[arg(long, default_value_t = Limits::default().idle_timeout.as_secs_f64())]
    idle_timeout_s: f64,
    /// Open connections at most; past it the oldest connection still silent is closed, or the
    /// new one refused (default: 512, or fewer where the open-file limit is lower).
    #[arg(long)]
    max_connections: Option<usize>,
    /// Sessions open at once over all clients (OpenSession); past it, OpenSession is
    /// RESOURCE_EXHAUSTED until one is closed or expires.
    #[arg(long, default_value_t = SessionLimits::default().max_sessions)]
    max_sessions: usize,
    /// Seconds a session lives without a call when its OpenSession names no ttl_s (default:
    /// 300, or --max-session-ttl-s if that is lower).
    #[arg(long)]
    session_ttl_s: Option<f64>,
    /// The longest ttl_s an OpenSession may ask for.
    #[arg(long, default_value_t = SessionLimits::default().max_ttl.as_secs_f64())]
    max_session_ttl_s: f64,
    /// Seconds a new connection may take to send its first bytes (HTTP/2 preface or TLS hello).
    #[arg(long, default_value_t = ConnectionLimits::default().deadlines.handshake.as_secs_f64())]
    handshake_timeout_s: f64,
    /// Seconds a connection that owns no pool may go without a request before it is closed
    /// (clients reconnect on their next call).
    #[arg(long, default_value_t = ConnectionLimits::default().deadlines.idle.as_secs_f64())]
    connection_idle_s: f64,
    /// Seconds between the server's HTTP/2 pings; a client that does not answer one within 20
    /// s is disconnected (and its pools freed).
    #[arg(long, default_value_t = ConnectionLimits::default().keepalive.as_secs_f64())]
    keepalive_s: f64,
    /// Seconds open streams get to finish after SIGINT/SIGTERM, and then pools to be freed.
    #[arg(long, default_value_t = 5.0)]
    grace_s: f64,
    /// Log as JSON lines instead of text.
    #[arg(long)]
    log_json: bool,
}

/// `serve`'s settings, checked.
pub struct ServeArgs {
    pub address: SocketAddr,
    /// Simulation threads shared by all pools (0: one per core).
    pub threads: usize,
    pub limits: Limits,
    pub connections: ConnectionLimits,
    pub tls: Option<ServerTlsConfig>,
    pub token: Option<Token>,
    pub max_request_bytes: u64,
    /// After a shutdown signal, how long open streams may take to finish, and then how long
    /// the pools may take to be freed.
    pub grace: Duration,
    pub log_json: bool,
}

fn seconds(flag: &str, value: f64, zero_ok: bool) -> Result<Duration> {
    ensure!(
        value.is_finite() && (value > 0.0 || (zero_ok && value == 0.0)),
        "--{flag} must be a {} number of seconds",
        if zero_ok { "non-negative" } else { "positive" }
    );
    Ok(Duration::from_secs_f64(value))
}

impl ServeFlags {
    pub fn check(self) -> Result<ServeArgs> {
        if !self.address.ip().is_loopback() && !self.allow_remote {
            bail!(
                "--address {} is not a loopback address: anyone who can reach it could drive this \
                 server's pools. Pass --allow-remote to serve it anyway, with a token \
                 (--token-file or HCG_TOKEN) and, off a trusted network, TLS (--tls-cert, --tls-key)",
                self.address
            );
        }
        let machine = ByteLimits::for_this_machine();
        let max_memory_bytes = self
            .max_memory_mb
            .map_or(machine.max_memory_bytes, |m| m * MB);
        let max_reply_bytes = match self.max_reply_mb {
            Some(m) => m * MB,
            None => (max_memory_bytes / 8).min(machine.max_reply_bytes),
        };
        ensure!(
            max_memory_bytes > 0 && max_reply_bytes > 0,
            "--max-memory-mb and --max-reply-mb must be positive"
        );
        ensure!(
            (1..=MAX_REPLY_CEILING_MB).contains(&self.max_request_mb),
            "--max-request-mb must be 1 to {MAX_REPLY_CEILING_MB}"
        );
        ensure!(
            max_reply_bytes <= MAX_REPLY_CEILING_MB * MB,
            "--max-reply-mb must be at most {MAX_REPLY_CEILING_MB} (protobuf's message limit)"
        );
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => {
                let read = |p: &PathBuf| {
                    std::fs::read(p).with_context(|| format!("reading {}", p.display()))
                };
                Some(ServerTlsConfig::new().identity(Identity::from_pem(read(cert)?, read(key)?)))
            }
            _ => None,
        };
        let token = Token::load(self.token_file.as_deref()).map_err(anyhow::Error::msg)?;
        let max_ttl = seconds("max-session-ttl-s", self.max_session_ttl_s, false)?;
        ensure!(
            max_ttl >= session::MIN_TTL,
            "--max-session-ttl-s must be at least {} s",
            session::MIN_TTL.as_secs_f64()
        );
        let sessions = SessionLimits {
            max_sessions: self.max_sessions,
            default_ttl: match self.session_ttl_s {
                Some(s) => seconds("session-ttl-s", s, false)?,
                None => SessionLimits::default().default_ttl.min(max_ttl),
            },
            max_ttl,
        };
        ensure!(sessions.max_sessions > 0, "--max-sessions must be positive");
        ensure!(
            session::MIN_TTL <= sessions.default_ttl && sessions.default_ttl <= sessions.max_ttl,
            "--session-ttl-s must be between {} s and --max-session-ttl-s",
            session::MIN_TTL.as_secs_f64()
        );
        Ok(ServeArgs {
            address: self.address,
            threads: self.threads,
            limits: Limits {
                max_envs_per_pool: self.max_envs_per_pool,
                max_envs_total: self.max_envs_total,
                idle_timeout: seconds("idle-timeout-s", self.idle_timeout_s, false)?,
                bytes: ByteLimits {
                    max_reply_bytes,
                    max_memory_bytes,
                },
                sessions,
            },
            connections: ConnectionLimits {
                max_connections: self.max_connections.unwrap_or(0),
                deadlines: Deadlines {
                    handshake: seconds("handshake-timeout-s", self.handshake_timeout_s, false)?,
                    idle: seconds("connection-idle-s", self.connection_idle_s, false)?,
                },
                keepalive: seconds("keepalive-s", self.keepalive_s, false)?,
            },
            tls,
            token,
            max_request_bytes: self.max_request_mb * MB,
            grace: seconds("grace-s", self.grace_s, true)?,
            log_json: self.log_json,
        })
    }
}

/// Routes tracing and MuJoCo's own messages to stderr: `RUST_LOG` filters (default: `info`, and
/// `warn` for MuJoCo, whose info topics time every compile).
fn init_logging(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,mujoco=warn"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
    // MuJoCo warnings and errors go to the log under the target `mujoco` (the core also turns
    // warnings into an `unstable` episode end). SAFETY: no other thread uses MuJoCo yet.
    unsafe { mujoco_rs::logging::install_logging_hook() };
}

/// Resolves on SIGINT or SIGTERM. The handlers are installed when this is called, not when the
/// future is first polled, so a signal right after start-up is not lost.
fn shutdown_signal() -> Result<impl std::future::Future<Output = ()>> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut int = signal(SignalKind::interrupt()).context("installing the SIGINT handler")?;
    let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
    Ok(async move {
        tokio::select! {
            _ = int.recv() => tracing::info!("SIGINT: shutting down"),
            _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
        }
    })
}

pub fn run(defaults: EnvConfig, args: ServeArgs) -> Result<()> {
    teardown::map_large_allocations();
    init_logging(args.log_json);
    // Every connection takes a descriptor; the usual soft limit of 1024 is reached long
    // before the machine's.
    let open_files = match accept::raise_open_file_limit() {
        Ok((old, new)) => {
            if old != new {
                tracing::info!(old, new, "raised the open-file limit");
            }
            Some(new)
        }
        Err(e) => {
            tracing::warn!(error = %e, "could not raise the open-file limit");
            None
        }
    };
    let mut args = args;
    args.connections.max_connections =
        accept::connection_cap(args.connections.max_connections, open_files);
    let threads = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .thread_name(|i| format!("hcg-sim-{i}"))
        .panic_handler(|_| tracing::error!("a simulation job panicked"))
        .build()
        .context("building the simulation thread pool")?;
    // The robot as the envs build it, compiled once: GetServerInfo reports its joint ranges.
    let joint_ranges = hcg_core::robot::robot_joint_ranges(&defaults, &hcg_core::deps_dir())
        .context("compiling the robot's model for its joint ranges")?;
    let live = Arc::new(LivePools::default());
    let registry = Arc::new(Registry::new(args.limits.clone()));
    let runner = PoolRunner::new(
        registry.clone(),
        threads,
        hcg_core::deps_dir(),
        live.clone(),
    );
    let service = Arc::new(SimulatorService {
        sessions: Sessions::new(args.limits.sessions),
        registry,
        runner,
        defaults,
        joint_ranges,
    });
    // The async runtime only moves bytes; two threads keep it off the simulation's cores.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("hcg-rpc")
        .enable_all()
        .build()
        .context("building the tokio runtime")?;
    let served = runtime.block_on(serve(service, &args));
    // Handlers still running past the grace period hold pools: drop them, then wait for every
    // pool to be freed, since freeing one while the exit handlers run crashes the process.
    runtime.shutdown_timeout(Duration::from_millis(500));
    let left = live.wait_all_freed(args.grace);
    if left > 0 {
        tracing::warn!(
            pools = left,
            grace_s = args.grace.as_secs_f64(),
            "pools still being freed after the grace period; exiting without exit handlers"
        );
        // SAFETY: _exit ends the process at once; nothing runs after it.
        unsafe { libc::_exit(i32::from(served.is_err())) };
    }
    tracing::info!("all pools freed");
    served
}

async fn serve(service: Arc<SimulatorService>, args: &ServeArgs) -> Result<()> {
    let listener = TcpListener::bind(args.address)
        .await
        .with_context(|| format!("binding {}", args.address))?;
    let local = listener.local_addr()?;
    let (closed_tx, mut closed_rx) = mpsc::unbounded_channel();
    let housekeeping = {
        let service = service.clone();
        let tick = (args.limits.idle_timeout / 4)
            .clamp(Duration::from_millis(100), Duration::from_secs(10));
        tokio::spawn(async move {
            let mut interval = tokio::time::interval(tick);
            let mut sessions = tokio::time::interval(session::REAP_EVERY);
            loop {
                tokio::select! {
                    Some(conn) = closed_rx.recv() => service.runner.connection_closed(&conn),
                    _ = interval.tick() => service.runner.reap_idle(),
                    _ = sessions.tick() => service.reap_sessions(),
                }
            }
        })
    };
    let limits = &args.limits;
    tracing::info!(
        address = %local,
        threads = service.runner.num_threads(),
        max_envs_per_pool = limits.max_envs_per_pool,
        max_envs_total = limits.max_envs_total,
        max_reply_mb = mb(limits.bytes.max_reply_bytes),
        max_memory_mb = mb(limits.bytes.max_memory_bytes),
        idle_timeout_s = limits.idle_timeout.as_secs_f64(),
        max_connections = args.connections.max_connections,
        max_sessions = limits.sessions.max_sessions,
        tls = args.tls.is_some(),
        token = args.token.is_some(),
        mujoco = %crate::service::mujoco_version(),
        "serving hcg.v1"
    );
    if !local.ip().is_loopback() {
        tracing::warn!(address = %local, tls = args.tls.is_some(), token = args.token.is_some(),
        "serving beyond this machine (--allow-remote): anyone who reaches this address can {}",
        match (args.token.is_some(), args.tls.is_some()) {
            (false, _) => "create, step and exhaust pools: set a token (--token-file or HCG_TOKEN)",
            (true, false) => "read the token and the observations off the wire: add TLS unless the network is trusted",
            (true, true) => "try tokens; only clients with the token are served",
        });
    }
    let shutdown = shutdown_signal()?;
    // Tests and scripts read this line to learn the port when they bind port 0.
    println!("listening on {local}");
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(args.connections.keepalive))
        .http2_keepalive_timeout(Some(KEEPALIVE_ANSWER));
    if let Some(tls) = &args.tls {
        builder = builder
            .tls_config(tls.clone())
            .context("the TLS certificate or key")?;
    }
    // Replies are refused past --max-reply-mb before they are built; tonic's own limit is only
    // a backstop above it.
    let encode_limit = (limits.bytes.max_reply_bytes + 64 * MB).min((2 << 30) - 1) as usize;
    let token = args.token.clone();
    let simulator = SimulatorServiceServer::new(service.clone())
        .max_decoding_message_size(args.max_request_bytes as usize)
        .max_encoding_message_size(encode_limit);
    // grpc.health.v1 for launchers, Ray actors and Kubernetes probes: "" and hcg.v1.SimulatorService
    // answer SERVING while the service is up, NOT_SERVING once shutting down. It tells nothing
    // about pools, so it needs no token.
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<SimulatorServiceServer<Arc<SimulatorService>>>()
        .await;
    // gRPC server reflection (v1 and v1alpha, which older grpcurl and grpcio clients ask for),
    // so grpcurl and the like list and call the service without the .proto; behind the same
    // token check as the service.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(crate::service::proto::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1().context("gRPC reflection")?;
    let reflection_v1alpha = reflection().build_v1alpha().context("gRPC reflection")?;
    let reflection_token = token.clone();
    let reflection_alpha_token = token.clone();
    let server = builder
        .add_service(health_service)
        .add_service(OversizeAsExhausted(InterceptedService::new(
            simulator,
            move |req| auth::check(token.as_ref(), req),
        )))
        .add_service(InterceptedService::new(reflection_v1, move |req| {
            auth::check(reflection_token.as_ref(), req)
        }))
        .add_service(InterceptedService::new(reflection_v1alpha, move |req| {
            auth::check(reflection_alpha_token.as_ref(), req)
        }))
        .serve_with_incoming_shutdown(
            accept::incoming(listener, closed_tx, args.connections.clone()),
            async move {
                shutdown.await;
                health
                    .set_service_status("", ServingStatus::NotServing)
                    .await;
                health
                    .set_not_serving::<SimulatorServiceServer<Arc<SimulatorService>>>()
                    .await;
                let _ = stop_tx.send(true);
            },
        );
    let grace = args.grace;
    let forced = async move {
        let mut rx = stop_rx;
        let _ = rx.wait_for(|stop| *stop).await;
        tokio::time::sleep(grace).await;
    };
    tokio::select! {
        result = server => result.context("serving")?,
        _ = forced => tracing::warn!(grace_s = grace.as_secs_f64(), "streams still open after the grace period; stopping anyway"),
    }
    housekeeping.abort();
    let pools = service.runner.close_all();
    tracing::info!(pools, "stopped");
    Ok(())
}
