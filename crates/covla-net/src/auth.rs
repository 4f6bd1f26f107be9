//! Credentials: bearer tokens, the server's registry of token hashes, and credential files.
//!
//! The registry stores SHA-256 hashes of tokens covla issued itself (32 bytes from the OS
//! CSPRNG): with 256 bits of entropy per token there is no dictionary to precompute, so a salt
//! would add nothing (salts protect low-entropy passwords); tokens are never chosen by people.
//! Every entry carries its federation slot, assigned once at issue and never reused, so
//! revoking or reordering entries moves no one. A running server re-reads the file
//! ([`TokenRegistry::watch`]), so `covla credentials revoke` and `rotate` take effect without a
//! restart.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tonic::metadata::MetadataValue;
use tonic::{Request, Status};

use crate::NetError;

/// Bytes of randomness in an issued token (hex-encoded to twice as many characters).
pub const TOKEN_BYTES: usize = 32;

/// A client's credential file: who it is, its secret token and how to reach the server.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClientCredential {
    /// The client id the server's registry binds to this token.
    pub client_id: String,
    /// The secret bearer token (hex).
    pub token: String,
    /// Server address, `https://host:port` (or `http://` for loopback tests only).
    pub server_url: String,
    /// PEM file of the CA that signed the server certificate; system roots are not used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ca_cert: Option<PathBuf>,
    /// Mutual TLS: PEM of this client's certificate (signed by the server's client CA).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub client_cert: Option<PathBuf>,
    /// Mutual TLS: PEM of this client's private key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub client_key: Option<PathBuf>,
}

impl std::fmt::Debug for ClientCredential {
    // The token never reaches logs through a `{:?}`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientCredential")
            .field("client_id", &self.client_id)
            .field("token", &"<redacted>")
            .field("server_url", &self.server_url)
            .field("ca_cert", &self.ca_cert)
            .field("client_cert", &self.client_cert)
            .finish()
    }
}

impl ClientCredential {
    /// Reads a credential TOML file.
    pub fn load(path: &Path) -> Result<Self, NetError> {
        read_toml(path)
    }

    /// Writes the credential as TOML, mode 0600 whatever the umask (to a fsynced temporary
    /// sibling, then renamed).
    pub fn save(&self, path: &Path) -> Result<(), NetError> {
        write_toml(path, self)
    }
}

/// One line of the server's registry: a client id and the SHA-256 of its token.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegistryEntry {
    /// The client id.
    pub id: String,
    /// Hex SHA-256 of the client's token.
    pub token_sha256: String,
    /// The client's federation slot (its index in every strategy). Files written before slots
    /// existed lack it; such an entry's slot is its position until [`RegistryFile::pin_slots`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slot: Option<u32>,
    /// The most training samples this client may declare when it joins (its largest weight in
    /// a sample-weighted mean), fixed by the operator at issue; `None`: no cap, which a
    /// sample-weighted deployment refuses.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_samples: Option<u64>,
}

/// The largest sample count anyone may declare or be capped at, 2^40 (a thousand times
/// the frames of the largest open robot datasets): [`MAX_SLOTS`] clients at this many sum
/// to 2^56, so no weight total can overflow a u64.
pub const MAX_SAMPLES: u64 = 1 << 40;

/// How often a serving process re-reads its registry file.
pub const REGISTRY_RELOAD: Duration = Duration::from_secs(2);

/// Most slots a registry may use (a bound on what a hostile file can make a server allocate).
pub const MAX_SLOTS: u32 = 1 << 16;

/// The server's registry file: `[[clients]]` entries.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegistryFile {
    /// The slot the next issued client gets (slots are never reused, so a revoked client's
    /// index is not inherited by a newcomer).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next_slot: Option<u32>,
    /// Every registered client.
    #[serde(default)]
    pub clients: Vec<RegistryEntry>,
}

impl RegistryFile {
    /// Reads a registry TOML file.
    pub fn load(path: &Path) -> Result<Self, NetError> {
        read_toml(path)
    }

    /// Writes the registry as TOML (to a fsynced temporary sibling, then renamed).
    pub fn save(&self, path: &Path) -> Result<(), NetError> {
        write_toml(path, self)
    }

    /// Each entry's slot: its own, or its position for entries written before slots.
    pub fn slot_of(&self, position: usize) -> Option<u32> {
        let e = self.clients.get(position)?;
        Some(e.slot.unwrap_or(position as u32))
    }

    /// Writes every entry's slot into it, so later removals cannot shift anyone.
    pub fn pin_slots(&mut self) {
        let next = self.next_slot();
        for (i, e) in self.clients.iter_mut().enumerate() {
            e.slot.get_or_insert(i as u32);
        }
        self.next_slot = Some(next);
    }

    /// The slot the next issued client gets.
    pub fn next_slot(&self) -> u32 {
        let used = (0..self.clients.len()).filter_map(|i| self.slot_of(i)).map(|s| s + 1).max();
        used.unwrap_or(0).max(self.next_slot.unwrap_or(0))
    }

    /// Adds a freshly issued entry under the next slot.
    pub fn add(&mut self, mut entry: RegistryEntry) {
        self.pin_slots();
        let slot = self.next_slot();
        entry.slot = Some(slot);
        self.clients.push(entry);
        self.next_slot = Some(slot + 1);
    }

    /// Removes `id`'s entry (its slot stays used); false when it is not registered.
    pub fn revoke(&mut self, id: &str) -> bool {
        self.pin_slots();
        let before = self.clients.len();
        self.clients.retain(|e| e.id != id);
        before != self.clients.len()
    }

    /// Replaces `id`'s token hash, keeping its slot; false when it is not registered.
    pub fn rotate(&mut self, id: &str, token_sha256: String) -> bool {
        self.pin_slots();
        match self.clients.iter_mut().find(|e| e.id == id) {
            Some(e) => {
                e.token_sha256 = token_sha256;
                true
            }
            None => false,
        }
    }

    /// Client id of every slot (`None` for a slot whose client was revoked), checked as
    /// [`TokenRegistry::new`] checks the file.
    pub fn ids_by_slot(&self) -> Result<Vec<Option<String>>, NetError> {
        TokenRegistry::new(self)?;
        let n = (0..self.clients.len()).filter_map(|i| self.slot_of(i)).max().map_or(0, |m| m + 1);
        let mut out = vec![None; n as usize];
        for (i, e) in self.clients.iter().enumerate() {
            if let Some(s) = self.slot_of(i) {
                out[s as usize] = Some(e.id.clone());
            }
        }
        Ok(out)
    }

    /// Reads the registry at `path` (empty when absent), lets `f` change it, and saves it, all
    /// under an exclusive lock on `path.lock`: concurrent `covla credentials issue` runs queue
    /// instead of losing each other's entries. The save is durable (temporary file fsynced,
    /// renamed, directory fsynced) before the lock is released; nothing is saved if `f` fails.
    pub fn update_locked<R, E: From<NetError>>(
        path: &Path,
        f: impl FnOnce(&mut RegistryFile) -> Result<R, E>,
    ) -> Result<R, E> {
        let io = |p: &Path| {
            let p = p.to_path_buf();
            move |source| NetError::Io { path: p, source }
        };
        let mut lock_path = path.as_os_str().to_owned();
        lock_path.push(".lock");
        let lock_path = PathBuf::from(lock_path);
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(io(&lock_path))?;
        // Released when `lock` is dropped, after the save below.
        lock.lock().map_err(io(&lock_path))?;
        let mut registry = if path.exists() { Self::load(path)? } else { Self::default() };
        let out = f(&mut registry)?;
        write_toml(path, &registry)?;
        drop(lock);
        Ok(out)
    }
}

/// One checked registry entry: id, token hash, sample cap.
#[derive(Debug)]
struct Known {
    id: String,
    hash: [u8; 32],
    max_samples: Option<u64>,
}

/// The checked entries, in the file's order.
type Table = Vec<Known>;

/// Validated registry used by the auth layer: token hashes to client ids. Clones share one
/// table, which [`Self::watch`] replaces when the file changes.
#[derive(Clone, Debug)]
pub struct TokenRegistry {
    entries: Arc<RwLock<Table>>,
}

impl TokenRegistry {
    /// Checks every entry (non-empty unique ids, 64-hex-digit hashes, no repeated hash, unique
    /// slots below [`MAX_SLOTS`]).
    pub fn new(file: &RegistryFile) -> Result<Self, NetError> {
        Ok(Self { entries: Arc::new(RwLock::new(Self::check(file)?)) })
    }

    /// [`Self::new`] on the file at `path`, then re-read every `every`: a changed file that
    /// passes the checks replaces the table (revoked tokens stop working, rotated ones start),
    /// one that does not is logged and ignored (the last good table stays). The watcher
    /// stops when the last clone of the registry is dropped.
    pub fn watch(path: &Path, every: Duration) -> Result<Self, NetError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
        let registry = Self::new(&parse_registry(path, &text)?)?;
        let weak = Arc::downgrade(&registry.entries);
        let path = path.to_path_buf();
        let spawned = std::thread::Builder::new().name("covla-registry-watch".into()).spawn(
            move || {
                let mut last = text;
                loop {
                    std::thread::sleep(every);
                    let Some(entries) = weak.upgrade() else { return };
                    let Ok(now) = std::fs::read_to_string(&path) else {
                        tracing::warn!(path = %path.display(), "registry unreadable; keeping the last one");
                        continue;
                    };
                    if now == last {
                        continue;
                    }
                    match parse_registry(&path, &now).and_then(|f| Self::check(&f)) {
                        Ok(table) => {
                            let n = table.len();
                            *entries.write().unwrap_or_else(std::sync::PoisonError::into_inner) =
                                table;
                            tracing::info!(path = %path.display(), clients = n, "registry reloaded");
                        }
                        Err(e) => {
                            tracing::warn!(path = %path.display(), error = %e, "registry refused; keeping the last one");
                        }
                    }
                    last = now;
                }
            },
        );
        spawned
            .map_err(|source| NetError::Io { path: PathBuf::from("registry watcher"), source })?;
        Ok(registry)
    }

    fn check(file: &RegistryFile) -> Result<Table, NetError> {
        let mut entries: Table = Vec::with_capacity(file.clients.len());
        let mut slots = std::collections::BTreeSet::new();
        for (i, entry) in file.clients.iter().enumerate() {
            let bad = |reason: &str| NetError::Registry {
                client: entry.id.clone(),
                reason: reason.to_owned(),
            };
            if entry.id.is_empty() {
                return Err(bad("empty client id"));
            }
            let hash: [u8; 32] = hex_decode(&entry.token_sha256)
                .and_then(|v| v.try_into().ok())
                .ok_or_else(|| bad("token_sha256 is not 64 hex digits"))?;
            if entries.iter().any(|k| k.id == entry.id) {
                return Err(bad("client id listed twice"));
            }
            if entries.iter().any(|k| k.hash == hash) {
                return Err(bad("token hash shared with another client"));
            }
            let slot = entry.slot.unwrap_or(i as u32);
            if slot >= MAX_SLOTS {
                return Err(bad(&format!("slot {slot} is not below {MAX_SLOTS}")));
            }
            if !slots.insert(slot) {
                return Err(bad(&format!("slot {slot} shared with another client")));
            }
            if let Some(cap) = entry.max_samples
                && !(1..=MAX_SAMPLES).contains(&cap)
            {
                return Err(bad(&format!("max_samples {cap} is not in 1..={MAX_SAMPLES}")));
            }
            entries.push(Known { id: entry.id.clone(), hash, max_samples: entry.max_samples });
        }
        Ok(entries)
    }

    fn table(&self) -> std::sync::RwLockReadGuard<'_, Table> {
        self.entries.read().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The client id whose token this is, if any.
    pub fn identify(&self, token: &str) -> Option<String> {
        let hash: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        // Every entry is compared, without early exit, so timing says nothing about which
        // entry (or how much of a hash) matched.
        let mut found = None;
        for k in self.table().iter() {
            if bool::from(k.hash.ct_eq(&hash)) {
                found = Some(k.id.clone());
            }
        }
        found
    }

    /// Whether `id` is registered now (a revoked client is not).
    pub fn knows(&self, id: &str) -> bool {
        self.table().iter().any(|k| k.id == id)
    }

    /// The sample cap the operator set for `id` (`None`: none, or not registered).
    pub fn max_samples(&self, id: &str) -> Option<u64> {
        self.table().iter().find(|k| k.id == id).and_then(|k| k.max_samples)
    }

    /// Number of registered clients.
    pub fn len(&self) -> usize {
        self.table().len()
    }

    /// Whether no client is registered.
    pub fn is_empty(&self) -> bool {
        self.table().is_empty()
    }
}

fn parse_registry(path: &Path, text: &str) -> Result<RegistryFile, NetError> {
    toml::from_str(text)
        .map_err(|e| NetError::Toml { path: path.to_path_buf(), message: e.to_string() })
}

/// The authenticated client id, put into request extensions by the auth layer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ClientId(pub String);

/// Server-side interceptor: maps `authorization: Bearer <token>` to a [`ClientId`].
#[derive(Clone, Debug)]
pub struct AuthLayer {
    registry: std::sync::Arc<TokenRegistry>,
    service: &'static str,
    gate: Option<crate::transport::ConnectionGate>,
}

impl AuthLayer {
    /// An interceptor for `service` (used in logs) over `registry`.
    pub fn new(registry: std::sync::Arc<TokenRegistry>, service: &'static str) -> Self {
        Self { registry, service, gate: None }
    }

    /// Marks each authenticated request's connection in `gate`, so that it is not closed as
    /// one that never authenticated.
    pub fn with_gate(mut self, gate: crate::transport::ConnectionGate) -> Self {
        self.gate = Some(gate);
        self
    }
}

impl tonic::service::Interceptor for AuthLayer {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        let peer = request.remote_addr();
        let Some(value) = request.metadata().get("authorization") else {
            tracing::warn!(service = self.service, ?peer, "refused: no credentials");
            return Err(Status::unauthenticated("missing authorization: Bearer <token>"));
        };
        let token = value.to_str().ok().and_then(|v| v.strip_prefix("Bearer "));
        let Some(id) = token.and_then(|t| self.registry.identify(t.trim())) else {
            tracing::warn!(service = self.service, ?peer, "refused: unknown credentials");
            return Err(Status::unauthenticated("invalid credentials"));
        };
        if let (Some(gate), Some(peer)) = (&self.gate, peer) {
            gate.admit(peer, &id).map_err(|reason| {
                tracing::warn!(service = self.service, client = id, ?peer, %reason, "refused");
                Status::resource_exhausted(reason)
            })?;
        }
        let id = ClientId(id);
        request.extensions_mut().insert(id);
        Ok(request)
    }
}

/// Client-side interceptor that attaches the bearer token to every call.
#[derive(Clone)]
pub struct BearerToken {
    value: MetadataValue<tonic::metadata::Ascii>,
}

impl std::fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("BearerToken(<redacted>)")
    }
}

impl BearerToken {
    /// Wraps a token; fails if it cannot travel in an HTTP header.
    pub fn new(token: &str) -> Result<Self, NetError> {
        let mut value: MetadataValue<tonic::metadata::Ascii> = format!("Bearer {token}")
            .parse()
            .map_err(|_| NetError::Credential("token is not printable ASCII".to_owned()))?;
        value.set_sensitive(true);
        Ok(Self { value })
    }
}

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        request.metadata_mut().insert("authorization", self.value.clone());
        Ok(request)
    }
}

/// Hex SHA-256 of a token, as stored in the registry.
pub fn token_sha256(token: &str) -> String {
    hex_encode(&Sha256::digest(token.as_bytes()))
}

/// Issues a new credential: a random 32-byte token from the OS CSPRNG, hex-encoded, and the
/// registry entry (its hash) for the server.
pub fn issue_credential(
    client_id: &str,
    server_url: &str,
    ca_cert: Option<PathBuf>,
) -> Result<(ClientCredential, RegistryEntry), NetError> {
    if client_id.is_empty() || client_id.chars().any(|c| c.is_control()) {
        return Err(NetError::Credential(format!("invalid client id {client_id:?}")));
    }
    let mut secret = [0u8; TOKEN_BYTES];
    getrandom::fill(&mut secret)
        .map_err(|e| NetError::Credential(format!("OS random generator failed: {e}")))?;
    let token = hex_encode(&secret);
    let entry = RegistryEntry {
        id: client_id.to_owned(),
        token_sha256: token_sha256(&token),
        slot: None,
        max_samples: None,
    };
    let credential = ClientCredential {
        client_id: client_id.to_owned(),
        token,
        server_url: server_url.to_owned(),
        ca_cert,
        client_cert: None,
        client_key: None,
    };
    Ok((credential, entry))
}

/// Lower-case hex of `bytes`.
pub fn hex_encode(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut out = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        out.push(char::from(DIGITS[usize::from(b >> 4)]));
        out.push(char::from(DIGITS[usize::from(b & 0xf)]));
    }
    out
}

/// Bytes of a hex string (either case), or `None` if it is not hex of even length.
pub fn hex_decode(text: &str) -> Option<Vec<u8>> {
    let digits = text.as_bytes();
    if !digits.len().is_multiple_of(2) {
        return None;
    }
    let nibble = |c: u8| char::from(c).to_digit(16).and_then(|d| u8::try_from(d).ok());
    digits.chunks_exact(2).map(|p| Some(nibble(p[0])? << 4 | nibble(p[1])?)).collect()
}

fn read_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, NetError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
    toml::from_str(&text)
        .map_err(|e| NetError::Toml { path: path.to_path_buf(), message: e.to_string() })
}

/// Writes `value` as TOML through [`covla_fs`] (a crash leaves the old file or the new one),
/// readable by the owner alone: a registry's token hashes and a credential's token are
/// nobody else's business.
fn write_toml<T: Serialize>(path: &Path, value: &T) -> Result<(), NetError> {
    let text = toml::to_string(value)
        .map_err(|e| NetError::Toml { path: path.to_path_buf(), message: e.to_string() })?;
    covla_fs::write_private(path, text.as_bytes())
        .map_err(|source| NetError::Io { path: path.to_path_buf(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn concurrent_updates_keep_every_entry() {
        let dir = std::env::temp_dir().join(format!("covla-registry-lock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("registry.toml");
        let _ = std::fs::remove_file(&path);
        let threads: Vec<_> = (0..8)
            .map(|i| {
                let path = path.clone();
                std::thread::spawn(move || {
                    RegistryFile::update_locked(&path, |r| {
                        // Read-modify-write with a pause in the middle: without the lock the
                        // writers overwrite each other.
                        std::thread::sleep(std::time::Duration::from_millis(5));
                        r.add(RegistryEntry {
                            id: format!("site-{i}"),
                            token_sha256: token_sha256(&format!("t{i}")),
                            slot: None,
                            max_samples: None,
                        });
                        Ok::<_, NetError>(())
                    })
                    .unwrap();
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        let r = RegistryFile::load(&path).unwrap();
        assert_eq!(r.clients.len(), 8, "{:?}", r.clients);
        TokenRegistry::new(&r).unwrap();
        let mut slots: Vec<u32> = r.clients.iter().map(|e| e.slot.unwrap()).collect();
        slots.sort_unstable();
        assert_eq!(slots, (0..8).collect::<Vec<_>>());
        // A failing update saves nothing.
        let e = RegistryFile::update_locked(&path, |r| {
            r.clients.clear();
            Err::<(), _>(NetError::Credential("refused".into()))
        });
        assert!(e.is_err());
        assert_eq!(RegistryFile::load(&path).unwrap().clients.len(), 8);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn sha256_matches_the_published_vector() {
        // FIPS 180-2 example "abc".
        assert_eq!(
            token_sha256("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn hex_round_trips_and_rejects_garbage() {
        assert_eq!(hex_encode(&[0x00, 0xab, 0xff]), "00abff");
        assert_eq!(hex_decode("00ABff"), Some(vec![0x00, 0xab, 0xff]));
        assert_eq!(hex_decode("abc"), None);
        assert_eq!(hex_decode("zz"), None);
    }

    #[test]
    fn issued_credentials_identify_their_client_only() {
        let (a, ea) = issue_credential("site-a", "https://localhost:1", None).unwrap();
        let (b, eb) = issue_credential("site-b", "https://localhost:1", None).unwrap();
        assert_eq!(a.token.len(), 2 * TOKEN_BYTES);
        assert_ne!(a.token, b.token);
        let reg =
            TokenRegistry::new(&RegistryFile { clients: vec![ea, eb], next_slot: None }).unwrap();
        assert_eq!(reg.identify(&a.token).as_deref(), Some("site-a"));
        assert_eq!(reg.identify(&b.token).as_deref(), Some("site-b"));
        assert_eq!(reg.identify(&a.token[1..]), None);
        assert_eq!(reg.identify(""), None);
    }

    #[test]
    fn registry_rejects_duplicates_and_bad_hashes() {
        let e = |id: &str, h: &str| RegistryEntry {
            id: id.into(),
            token_sha256: h.into(),
            slot: None,
            max_samples: None,
        };
        let file = |clients| RegistryFile { clients, next_slot: None };
        let h = token_sha256("t");
        let dup_id = file(vec![e("a", &h), e("a", &token_sha256("u"))]);
        assert!(TokenRegistry::new(&dup_id).is_err());
        let dup_hash = file(vec![e("a", &h), e("b", &h)]);
        assert!(TokenRegistry::new(&dup_hash).is_err());
        assert!(TokenRegistry::new(&file(vec![e("a", "12")])).is_err());
        let mut same_slot = file(vec![e("a", &h), e("b", &token_sha256("u"))]);
        same_slot.clients[1].slot = Some(0);
        assert!(TokenRegistry::new(&same_slot).is_err());
        same_slot.clients[1].slot = Some(MAX_SLOTS);
        assert!(TokenRegistry::new(&same_slot).is_err());
    }

    #[test]
    fn credential_files_round_trip_in_the_documented_format() {
        let dir = std::env::temp_dir().join(format!("covla-net-cred-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let client = dir.join("client.toml");
        std::fs::write(
            &client,
            "client_id = \"site-a\"\ntoken = \"00ff\"\nserver_url = \"https://fed.example:7443\"\nca_cert = \"ca.pem\"\n",
        )
        .unwrap();
        let cred = ClientCredential::load(&client).unwrap();
        assert_eq!(cred.client_id, "site-a");
        assert_eq!(cred.ca_cert.as_deref(), Some(Path::new("ca.pem")));
        cred.save(&client).unwrap();
        assert_eq!(ClientCredential::load(&client).unwrap(), cred);

        let registry = dir.join("registry.toml");
        std::fs::write(
            &registry,
            format!("[[clients]]\nid = \"site-a\"\ntoken_sha256 = \"{}\"\n", token_sha256("00ff")),
        )
        .unwrap();
        let file = RegistryFile::load(&registry).unwrap();
        assert_eq!(TokenRegistry::new(&file).unwrap().identify("00ff").as_deref(), Some("site-a"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn slots_survive_revocation_and_are_never_reused() {
        let e = |id: &str| RegistryEntry {
            id: id.into(),
            token_sha256: token_sha256(id),
            slot: None,
            max_samples: None,
        };
        // A file from before slots: positions become slots.
        let mut r = RegistryFile { clients: vec![e("a"), e("b"), e("c")], next_slot: None };
        assert!(r.revoke("b"));
        assert!(!r.revoke("b"));
        let ids = r.ids_by_slot().unwrap();
        assert_eq!(ids, [Some("a".into()), None, Some("c".into())]);
        // Revoking the last slot does not hand it to the next client either.
        assert!(r.revoke("c"));
        r.add(e("d"));
        assert_eq!(r.clients.iter().find(|x| x.id == "d").unwrap().slot, Some(3));
        assert!(r.rotate("a", token_sha256("new")));
        assert_eq!(r.clients[0].slot, Some(0));
        let reg = TokenRegistry::new(&r).unwrap();
        assert_eq!(reg.identify("new").as_deref(), Some("a"));
        assert_eq!(reg.identify("a"), None);
    }

    #[test]
    fn a_watched_registry_follows_its_file() {
        let dir = std::env::temp_dir().join(format!("covla-registry-watch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("registry.toml");
        let e = |id: &str| RegistryEntry {
            id: id.into(),
            token_sha256: token_sha256(id),
            slot: None,
            max_samples: None,
        };
        RegistryFile { clients: vec![e("a")], next_slot: None }.save(&path).unwrap();
        let reg = TokenRegistry::watch(&path, Duration::from_millis(20)).unwrap();
        assert_eq!(reg.identify("a").as_deref(), Some("a"));
        let wait_for = |what: &str, ok: &dyn Fn() -> bool| {
            let t0 = std::time::Instant::now();
            while !ok() {
                assert!(t0.elapsed() < Duration::from_secs(5), "{what}");
                std::thread::sleep(Duration::from_millis(10));
            }
        };
        RegistryFile::update_locked(&path, |r| {
            r.add(e("b"));
            r.revoke("a");
            Ok::<_, NetError>(())
        })
        .unwrap();
        wait_for("reload", &|| reg.identify("b").is_some());
        assert_eq!(reg.identify("a"), None);
        // A broken file is refused; the last good table stays.
        std::fs::write(&path, "clients = 3").unwrap();
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(reg.identify("b").as_deref(), Some("b"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn debug_output_hides_the_token() {
        let (cred, _) = issue_credential("site-a", "https://localhost:1", None).unwrap();
        assert!(!format!("{cred:?}").contains(&cred.token));
    }
}
