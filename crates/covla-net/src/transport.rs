//! TLS and plain-text rules shared by both services, and the running-server handle.

use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::path::Path;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use hyper_util::client::legacy::connect::HttpConnector;
use hyper_util::rt::TokioIo;
use tokio::io::{AsyncRead, AsyncWrite, BufReader, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, oneshot};
use tokio_stream::Stream;
use tonic::codegen::http::Uri;
use tonic::transport::server::{Connected, TcpConnectInfo, TcpIncoming};
use tonic::transport::{
    Certificate, Channel, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig,
};
use tower::ServiceExt;

use crate::NetError;

/// Bytes one read from a socket may take, below TLS, on both sides of every connection. rustls
/// reads at most one record (16 KiB) from its transport at a time, so an unbuffered 400 MiB
/// payload cost 25,600 `recvfrom` calls; through this buffer a read takes whatever the kernel
/// holds, up to 256 KiB. At most `max_connections` (1,024) such buffers exist on a server: a
/// bound of 256 MiB (the allocator may commit a buffer in full when it is made).
pub(crate) const SOCKET_READ_BYTES: usize = 256 << 10;

/// How a server secures its listening socket.
#[derive(Clone)]
pub enum ServerSecurity {
    /// TLS (rustls) with this certificate chain and private key, both PEM.
    Tls {
        /// PEM certificate chain, leaf first.
        cert_pem: Vec<u8>,
        /// PEM private key.
        key_pem: Vec<u8>,
        /// Mutual TLS: PEM of the operator's CA; every caller must then present a certificate
        /// it signed (in addition to its bearer token). `None`: server-authenticated TLS.
        client_ca_pem: Option<Vec<u8>>,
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
    /// TLS from a certificate-chain PEM file and a key PEM file, with mutual TLS when
    /// `client_ca` names the CA whose certificates callers must present.
    pub fn tls_from_files(
        cert: &Path,
        key: &Path,
        client_ca: Option<&Path>,
    ) -> Result<Self, NetError> {
        let read = |p: &Path| {
            std::fs::read(p).map_err(|source| NetError::Io { path: p.to_path_buf(), source })
        };
        Ok(Self::Tls {
            cert_pem: read(cert)?,
            key_pem: read(key)?,
            client_ca_pem: client_ca.map(read).transpose()?,
        })
    }
}

/// Where and how a server listens.
#[derive(Clone, Debug)]
pub struct ServerOptions {
    /// Address to bind (port 0 picks a free port; see [`RunningServer::local_addr`]).
    pub bind: SocketAddr,
    /// TLS or loopback plain text.
    pub security: ServerSecurity,
    /// What a peer, authenticated or not, may hold open.
    pub limits: ConnectionLimits,
}

impl ServerOptions {
    /// `bind` and `security` with the default [`ConnectionLimits`].
    pub fn new(bind: SocketAddr, security: ServerSecurity) -> Self {
        Self { bind, security, limits: ConnectionLimits::default() }
    }
}

/// The HTTP/2 stream window both sides use by default (h2's own is 64 KiB, which held a
/// 400 MiB stream on loopback to a fifth of a plain socket: `covla bench net`).
pub const HTTP2_STREAM_WINDOW_BYTES: u32 = 4 << 20;

/// HTTP/2 frames up to this size (h2's default is 16 KiB, its maximum 16 MiB - 1).
const HTTP2_MAX_FRAME_BYTES: u32 = 1 << 20;

/// Bounds on connections, checked before any token is (a peer needs none to open a socket).
/// The defaults follow what gRPC servers facing the internet use (gRPC core's 20 s keepalive
/// timeout, a few hundred concurrent streams, a handshake deadline of seconds).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConnectionLimits {
    /// Open connections at once (TLS handshakes in progress included); more are closed at
    /// accept, with one log line per second saying how many were refused.
    pub max_connections: usize,
    /// A TLS handshake not finished by then is dropped.
    pub handshake_timeout: Duration,
    /// HTTP/2 streams (calls) in flight on one connection.
    pub max_streams_per_connection: u32,
    /// TCP keepalive probes on idle sockets, so dead peers release their slot.
    pub tcp_keepalive: Duration,
    /// HTTP/2 pings every this often; a peer that does not answer within
    /// [`Self::http2_keepalive_timeout`] is disconnected.
    pub http2_keepalive_interval: Duration,
    /// See [`Self::http2_keepalive_interval`].
    pub http2_keepalive_timeout: Duration,
    /// HTTP/2 flow-control window of one stream; a connection's is twice this. It bounds
    /// what a peer may send before the server reads (memory: `max_connections` x 2 x this),
    /// and a parameter stream moves at most one window per round trip between the peers.
    pub http2_stream_window_bytes: u32,
    /// A connection that has carried no authenticated request this long after it was
    /// accepted is closed (TLS done or not): otherwise a peer with no token holds a connection
    /// permit for as long as it likes by finishing the handshake and sending nothing.
    pub auth_timeout: Duration,
    /// Connections one client (token) may hold open at once; a request on a further
    /// connection is refused with RESOURCE_EXHAUSTED, and that connection then closes at the
    /// auth timeout. A client with a valid token could otherwise hold every permit.
    pub max_connections_per_client: usize,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self {
            max_connections: 1024,
            handshake_timeout: Duration::from_secs(10),
            max_streams_per_connection: 128,
            tcp_keepalive: Duration::from_secs(60),
            http2_keepalive_interval: Duration::from_secs(30),
            http2_keepalive_timeout: Duration::from_secs(20),
            http2_stream_window_bytes: HTTP2_STREAM_WINDOW_BYTES,
            auth_timeout: Duration::from_secs(15),
            max_connections_per_client: 32,
        }
    }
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
    let l = &options.limits;
    let builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(l.http2_keepalive_interval))
        .http2_keepalive_timeout(Some(l.http2_keepalive_timeout))
        .max_concurrent_streams(Some(l.max_streams_per_connection))
        // Streams a peer opens and resets before they are accepted (the "rapid reset" flood).
        .http2_max_pending_accept_reset_streams(Some(l.max_streams_per_connection as usize))
        .initial_stream_window_size(Some(l.http2_stream_window_bytes))
        .initial_connection_window_size(Some(l.http2_stream_window_bytes.saturating_mul(2)))
        .max_frame_size(Some(HTTP2_MAX_FRAME_BYTES))
        .tcp_nodelay(true);
    match &options.security {
        ServerSecurity::Tls { cert_pem, key_pem, client_ca_pem } => {
            let mut tls = ServerTlsConfig::new()
                .identity(Identity::from_pem(cert_pem, key_pem))
                .timeout(l.handshake_timeout);
            if let Some(ca) = client_ca_pem {
                // Required, not optional: a caller without a certificate fails the handshake.
                tls = tls.client_ca_root(Certificate::from_pem(ca)).client_auth_optional(false);
            }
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

/// Binds the listening socket; done before serving so that port 0 resolves immediately. The
/// connection cap is `limits.max_connections` lowered to what the descriptor limit leaves
/// (`crate::fdlimit`), so connections never take the descriptors the server's files need.
pub(crate) async fn bind(
    addr: SocketAddr,
    limits: &ConnectionLimits,
    gate: &ConnectionGate,
) -> Result<(CappedIncoming, SocketAddr), NetError> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| NetError::Bind { addr, source })?;
    let local = listener.local_addr().map_err(|source| NetError::Bind { addr, source })?;
    let inner = TcpIncoming::from(listener)
        .with_nodelay(Some(true))
        .with_keepalive(Some(limits.tcp_keepalive));
    let nofile = crate::fdlimit::raise_nofile();
    let cap = crate::fdlimit::connection_budget(limits.max_connections, nofile);
    if cap < limits.max_connections {
        tracing::warn!(
            wanted = limits.max_connections,
            cap,
            nofile = nofile.unwrap_or(0),
            "connection cap lowered to leave file descriptors for the server's own files"
        );
    }
    Ok((CappedIncoming::new(inner, cap, gate.clone(), limits.auth_timeout), local))
}

/// Every open connection by peer address, with the client it authenticated as: the listener
/// registers each accepted socket, the auth layer admits the socket of every request it lets
/// through (at most `max_per_client` connections per client id), and a socket not admitted
/// `auth_timeout` after accept closes itself.
#[derive(Clone, Debug)]
pub struct ConnectionGate {
    inner: Arc<GateInner>,
}

#[derive(Debug)]
struct GateInner {
    max_per_client: usize,
    state: std::sync::Mutex<GateState>,
}

#[derive(Debug, Default)]
struct GateState {
    conns: std::collections::HashMap<SocketAddr, Arc<Conn>>,
    per_client: std::collections::HashMap<String, usize>,
}

/// One connection's standing at the gate: the client it was admitted for (counted against
/// that client until it closes), `None` until a request on it authenticates.
#[derive(Debug, Default)]
struct Conn {
    owner: std::sync::Mutex<Option<String>>,
}

impl Conn {
    fn owner(&self) -> std::sync::MutexGuard<'_, Option<String>> {
        self.owner.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

impl ConnectionGate {
    /// A gate admitting at most `max_per_client` connections per client id.
    pub fn new(max_per_client: usize) -> Self {
        Self {
            inner: Arc::new(GateInner {
                max_per_client: max_per_client.max(1),
                state: Default::default(),
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, GateState> {
        self.inner.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Admits the connection from `peer` for client `id` (a request of it passed the token
    /// check); refused when `id` already holds `max_per_client` other connections. A peer the
    /// gate does not know (not accepted through it) is admitted.
    pub fn admit(&self, peer: SocketAddr, id: &str) -> Result<(), String> {
        let mut st = self.lock();
        let Some(conn) = st.conns.get(&peer).cloned() else { return Ok(()) };
        let mut owner = conn.owner();
        if owner.is_some() {
            return Ok(());
        }
        let held = st.per_client.entry(id.to_owned()).or_default();
        if *held >= self.inner.max_per_client {
            return Err(format!(
                "at most {} connections per client are open at once",
                self.inner.max_per_client
            ));
        }
        *held += 1;
        *owner = Some(id.to_owned());
        Ok(())
    }

    fn register(&self, peer: SocketAddr) -> Arc<Conn> {
        let conn = Arc::new(Conn::default());
        self.lock().conns.insert(peer, conn.clone());
        conn
    }

    fn release(&self, peer: SocketAddr, conn: &Arc<Conn>) {
        let mut st = self.lock();
        if st.conns.get(&peer).is_some_and(|c| Arc::ptr_eq(c, conn)) {
            st.conns.remove(&peer);
        }
        let owner = conn.owner().take();
        if let Some(id) = owner
            && let Some(n) = st.per_client.get_mut(&id)
        {
            *n = n.saturating_sub(1);
            if *n == 0 {
                st.per_client.remove(&id);
            }
        }
    }
}

/// A connection's place at the gate, for as long as it is open.
struct GateEntry {
    gate: ConnectionGate,
    peer: SocketAddr,
    conn: Arc<Conn>,
    /// The auth timeout, until the first admitted request: it wakes the read that closes an
    /// unadmitted connection.
    timer: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Drop for GateEntry {
    fn drop(&mut self) {
        self.gate.release(self.peer, &self.conn);
    }
}

/// Accepted sockets, at most `max_connections` open at once: each holds a permit until it
/// closes, and a socket accepted with none left is closed at once.
pub(crate) struct CappedIncoming {
    inner: TcpIncoming,
    permits: Arc<Semaphore>,
    gate: ConnectionGate,
    auth_timeout: Duration,
    refused: u64,
    last_log: Option<Instant>,
    logged: u64,
}

impl CappedIncoming {
    fn new(
        inner: TcpIncoming,
        max_connections: usize,
        gate: ConnectionGate,
        auth_timeout: Duration,
    ) -> Self {
        Self {
            inner,
            permits: Arc::new(Semaphore::new(max_connections)),
            gate,
            auth_timeout,
            refused: 0,
            last_log: None,
            logged: 0,
        }
    }

    /// One line per second at most, however fast refusals come.
    fn log_refusals(&mut self) {
        let now = Instant::now();
        if self.last_log.is_some_and(|t| now.duration_since(t) < Duration::from_secs(1)) {
            return;
        }
        let total = self.refused;
        tracing::warn!(
            refused = total - self.logged,
            total,
            "connection cap reached: refusing new connections"
        );
        self.logged = total;
        self.last_log = Some(now);
    }
}

impl Stream for CappedIncoming {
    type Item = std::io::Result<CappedStream>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        loop {
            match Pin::new(&mut self.inner).poll_next(cx) {
                Poll::Ready(Some(Ok(stream))) => {
                    match self.permits.clone().try_acquire_owned() {
                        Ok(permit) => {
                            let wait = stream.peer_addr().ok().map(|peer| {
                                let conn = self.gate.register(peer);
                                let timer = Some(Box::pin(tokio::time::sleep(self.auth_timeout)));
                                GateEntry { gate: self.gate.clone(), peer, conn, timer }
                            });
                            let stream = BufReader::with_capacity(SOCKET_READ_BYTES, stream);
                            return Poll::Ready(Some(Ok(CappedStream {
                                stream,
                                wait,
                                _permit: permit,
                            })));
                        }
                        Err(_) => {
                            // Dropping the socket closes it before any byte is read.
                            drop(stream);
                            self.refused += 1;
                            self.log_refusals();
                        }
                    }
                }
                Poll::Ready(Some(Err(e))) => return Poll::Ready(Some(Err(e))),
                Poll::Ready(None) => return Poll::Ready(None),
                Poll::Pending => return Poll::Pending,
            }
        }
    }
}

/// An accepted socket holding one of the server's connection permits.
pub(crate) struct CappedStream {
    stream: BufReader<TcpStream>,
    /// The connection's place at the gate (`None`: its peer address was unknown).
    wait: Option<GateEntry>,
    _permit: OwnedSemaphorePermit,
}

impl Connected for CappedStream {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.stream.get_ref().connect_info()
    }
}

impl AsyncRead for CappedStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        if let Some(w) = &mut self.wait
            && let Some(timer) = &mut w.timer
        {
            if w.conn.owner().is_some() {
                w.timer = None;
            } else if timer.as_mut().poll(cx).is_ready() {
                // hyper always has a read pending on a connection, so the timer's wake-up
                // lands here even when the peer sends nothing; the error closes the socket.
                tracing::debug!(peer = %w.peer, "closing a connection with no authenticated request");
                return Poll::Ready(Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    "no authenticated request on this connection in time",
                )));
            }
        }
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for CappedStream {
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

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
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

/// A client's TLS material: the CA of the server's certificate, and for mutual TLS its own
/// certificate and key (PEM).
#[derive(Default)]
pub(crate) struct ClientTls {
    pub ca_pem: Option<Vec<u8>>,
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
}

impl ClientTls {
    /// Reads the files a credential names.
    pub fn of(credential: &crate::ClientCredential) -> Result<Self, NetError> {
        let read = |p: &Path| {
            std::fs::read(p).map_err(|source| NetError::Io { path: p.to_path_buf(), source })
        };
        let identity = match (&credential.client_cert, &credential.client_key) {
            (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
            (None, None) => None,
            _ => {
                return Err(NetError::Credential(
                    "client_cert and client_key go together (mutual TLS)".into(),
                ));
            }
        };
        Ok(Self { ca_pem: read_ca(credential.ca_cert.as_deref())?, identity })
    }
}

/// Opens a channel to `url`: `https://` needs the CA (system roots are not trusted, a
/// federation signs its own server certificate) and presents the client certificate when
/// there is one; `http://` is accepted for loopback hosts only.
pub(crate) async fn connect(url: &str, tls_files: &ClientTls) -> Result<Channel, NetError> {
    let bad = |reason: &str| NetError::BadUrl { url: url.to_owned(), reason: reason.to_owned() };
    let uri: tonic::codegen::http::Uri = url.parse().map_err(|_| bad("not a URL"))?;
    let host = uri.host().ok_or_else(|| bad("no host"))?.to_owned();
    let endpoint = Endpoint::from_shared(url.to_owned())
        .map_err(|source| NetError::Transport { context: format!("endpoint {url}"), source })?
        .connect_timeout(CONNECT_TIMEOUT)
        .http2_keep_alive_interval(Duration::from_secs(30))
        .keep_alive_while_idle(true)
        .initial_stream_window_size(Some(HTTP2_STREAM_WINDOW_BYTES))
        .initial_connection_window_size(Some(HTTP2_STREAM_WINDOW_BYTES.saturating_mul(2)))
        .max_frame_size(Some(HTTP2_MAX_FRAME_BYTES));
    let endpoint = match uri.scheme_str() {
        Some("https") => {
            let ca = tls_files
                .ca_pem
                .as_deref()
                .ok_or_else(|| bad("https needs a CA certificate (ca_cert)"))?;
            let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
            if let Some((cert, key)) = &tls_files.identity {
                tls = tls.identity(Identity::from_pem(cert, key));
            }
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
        .connect_with_connector(socket_connector())
        .await
        .map_err(|source| NetError::Transport { context: format!("connecting to {url}"), source })
}

/// How long a client waits for one TCP connection attempt.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// Opens the TCP connection under a client's channel as tonic's own connector does (hyper's
/// `HttpConnector`: every resolved address, happy eyeballs between IPv6 and IPv4, nodelay),
/// then reads it through a [`SOCKET_READ_BYTES`] buffer like the server's sockets. tonic puts
/// TLS on top for `https` URLs.
fn socket_connector() -> impl tower::Service<
    Uri,
    Response = TokioIo<BufReader<TcpStream>>,
    Error = Box<dyn std::error::Error + Send + Sync>,
    Future = impl Send,
> + Send
+ Clone {
    let mut http = HttpConnector::new();
    http.enforce_http(false);
    http.set_nodelay(true);
    http.set_connect_timeout(Some(CONNECT_TIMEOUT));
    http.map_response(|io: TokioIo<TcpStream>| {
        TokioIo::new(BufReader::with_capacity(SOCKET_READ_BYTES, io.into_inner()))
    })
    .map_err(Into::into)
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
        let opts = |ip: &str| {
            ServerOptions::new(
                format!("{ip}:0").parse().unwrap(),
                ServerSecurity::PlaintextLoopbackOnly,
            )
        };
        assert!(matches!(
            server_builder(&opts("0.0.0.0")),
            Err(NetError::PlaintextNotLoopback { .. })
        ));
        assert!(server_builder(&opts("127.0.0.1")).is_ok());
    }

    /// Connects `socket_connector` to a fresh listener at `ip`, sends 64 KiB from the accepted
    /// side, and reads 4 KiB as rustls would: the buffer below must then hold more than the
    /// largest TLS record (18,437 bytes on the wire). 64 KiB fits the default loopback
    /// receive queue, so the write completes before anything reads.
    async fn reads_ahead_of_the_caller(ip: &str) {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let listener = tokio::net::TcpListener::bind((ip, 0)).await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let host = if ip.contains(':') { format!("[{ip}]") } else { ip.to_owned() };
        let uri: Uri = format!("https://{host}:{port}").parse().unwrap();
        let (io, accepted) = tokio::join!(socket_connector().oneshot(uri), listener.accept());
        let mut socket = io.unwrap().into_inner();
        let (mut peer, _) = accepted.unwrap();
        assert!(socket.get_ref().nodelay().unwrap());
        let sent: Vec<u8> = (0..64u32 << 10).map(|i| (i % 251) as u8).collect();
        peer.write_all(&sent).await.unwrap();
        peer.flush().await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        let mut got = vec![0u8; 4096];
        socket.read_exact(&mut got).await.unwrap();
        assert!(socket.buffer().len() > 32 << 10, "{} bytes buffered", socket.buffer().len());
        drop(peer);
        socket.read_to_end(&mut got).await.unwrap();
        assert_eq!(got, sent);
    }

    #[tokio::test]
    async fn client_sockets_read_ahead_of_tls_records() {
        reads_ahead_of_the_caller("127.0.0.1").await;
        // IPv6 loopback where the machine has it (a bracketed host in the URL).
        if std::net::TcpListener::bind("[::1]:0").is_ok() {
            reads_ahead_of_the_caller("::1").await;
        }
    }
}
