//! TLS and plain-text rules shared by both services, and the running-server handle.

use std::net::{IpAddr, SocketAddr};
use std::path::Path;
use std::time::Duration;

use tokio::sync::oneshot;
use tonic::transport::{
    Certificate, Channel, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig,
};

use crate::NetError;

/// How a server secures its listening socket.
#[derive(Clone)]
pub enum ServerSecurity {
    /// TLS (rustls) with this certificate chain and private key, both PEM.
    Tls {
        /// PEM certificate chain, leaf first.
        cert_pem: Vec<u8>,
        /// PEM private key.
        key_pem: Vec<u8>,
    },
    /// Unencrypted HTTP/2: accepted only when the bind address is loopback.
    PlaintextLoopbackOnly,
}

impl std::fmt::Debug for ServerSecurity {
    // The private key stays out of logs.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Tls { .. } => f.write_str("Tls { .. }"),
            Self::PlaintextLoopbackOnly => f.write_str("PlaintextLoopbackOnly"),
        }
    }
}

impl ServerSecurity {
    /// TLS from a certificate-chain PEM file and a key PEM file.
    pub fn tls_from_files(cert: &Path, key: &Path) -> Result<Self, NetError> {
        let read = |p: &Path| {
            std::fs::read(p).map_err(|source| NetError::Io { path: p.to_path_buf(), source })
        };
        Ok(Self::Tls { cert_pem: read(cert)?, key_pem: read(key)? })
    }
}

/// Where and how a server listens.
#[derive(Clone, Debug)]
pub struct ServerOptions {
    /// Address to bind (port 0 picks a free port; see [`RunningServer::local_addr`]).
    pub bind: SocketAddr,
    /// TLS or loopback plain text.
    pub security: ServerSecurity,
}

/// Whether a URL host names this machine only.
pub fn is_loopback_host(host: &str) -> bool {
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost")
        || host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Builds a tonic server with the security the options ask for; refuses plain text off loopback.
pub(crate) fn server_builder(
    options: &ServerOptions,
) -> Result<tonic::transport::Server, NetError> {
    let builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(30)))
        .tcp_nodelay(true);
    match &options.security {
        ServerSecurity::Tls { cert_pem, key_pem } => {
            let tls = ServerTlsConfig::new().identity(Identity::from_pem(cert_pem, key_pem));
            builder.tls_config(tls).map_err(|source| NetError::Transport {
                context: format!("TLS setup for {}", options.bind),
                source,
            })
        }
        ServerSecurity::PlaintextLoopbackOnly => {
            if !options.bind.ip().is_loopback() {
                return Err(NetError::PlaintextNotLoopback { addr: options.bind.to_string() });
            }
            Ok(builder)
        }
    }
}

/// Binds the listening socket; done before serving so that port 0 resolves immediately.
pub(crate) async fn bind(
    addr: SocketAddr,
) -> Result<(tonic::transport::server::TcpIncoming, SocketAddr), NetError> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| NetError::Bind { addr, source })?;
    let local = listener.local_addr().map_err(|source| NetError::Bind { addr, source })?;
    Ok((tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)), local))
}

/// Opens a channel to `url`: `https://` needs `ca_pem` (system roots are not trusted, a
/// federation signs its own server certificate); `http://` is accepted for loopback hosts only.
pub(crate) async fn connect(url: &str, ca_pem: Option<&[u8]>) -> Result<Channel, NetError> {
    let bad = |reason: &str| NetError::BadUrl { url: url.to_owned(), reason: reason.to_owned() };
    let uri: tonic::codegen::http::Uri = url.parse().map_err(|_| bad("not a URL"))?;
    let host = uri.host().ok_or_else(|| bad("no host"))?.to_owned();
    let endpoint = Endpoint::from_shared(url.to_owned())
        .map_err(|source| NetError::Transport { context: format!("endpoint {url}"), source })?
        .connect_timeout(Duration::from_secs(10))
        .http2_keep_alive_interval(Duration::from_secs(30))
        .keep_alive_while_idle(true)
        .tcp_nodelay(true);
    let endpoint = match uri.scheme_str() {
        Some("https") => {
            let ca = ca_pem.ok_or_else(|| bad("https needs a CA certificate (ca_cert)"))?;
            let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
            endpoint.tls_config(tls).map_err(|source| NetError::Transport {
                context: format!("TLS for {url}"),
                source,
            })?
        }
        Some("http") => {
            if !is_loopback_host(&host) {
                return Err(NetError::PlaintextNotLoopback { addr: url.to_owned() });
            }
            endpoint
        }
        _ => return Err(bad("scheme must be https (or http on loopback)")),
    };
    endpoint
        .connect()
        .await
        .map_err(|source| NetError::Transport { context: format!("connecting to {url}"), source })
}

/// Reads the CA file a credential names, if any.
pub(crate) fn read_ca(path: Option<&Path>) -> Result<Option<Vec<u8>>, NetError> {
    path.map(|p| std::fs::read(p).map_err(|source| NetError::Io { path: p.to_path_buf(), source }))
        .transpose()
}

/// A server running on the current tokio runtime.
#[derive(Debug)]
pub struct RunningServer {
    addr: SocketAddr,
    shutdown: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
}

impl RunningServer {
    pub(crate) fn spawn<F>(addr: SocketAddr, serve: impl FnOnce(oneshot::Receiver<()>) -> F) -> Self
    where
        F: std::future::Future<Output = Result<(), tonic::transport::Error>> + Send + 'static,
    {
        let (tx, rx) = oneshot::channel();
        let task = tokio::spawn(serve(rx));
        Self { addr, shutdown: Some(tx), task }
    }

    /// The address actually bound.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops accepting calls, lets running ones finish, and waits for the server to end.
    pub async fn shutdown(mut self) -> Result<(), NetError> {
        if let Some(tx) = self.shutdown.take() {
            // The receiver is gone only if the server already ended; join reports why.
            let _ = tx.send(());
        }
        match (&mut self.task).await {
            Ok(result) => result
                .map_err(|source| NetError::Transport { context: "serving".to_owned(), source }),
            Err(e) => Err(NetError::Protocol(format!("server task failed: {e}"))),
        }
    }
}

impl Drop for RunningServer {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_hosts() {
        for h in ["localhost", "127.0.0.1", "127.3.2.1", "[::1]", "::1", "LOCALHOST"] {
            assert!(is_loopback_host(h), "{h}");
        }
        for h in ["10.0.0.1", "example.org", "0.0.0.0", "[::]", "localhost.example.org"] {
            assert!(!is_loopback_host(h), "{h}");
        }
    }

    #[test]
    fn plaintext_off_loopback_is_refused() {
        let opts = |ip: &str| ServerOptions {
            bind: format!("{ip}:0").parse().unwrap(),
            security: ServerSecurity::PlaintextLoopbackOnly,
        };
        assert!(matches!(
            server_builder(&opts("0.0.0.0")),
            Err(NetError::PlaintextNotLoopback { .. })
        ));
        assert!(server_builder(&opts("127.0.0.1")).is_ok());
    }
}
