//! `scatterscan serve [--config FILE] [--listen ADDR:PORT]`: the capture
//! service. Without a config file it runs on the simulated rig and says so.

use crate::cli::exit::{Exit, ExitContext};
use anyhow::{bail, Context};
use scatterscan::authority::Authority;
use scatterscan::config::Config;
use scatterscan::engine::Service;
use scatterscan::http::auth::Credentials;
use scatterscan::http::guard::HostPolicy;
use scatterscan::http::{self, AppState};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// TOML configuration (see docs/configuration.md). Default: none, i.e.
    /// the simulated rig with every documented default.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Address and port to listen on (overrides `server.listen`); port 0
    /// picks a free one (the log says which).
    #[arg(long)]
    pub listen: Option<SocketAddr>,
    /// Sessions directory (overrides `server.state_dir`).
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
    /// Log as JSON lines (one object per event, fields kept) instead of text.
    #[arg(long)]
    pub log_json: bool,
}

/// Log to stderr; `RUST_LOG` filters (default `info`).
pub fn init_logging(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // Under systemd: native journal entries, span fields kept as fields.
    if let Some(journal) = scatterscan::notify::journald_layer() {
        use tracing_subscriber::layer::SubscriberExt as _;
        use tracing_subscriber::util::SubscriberInitExt as _;
        let _ = tracing_subscriber::registry()
            .with(filter)
            .with(journal)
            .try_init();
        return;
    }
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    // A second init (tests, or another command set it up) is harmless.
    let _ = if json {
        builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .try_init()
    } else {
        builder.try_init()
    };
}

pub fn load_config(path: Option<&PathBuf>) -> anyhow::Result<Config> {
    match path {
        Some(p) => Config::load(p).exit_with(Exit::Usage),
        None => Ok(Config::default()),
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    init_logging(args.log_json);
    let mut config = load_config(args.config.as_ref())?;
    if let Some(l) = args.listen {
        config.server.listen = l;
    }
    if let Some(d) = &args.state_dir {
        config.server.state_dir = d.clone();
    }
    config.validate()?;
    let token = config.bearer_token()?;
    let allowed_hosts = config.allowed_hosts()?;
    let listen = config.server.listen;
    if !listen.ip().is_loopback() && token.is_none() {
        bail!(
            "refusing to listen on {listen}: it is not a loopback address, so set \
             server.bearer_token or server.bearer_token_file (see docs/configuration.md)"
        );
    }
    match &args.config {
        Some(p) => tracing::info!(config = %p.display(), "configuration loaded"),
        None => {
            tracing::info!("no --config given: running on the SIMULATED rig with default settings")
        }
    }
    if config.is_simulated() {
        tracing::info!(
            clock = ?config.sim.clock,
            seed = config.sim.seed,
            projector = ?config.projector.backend,
            "the camera is simulated (hw-sim), watching the configured projector"
        );
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(serve(config, token, allowed_hosts))
}

async fn serve(
    config: Config,
    token: Option<String>,
    allowed_hosts: Vec<Authority>,
) -> anyhow::Result<()> {
    let max_body = config.server.max_body_bytes;
    let listen = config.server.listen;
    let service = Service::start(config)
        .await
        .context("starting the capture service")?;
    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .with_context(|| format!("cannot listen on {listen}"))?;
    let bound = listener.local_addr().context("reading the bound address")?;
    let state = AppState {
        service: service.clone(),
        credentials: Arc::new(Credentials::new(token)),
        // The bound address: with `--listen ...:0` only it has the port.
        hosts: Arc::new(HostPolicy::new(bound, allowed_hosts)),
    };
    let app = http::router(state, max_body);
    tracing::info!(address = %bound, "listening on http://{bound}");
    // Tests and scripts read the port from this line.
    println!("listening on http://{bound}");
    service.notify_ready();
    let shutdown_service = service.clone();
    axum::serve(listener, app)
        .with_graceful_shutdown(async move {
            shutdown_signal().await;
            tracing::info!("shutting down: stopping the capture after its current frame");
            shutdown_service.shutdown().await;
        })
        .await
        .context("serving HTTP")?;
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = ctrl_c => {},
                    _ = term.recv() => {},
                }
            }
            Err(_) => {
                let _ = ctrl_c.await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}
