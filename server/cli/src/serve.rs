//! `hcg-server serve`: binds the gRPC service, logs, frees the pools of closed connections and
//! idle pools, answers grpc.health.v1, and shuts down gracefully on SIGINT or SIGTERM.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use hcg_core::EnvConfig;
use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tonic_health::ServingStatus;

use crate::service::connection::tracked_incoming;
use crate::service::options::Limits;
use crate::service::proto::simulator_server::SimulatorServer;
use crate::service::registry::Registry;
use crate::service::simulator::SimulatorService;

pub struct ServeArgs {
    pub address: SocketAddr,
    /// Simulation threads shared by all pools (0: one per core).
    pub threads: usize,
    pub limits: Limits,
    /// After a shutdown signal, how long open streams may take to finish.
    pub grace: Duration,
    pub log_json: bool,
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
    init_logging(args.log_json);
    let threads = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .thread_name(|i| format!("hcg-sim-{i}"))
        .panic_handler(|_| tracing::error!("a simulation job panicked"))
        .build()
        .context("building the simulation thread pool")?;
    let service = Arc::new(SimulatorService {
        registry: Arc::new(Registry::new(args.limits.clone())),
        threads: Arc::new(threads),
        defaults,
        deps_dir: hcg_core::deps_dir(),
    });
    // The async runtime only moves bytes; two threads keep it off the simulation's cores.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("hcg-rpc")
        .enable_all()
        .build()
        .context("building the tokio runtime")?;
    runtime.block_on(serve(service, args))
}

async fn serve(service: Arc<SimulatorService>, args: ServeArgs) -> Result<()> {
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
            loop {
                tokio::select! {
                    Some(conn) = closed_rx.recv() => service.connection_closed(&conn),
                    _ = interval.tick() => service.reap_idle(),
                }
            }
        })
    };
    tracing::info!(
        address = %local,
        threads = service.threads.current_num_threads(),
        max_envs_per_pool = args.limits.max_envs_per_pool,
        max_envs_total = args.limits.max_envs_total,
        idle_timeout_s = args.limits.idle_timeout.as_secs_f64(),
        mujoco = %crate::service::mujoco_version(),
        "serving hcg.v1"
    );
    let shutdown = shutdown_signal()?;
    // Tests and scripts read this line to learn the port when they bind port 0.
    println!("listening on {local}");
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    // grpc.health.v1 for launchers, Ray actors and Kubernetes probes: "" and hcg.v1.Simulator
    // answer SERVING while the service is up, NOT_SERVING once shutting down.
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<SimulatorServer<Arc<SimulatorService>>>()
        .await;
    let server = tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(
            SimulatorServer::new(service.clone())
                .max_decoding_message_size(256 << 20)
                .max_encoding_message_size(1 << 30),
        )
        .serve_with_incoming_shutdown(tracked_incoming(listener, closed_tx), async move {
            shutdown.await;
            health
                .set_service_status("", ServingStatus::NotServing)
                .await;
            health
                .set_not_serving::<SimulatorServer<Arc<SimulatorService>>>()
                .await;
            let _ = stop_tx.send(true);
        });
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
    let pools = service.registry.remove_all();
    tracing::info!(pools = pools.len(), "stopped");
    drop(pools);
    Ok(())
}
