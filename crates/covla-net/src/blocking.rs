//! A federation server with a blocking coordinator API, for synchronous round drivers.

use std::net::SocketAddr;
use std::time::{Duration, SystemTime};

use crate::auth::TokenRegistry;
use crate::hub::{ClientStatus, Hub, HubConfig, Received, Task};
use crate::transport::{RunningServer, ServerOptions};
use crate::{NetError, serve_federation};

/// The federation server on its own tokio runtime, with the [`Hub`] calls made blocking.
#[derive(Debug)]
pub struct BlockingFederationServer {
    // Dropped before the runtime so the server stops while the runtime still runs.
    server: Option<RunningServer>,
    hub: Hub,
    runtime: tokio::runtime::Runtime,
}

impl BlockingFederationServer {
    /// Starts serving `config`'s run on `options.bind`.
    pub fn start(
        options: &ServerOptions,
        registry: TokenRegistry,
        config: HubConfig,
    ) -> Result<Self, NetError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("covla-net-server")
            .enable_all()
            .build()
            .map_err(NetError::Runtime)?;
        let hub = Hub::new(config);
        let server = runtime.block_on(serve_federation(options, registry, hub.clone()))?;
        Ok(Self { server: Some(server), hub, runtime })
    }

    /// The shared hub (its non-waiting calls need no runtime).
    pub fn hub(&self) -> &Hub {
        &self.hub
    }

    /// The address actually bound.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.server.as_ref().map(RunningServer::local_addr)
    }

    /// Blocking [`Hub::wait_for_clients`].
    pub fn wait_for_clients(
        &self,
        min: usize,
        timeout: Duration,
    ) -> Result<Vec<ClientStatus>, NetError> {
        self.runtime.block_on(self.hub.wait_for_clients(min, timeout))
    }

    /// [`Hub::dispatch`].
    pub fn dispatch(&self, round: u64, tasks: Vec<(String, Task)>) -> Result<(), NetError> {
        self.hub.dispatch(round, tasks)
    }

    /// Blocking [`Hub::collect`].
    pub fn collect(
        &self,
        round: u64,
        deadline: SystemTime,
        min_uploads: usize,
    ) -> Result<Vec<(String, Received)>, NetError> {
        self.runtime.block_on(self.hub.collect(round, deadline, min_uploads))
    }

    /// [`Hub::stop`].
    pub fn stop(&self) {
        self.hub.stop();
    }

    /// Stops the server and waits for it to end.
    pub fn shutdown(mut self) -> Result<(), NetError> {
        match self.server.take() {
            Some(server) => self.runtime.block_on(server.shutdown()),
            None => Ok(()),
        }
    }
}
