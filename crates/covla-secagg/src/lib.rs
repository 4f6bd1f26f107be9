//! Secure aggregation of federated updates in the SecAgg family (Bonawitz et al. 2017): the
//! server learns the sum of the surviving clients' vectors and nothing else about any one of
//! them, and up to `n − t` clients may drop out after uploading their keys. Every pair is
//! masked by default; [`Client::sparse`] restricts masks and shares to a neighbourhood of a
//! given degree, as SecAgg+ (Bell et al. 2020) does: a Harary graph (a ring, [`neighbours`])
//! whose labels are randomly permuted each round ([`Graph::random`]), so a round costs
//! O(degree) per client.
//!
//! One round, with `n` clients and threshold `t`:
//!
//! 1. **keys**: client i draws two X25519 key pairs, `c` (to encrypt the shares it sends) and
//!    `s` (to agree pairwise masks), and a 32-byte self-mask seed `b_i`, and publishes both
//!    public keys and a hash of `b_i` ([`Client::advertise`]).
//! 2. **shares**: client i Shamir-shares `b_i` and its
//!    mask secret key `s_i` among all n clients with threshold t (GF(256), `sharks`), and sends
//!    share j to client j encrypted with ChaCha20-Poly1305 under `KDF(DH(c_i, c_j), i, j)`,
//!    relayed by the server, which cannot read it ([`Client::share`]).
//! 3. **masked input**: y_i = enc(x_i) + PRG(b_i) + Σ_{j>i} PRG(s_ij) − Σ_{j<i} PRG(s_ij)
//!    mod 2^32, with `s_ij = KDF(DH(s_i, s_j), round)` and PRG the ChaCha20 keystream
//!    ([`Client::masked_input`]). Only the survivors' y_i reach the server.
//! 4. **unmasking**: the server names the survivors; each answering survivor reveals its
//!    share of b_i for every survivor i and of s_d for every dropped client d
//!    ([`Client::unmask`]). With at least t answers the server rebuilds them, removes the
//!    self-masks and the dropped clients' pairwise masks, and decodes the sum
//!    ([`Server::aggregate`]). With fewer it fails with [`SecAggError::BelowThreshold`] and the
//!    round is retried.
//!
//! Encoding ([`FixedPoint`]): each value is clipped to `[-range, range]` and rounded to a
//! multiple of `2^-bits`, two's complement in `u32`; the sum of `n` values decodes exactly
//! while `n·range·2^bits < 2^31`. The decoded sum is within `n·2^-(bits+1)` of the true sum of
//! the clipped values, the mean within `2^-(bits+1)`.
//!
//! Threat model: an honest-but-curious server. The share ciphertexts are authenticated
//! (ChaCha20-Poly1305 under a key of their direction, pair and round), and every secret the
//! server rebuilds is checked against what its owner committed to in the keys phase (the
//! public key for s, a hash for b), so a relay that alters a share, or a client whose
//! unmasking answer is wrong, fails the round instead of silently corrupting the sum. Still
//! out of reach: a server that lies about who dropped (Bonawitz et al. add signatures and a
//! consistency check for the active case), and a client that masks any bounded value of its
//! choice (the sum hides it from every robust rule).

pub mod rule;
pub mod session;

use std::collections::BTreeMap;

use chacha20::ChaCha20;
use chacha20::cipher::{KeyIvInit, StreamCipher};
use chacha20poly1305::ChaCha20Poly1305;
use chacha20poly1305::aead::{Aead, KeyInit};
use sha2::{Digest, Sha256};
use x25519_dalek::{PublicKey, StaticSecret};

/// What can fail in a round.
#[derive(Debug, thiserror::Error)]
pub enum SecAggError {
    /// Too few survivors answered the unmasking to rebuild the seeds.
    #[error(
        "secure aggregation: {got} clients answered the unmasking, the threshold is {threshold}; retry the round"
    )]
    BelowThreshold {
        /// Answers received.
        got: usize,
        /// Shares needed.
        threshold: usize,
    },
    /// A setting or message that cannot work.
    #[error("secure aggregation: {0}")]
    Invalid(String),
}

type Result<T> = std::result::Result<T, SecAggError>;

fn bad<T>(m: String) -> Result<T> {
    Err(SecAggError::Invalid(m))
}

/// Fixed-point encoding of f32 values into `Z_{2^32}`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedPoint {
    /// Fractional bits: values are multiples of `2^-bits`.
    pub bits: u32,
    /// Values are clipped to `[-range, range]` before encoding.
    pub range: f32,
}

impl FixedPoint {
    /// The finest encoding whose sum over `clients` values in `[-range, range]` cannot wrap.
    pub fn for_clients(clients: usize, range: f32) -> Result<Self> {
        if !(range.is_finite() && range > 0.0) || clients == 0 {
            return bad(format!("no encoding for {clients} clients and range {range}"));
        }
        let room = (2f64.powi(31) - 1.0) / (clients as f64 * f64::from(range));
        if room < 1.0 {
            return bad(format!("{clients} clients of range {range} overflow 32 bits"));
        }
        Ok(Self { bits: room.log2().floor().min(30.0) as u32, range })
    }

    /// Largest error of one decoded value (half a step).
    pub fn step_error(&self) -> f64 {
        0.5 / 2f64.powi(self.bits as i32)
    }

    fn encode(&self, v: f32) -> u32 {
        let s = 2f64.powi(self.bits as i32);
        let q = (f64::from(v.clamp(-self.range, self.range)) * s).round() as i64;
        q as i32 as u32
    }

    /// Decodes a sum of encoded values.
    pub fn decode(&self, sum: u32) -> f64 {
        f64::from(sum as i32) / 2f64.powi(self.bits as i32)
    }
}

/// The keystream PRG: `len` words of ChaCha20 under `key`.
fn prg(key: &[u8; 32], len: usize) -> Vec<u32> {
    let mut buf = vec![0u8; len * 4];
    let mut c = ChaCha20::new(key.into(), &[0u8; 12].into());
    c.apply_keystream(&mut buf);
    buf.chunks_exact(4).map(|w| u32::from_le_bytes([w[0], w[1], w[2], w[3]])).collect()
}

/// SHA-256 key derivation with a domain label and the round.
fn kdf(label: &str, secret: &[u8], round: u64) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(label.as_bytes());
    h.update(round.to_le_bytes());
    h.update(secret);
    h.finalize().into()
}

/// The public keys a client advertises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Keys {
    /// Encrypts the shares sent to this client.
    pub c_pk: [u8; 32],
    /// Agrees pairwise masks.
    pub s_pk: [u8; 32],
    /// Commits to the self-mask seed b (a hash of it and the round), so that the b the
    /// server rebuilds from the unmasking shares can be checked.
    pub b_commit: [u8; 32],
}

fn b_commitment(b: &[u8; 32], round: u64) -> [u8; 32] {
    kdf("covla-secagg b commitment", b, round)
}

impl Keys {
    /// What a client with these secrets advertises in `round`.
    fn of(c_sk: &StaticSecret, s_sk: &StaticSecret, b: &[u8; 32], round: u64) -> Self {
        Self {
            c_pk: PublicKey::from(c_sk).to_bytes(),
            s_pk: PublicKey::from(s_sk).to_bytes(),
            b_commit: b_commitment(b, round),
        }
    }

    /// What a client drawing its secrets from `entropy` advertises in `round`, before it
    /// knows its place in the round (a deployed client's keys phase).
    pub(crate) fn of_entropy(entropy: &[u8; 96], round: u64) -> Self {
        let (c, s, b) = secrets(entropy);
        Self::of(&StaticSecret::from(c), &StaticSecret::from(s), &b, round)
    }
}

/// Length of one encrypted share: the b and s shares and the authentication tag.
pub const CIPHERTEXT_LEN: usize = 2 * SHARE_LEN + 16;

/// One encrypted share, from client `from` to client `to`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncryptedShare {
    /// Sender.
    pub from: usize,
    /// Recipient.
    pub to: usize,
    /// ChaCha20-Poly1305 ciphertext of the share of b and the share of s, with its tag.
    pub ciphertext: Vec<u8>,
}

/// A survivor's answer to the unmasking: shares of b for survivors, of s for the dropped.
#[derive(Debug, Clone, Default)]
pub struct Unmasking {
    /// Client -> its b-share held by the answering client.
    pub b_shares: BTreeMap<usize, Vec<u8>>,
    /// Dropped client -> its s-share held by the answering client.
    pub s_shares: BTreeMap<usize, Vec<u8>>,
}

/// A client's side of one round.
pub struct Client {
    id: usize,
    n: usize,
    threshold: usize,
    round: u64,
    c_sk: StaticSecret,
    s_sk: StaticSecret,
    b: [u8; 32],
    keys: BTreeMap<usize, Keys>,
    /// The clients this one masks with and shares to, itself included, sorted.
    neighbours: Vec<usize>,
    /// Shares received: sender -> (b-share, s-share).
    held: BTreeMap<usize, (Vec<u8>, Vec<u8>)>,
}

/// Client `id`'s neighbourhood (itself included) among `n` clients in SecAgg+'s sparse graph:
/// the `degree` nearest on a ring (a Harary graph, `degree / 2` on each side); every client
/// once `degree >= n - 1`, which is SecAgg's complete graph. Server and clients compute it
/// alike from (n, degree).
pub fn neighbours(id: usize, n: usize, degree: usize) -> Vec<usize> {
    if degree + 1 >= n {
        return (0..n).collect();
    }
    let half = degree.div_ceil(2);
    let mut v: Vec<usize> = (0..=2 * half).map(|k| (id + n + k - half) % n).collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// Who masks with and shares to whom in a round: SecAgg+'s Harary graph of a degree on `n`
/// clients, with its labels permuted ([`Graph::random`]: SecAgg+'s random graph, from a
/// public seed both sides know) or not ([`Graph::ring`]). Every neighbourhood has the same
/// size, and j is i's neighbour exactly when i is j's.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Graph {
    n: usize,
    degree: usize,
    /// Ring position of each client, and the client at each ring position.
    position: Vec<usize>,
    client_at: Vec<usize>,
}

impl Graph {
    /// The ring: client i sits at position i.
    pub fn ring(n: usize, degree: usize) -> Self {
        Self { n, degree, position: (0..n).collect(), client_at: (0..n).collect() }
    }

    /// The ring with clients placed by a Fisher-Yates shuffle drawn from `seed` (ChaCha20
    /// under a hash of it), as SecAgg+ samples its graph afresh each round.
    pub fn random(n: usize, degree: usize, seed: u64) -> Self {
        let key = kdf("covla-secagg graph", &(n as u64).to_le_bytes(), seed);
        let words = prg(&key, 2 * n.max(1));
        let mut client_at: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let r = (u64::from(words[2 * i]) << 32) | u64::from(words[2 * i + 1]);
            // The modulo bias of a 64-bit draw over at most 255 clients is below 2^-56.
            client_at.swap(i, (r % (i as u64 + 1)) as usize);
        }
        let mut position = vec![0; n];
        for (p, &c) in client_at.iter().enumerate() {
            position[c] = p;
        }
        Self { n, degree, position, client_at }
    }

    /// Neighbours of each client besides itself (every other client at `n - 1` or more).
    pub fn degree(&self) -> usize {
        self.degree
    }

    /// Clients in the graph.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the graph has no clients.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Client `id`'s neighbourhood, itself included, sorted.
    pub fn neighbours(&self, id: usize) -> Vec<usize> {
        let Some(&p) = self.position.get(id) else { return Vec::new() };
        let mut v: Vec<usize> =
            neighbours(p, self.n, self.degree).into_iter().map(|q| self.client_at[q]).collect();
        v.sort_unstable();
        v
    }

    /// The size of every neighbourhood (itself included).
    pub fn neighbourhood(&self) -> usize {
        neighbours(0, self.n, self.degree).len()
    }
}

/// Splits 64 bytes of entropy into the client's secrets.
fn secrets(entropy: &[u8; 96]) -> ([u8; 32], [u8; 32], [u8; 32]) {
    let mut c = [0u8; 32];
    let mut s = [0u8; 32];
    let mut b = [0u8; 32];
    c.copy_from_slice(&entropy[..32]);
    s.copy_from_slice(&entropy[32..64]);
    b.copy_from_slice(&entropy[64..]);
    (c, s, b)
}

const SHARE_LEN: usize = 33;

impl Client {
    /// Client `id` of `n` with threshold `t` for `round`; `entropy` must come from a CSPRNG
    /// (the simulation seeds it for reproducibility).
    pub fn new(
        id: usize,
        n: usize,
        threshold: usize,
        round: u64,
        entropy: &[u8; 96],
    ) -> Result<Self> {
        Self::sparse(id, n, threshold, round, entropy, n.saturating_sub(1))
    }

    /// As [`Client::new`] in SecAgg+'s sparse graph of `degree` (see [`neighbours`]): masks
    /// and shares only with its neighbours, so a round costs O(degree) per client instead of
    /// O(n); the threshold counts shares among the neighbourhood (at most `degree + 1`).
    pub fn sparse(
        id: usize,
        n: usize,
        threshold: usize,
        round: u64,
        entropy: &[u8; 96],
        degree: usize,
    ) -> Result<Self> {
        Self::in_graph(id, &Graph::ring(n, degree), threshold, round, entropy)
    }

    /// As [`Client::new`] in `graph` (see [`Graph`]): masks and shares only with its
    /// neighbours, so a round costs O(degree) per client instead of O(n); the threshold
    /// counts shares among the neighbourhood.
    pub fn in_graph(
        id: usize,
        graph: &Graph,
        threshold: usize,
        round: u64,
        entropy: &[u8; 96],
    ) -> Result<Self> {
        let n = graph.len();
        if id >= n || threshold < 2 || threshold > n || n > 255 {
            return bad(format!(
                "client {id} of {n} with threshold {threshold} (need 2 <= t <= n <= 255)"
            ));
        }
        let near = graph.neighbours(id);
        if threshold > near.len() {
            return bad(format!(
                "threshold {threshold} exceeds the {} clients of a degree-{} neighbourhood",
                near.len(),
                graph.degree
            ));
        }
        let (c, s, b) = secrets(entropy);
        Ok(Self {
            id,
            n,
            threshold,
            round,
            c_sk: StaticSecret::from(c),
            s_sk: StaticSecret::from(s),
            b,
            keys: BTreeMap::new(),
            neighbours: near,
            held: BTreeMap::new(),
        })
    }

    /// Phase 1: the public keys.
    pub fn advertise(&self) -> Keys {
        Keys::of(&self.c_sk, &self.s_sk, &self.b, self.round)
    }

    /// The key of the share `from` sends `to` (one of them this client): each direction of
    /// each pair has its own, used once, so a nonce is never repeated under a key.
    fn share_cipher(&self, from: usize, to: usize) -> Result<ChaCha20Poly1305> {
        let other = if from == self.id { to } else { from };
        let k = self
            .keys
            .get(&other)
            .ok_or_else(|| SecAggError::Invalid(format!("no keys of client {other}")))?;
        let dh = self.c_sk.diffie_hellman(&PublicKey::from(k.c_pk));
        let mut label = dh.as_bytes().to_vec();
        label.extend((from as u64).to_le_bytes());
        label.extend((to as u64).to_le_bytes());
        let key = kdf("covla-secagg share", &label, self.round);
        Ok(ChaCha20Poly1305::new(&chacha20poly1305::Key::from(key)))
    }

    /// Phase 2: with every client's keys, the encrypted shares of b and s for each client.
    pub fn share(&mut self, keys: &BTreeMap<usize, Keys>) -> Result<Vec<EncryptedShare>> {
        if keys.len() != self.n {
            return bad(format!(
                "client {} got {} clients' keys, expected {}",
                self.id,
                keys.len(),
                self.n
            ));
        }
        self.keys = keys.clone();
        let m = self.neighbours.len();
        let dealer = sharks::Sharks(self.threshold as u8);
        let b_shares: Vec<sharks::Share> = dealer.dealer(&self.b).take(m).collect();
        let s_shares: Vec<sharks::Share> = dealer.dealer(&self.s_sk.to_bytes()).take(m).collect();
        let mut out = Vec::new();
        for (&j, (bs, ss)) in self.neighbours.clone().iter().zip(b_shares.iter().zip(&s_shares)) {
            let mut plain = Vec::from(bs);
            plain.extend(Vec::from(ss));
            if j == self.id {
                self.held.insert(j, (Vec::from(bs), Vec::from(ss)));
                continue;
            }
            let ciphertext = self
                .share_cipher(self.id, j)?
                .encrypt(&chacha20poly1305::Nonce::from([0u8; 12]), plain.as_slice())
                .map_err(|_| SecAggError::Invalid(format!("encrypting the share for {j}")))?;
            out.push(EncryptedShare { from: self.id, to: j, ciphertext });
        }
        Ok(out)
    }

    /// Receives the shares addressed to this client.
    pub fn receive(&mut self, shares: &[EncryptedShare]) -> Result<()> {
        for s in shares.iter().filter(|s| s.to == self.id) {
            if !self.neighbours.contains(&s.from) {
                return bad(format!("a share from client {}, not a neighbour", s.from));
            }
            if s.ciphertext.len() != CIPHERTEXT_LEN {
                return bad(format!("share from {} has {} bytes", s.from, s.ciphertext.len()));
            }
            let plain = self
                .share_cipher(s.from, self.id)?
                .decrypt(&chacha20poly1305::Nonce::from([0u8; 12]), s.ciphertext.as_slice())
                .map_err(|_| {
                    SecAggError::Invalid(format!(
                        "the share from client {} fails authentication (altered in the relay?)",
                        s.from
                    ))
                })?;
            let (b, sk) = plain.split_at(SHARE_LEN);
            self.held.insert(s.from, (b.to_vec(), sk.to_vec()));
        }
        Ok(())
    }

    /// Phase 3: the masked encoding of `x`.
    pub fn masked_input(&self, x: &[f32], fp: &FixedPoint) -> Result<Vec<u32>> {
        let mut y: Vec<u32> = x.iter().map(|&v| fp.encode(v)).collect();
        add(&mut y, &prg(&kdf("covla-secagg self", &self.b, self.round), x.len()), false);
        for &j in &self.neighbours {
            if j == self.id {
                continue;
            }
            let k = self
                .keys
                .get(&j)
                .ok_or_else(|| SecAggError::Invalid(format!("no keys of client {j}")))?;
            let key = pair_key(&self.s_sk, &k.s_pk, self.round);
            add(&mut y, &prg(&key, x.len()), j < self.id);
        }
        Ok(y)
    }

    /// Phase 4: shares of b for `survivors`, of s for the clients that dropped.
    pub fn unmask(&self, survivors: &[usize]) -> Unmasking {
        let mut u = Unmasking::default();
        for (&from, (b, s)) in &self.held {
            if survivors.contains(&from) {
                u.b_shares.insert(from, b.clone());
            } else {
                u.s_shares.insert(from, s.clone());
            }
        }
        u
    }
}

fn pair_key(sk: &StaticSecret, pk: &[u8; 32], round: u64) -> [u8; 32] {
    let dh = sk.diffie_hellman(&PublicKey::from(*pk));
    kdf("covla-secagg pair", dh.as_bytes(), round)
}

/// y += m (or −= m) mod 2^32.
fn add(y: &mut [u32], m: &[u32], subtract: bool) {
    for (a, b) in y.iter_mut().zip(m) {
        *a = if subtract { a.wrapping_sub(*b) } else { a.wrapping_add(*b) };
    }
}

/// The server's side: it sees keys, ciphertexts, masked vectors and the unmasking shares.
pub struct Server {
    n: usize,
    threshold: usize,
    round: u64,
    keys: BTreeMap<usize, Keys>,
    graph: Graph,
}

/// Rebuilds a 32-byte secret from the answers' shares of it, or fails below the threshold.
fn recover<'a>(threshold: usize, shares: impl Iterator<Item = &'a Vec<u8>>) -> Result<[u8; 32]> {
    let parsed: Vec<sharks::Share> = shares
        .map(|s| {
            sharks::Share::try_from(s.as_slice())
                .map_err(|e| SecAggError::Invalid(format!("bad share: {e}")))
        })
        .collect::<Result<_>>()?;
    if parsed.len() < threshold {
        return Err(SecAggError::BelowThreshold { got: parsed.len(), threshold });
    }
    let secret = sharks::Sharks(threshold as u8)
        .recover(parsed.iter())
        .map_err(|e| SecAggError::Invalid(format!("shares do not rebuild a secret: {e}")))?;
    <[u8; 32]>::try_from(secret.as_slice())
        .map_err(|_| SecAggError::Invalid(format!("rebuilt secret has {} bytes", secret.len())))
}

impl Server {
    /// A round over `keys` (every client that advertised).
    pub fn new(threshold: usize, round: u64, keys: BTreeMap<usize, Keys>) -> Result<Self> {
        let graph = Graph::ring(keys.len(), keys.len().saturating_sub(1));
        Self::in_graph(threshold, round, keys, graph)
    }

    /// As [`Server::new`] for clients in `graph` ([`Client::in_graph`]); the clients must be
    /// numbered `0..n`.
    pub fn in_graph(
        threshold: usize,
        round: u64,
        keys: BTreeMap<usize, Keys>,
        graph: Graph,
    ) -> Result<Self> {
        let n = keys.len();
        if threshold < 2 || threshold > n {
            return bad(format!("threshold {threshold} for {n} clients"));
        }
        if keys.keys().copied().ne(0..n) {
            return bad("clients must be numbered 0..n".into());
        }
        if graph.len() != n {
            return bad(format!("a graph of {} clients for {n} clients' keys", graph.len()));
        }
        Ok(Self { n, threshold, round, keys, graph })
    }

    /// The sum of the survivors' vectors (`masked`: survivor -> y_i), from the survivors'
    /// unmasking answers; decoded with `fp`.
    pub fn aggregate(
        &self,
        masked: &BTreeMap<usize, Vec<u32>>,
        answers: &BTreeMap<usize, Unmasking>,
        fp: &FixedPoint,
    ) -> Result<Vec<f64>> {
        if answers.len() < self.threshold {
            return Err(SecAggError::BelowThreshold {
                got: answers.len(),
                threshold: self.threshold,
            });
        }
        let Some(len) = masked.values().next().map(Vec::len) else {
            return bad("no masked inputs".into());
        };
        if masked.values().any(|y| y.len() != len) {
            return bad("masked inputs of different lengths".into());
        }
        if masked.len() > self.n {
            return bad(format!("{} masked inputs from {} clients", masked.len(), self.n));
        }
        if let Some(i) = masked.keys().find(|i| !self.keys.contains_key(i)) {
            return bad(format!("a masked input from client {i}, who advertised no keys"));
        }
        let mut sum = vec![0u32; len];
        for y in masked.values() {
            add(&mut sum, y, false);
        }
        for &i in masked.keys() {
            let b = recover(self.threshold, answers.values().filter_map(|a| a.b_shares.get(&i)))?;
            if self.keys.get(&i).map(|k| k.b_commit) != Some(b_commitment(&b, self.round)) {
                return bad(format!(
                    "the unmasking shares do not rebuild client {i}'s committed self-mask seed: \
                     an answer was altered"
                ));
            }
            add(&mut sum, &prg(&kdf("covla-secagg self", &b, self.round), len), true);
        }
        for &d in self.keys.keys().filter(|d| !masked.contains_key(d)) {
            let shares = answers.values().filter_map(|a| a.s_shares.get(&d));
            let s_d = StaticSecret::from(recover(self.threshold, shares)?);
            if self.keys.get(&d).map(|k| k.s_pk) != Some(PublicKey::from(&s_d).to_bytes()) {
                return bad(format!(
                    "the unmasking shares do not rebuild dropped client {d}'s mask key: an \
                     answer was altered"
                ));
            }
            for j in self.graph.neighbours(d) {
                let Some(k) = self.keys.get(&j).filter(|_| j != d && masked.contains_key(&j))
                else {
                    continue;
                };
                let key = pair_key(&s_d, &k.s_pk, self.round);
                // Survivor j added +m if d > j, −m if d < j; remove that.
                add(&mut sum, &prg(&key, len), d > j);
            }
        }
        Ok(sum.into_iter().map(|v| fp.decode(v)).collect())
    }
}

/// One round of the protocol in one process, timed by phase: what the simulation and the
/// benchmark run.
#[derive(Debug, Clone)]
pub struct LocalRound {
    /// The decoded sum of the survivors' inputs.
    pub sum: Vec<f64>,
    /// Seconds for every client's keys, shares and decryption.
    pub setup_s: f64,
    /// Seconds each survivor took to encode and mask its input.
    pub mask_s: Vec<f64>,
    /// Seconds for the server's sum, unmasking and decoding.
    pub server_s: f64,
}

/// Runs round `round` for `inputs.len()` clients (client i seeded with `entropy[i]`, which a
/// deployment draws from the OS) with threshold `threshold` in `graph`; the clients in
/// `dropped` vanish after the shares and before their masked input.
pub fn local_round(
    inputs: &[Vec<f32>],
    entropy: &[[u8; 96]],
    threshold: usize,
    graph: &Graph,
    round: u64,
    fp: &FixedPoint,
    dropped: &[usize],
) -> Result<LocalRound> {
    let n = inputs.len();
    if entropy.len() != n || graph.len() != n {
        return bad(format!(
            "{} entropy blocks and a graph of {} for {n} clients",
            entropy.len(),
            graph.len()
        ));
    }
    let t = std::time::Instant::now();
    let mut cs = Vec::with_capacity(n);
    for (i, e) in entropy.iter().enumerate() {
        cs.push(Client::in_graph(i, graph, threshold, round, e)?);
    }
    let keys: BTreeMap<_, _> = cs.iter().enumerate().map(|(i, c)| (i, c.advertise())).collect();
    let mut relay = Vec::new();
    for c in &mut cs {
        relay.extend(c.share(&keys)?);
    }
    for c in &mut cs {
        c.receive(&relay)?;
    }
    let setup_s = t.elapsed().as_secs_f64();
    let survivors: Vec<usize> = (0..n).filter(|i| !dropped.contains(i)).collect();
    let mut masked = BTreeMap::new();
    let mut mask_s = Vec::with_capacity(survivors.len());
    for &i in &survivors {
        let t = std::time::Instant::now();
        masked.insert(i, cs[i].masked_input(&inputs[i], fp)?);
        mask_s.push(t.elapsed().as_secs_f64());
    }
    let answers: BTreeMap<usize, Unmasking> =
        survivors.iter().map(|&j| (j, cs[j].unmask(&survivors))).collect();
    let t = std::time::Instant::now();
    let sum = Server::in_graph(threshold, round, keys, graph.clone())?
        .aggregate(&masked, &answers, fp)?;
    Ok(LocalRound { sum, setup_s, mask_s, server_s: t.elapsed().as_secs_f64() })
}

pub mod bench {
    //! One secure-aggregation round timed by phase against the plain sum it replaces, both
    //! measured in the same repeat (`covla bench secagg`).

    use std::time::Instant;

    use super::{FixedPoint, Result, local_round};

    /// Median seconds of each phase over the repeats.
    #[derive(Debug, Clone)]
    pub struct SecAggBench {
        /// Keys, shares and their decryption, all clients together.
        pub setup_s: f64,
        /// Encoding and masking, one client (the median client).
        pub mask_s: f64,
        /// The server's sum, unmasking (dropped clients' masks rebuilt) and decoding.
        pub server_s: f64,
        /// The plain f64 sum of the same f32 vectors (what the server does without SecAgg).
        pub plain_s: f64,
        /// Worst |decoded − plain| of the sum.
        pub worst_error: f64,
        /// Fractional bits of the encoding.
        pub bits: u32,
    }

    fn median(mut v: Vec<f64>) -> f64 {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    }

    /// Times `repeats` rounds of `clients` clients with `params` values each, threshold
    /// `threshold` in SecAgg+'s random graph of `degree` (every pair at `clients - 1`),
    /// `dropped` clients vanishing after the shares.
    pub fn round(
        params: usize,
        clients: usize,
        threshold: usize,
        degree: usize,
        dropped: usize,
        repeats: usize,
    ) -> Result<SecAggBench> {
        let fp = FixedPoint::for_clients(clients, 1.0)?;
        let xs: Vec<Vec<f32>> = (0..clients)
            .map(|i| {
                (0..params)
                    .map(|k| (((i * 31 + k * 17) % 1999) as f32 / 1000.0 - 0.999) * 0.731)
                    .collect()
            })
            .collect();
        let (mut setup, mut mask, mut server, mut plain) = (vec![], vec![], vec![], vec![]);
        let mut worst = 0.0f64;
        for r in 0..repeats.max(1) as u64 {
            let entropy: Vec<[u8; 96]> = (0..clients)
                .map(|i| {
                    let mut e = [0u8; 96];
                    for (k, b) in e.iter_mut().enumerate() {
                        *b = (i as u64 * 131 + r * 7 + k as u64 * 29) as u8;
                    }
                    e
                })
                .collect();
            let dropped_ids: Vec<usize> = (0..dropped).collect();
            let graph = super::Graph::random(clients, degree, r);
            let out = local_round(&xs, &entropy, threshold, &graph, r, &fp, &dropped_ids)?;
            setup.push(out.setup_s);
            mask.push(median(out.mask_s));
            server.push(out.server_s);
            let sum = out.sum;
            let survivors: Vec<usize> = (dropped..clients).collect();
            let t = Instant::now();
            let mut want = vec![0.0f64; params];
            for &i in &survivors {
                for (w, x) in want.iter_mut().zip(&xs[i]) {
                    *w += f64::from(*x);
                }
            }
            plain.push(t.elapsed().as_secs_f64());
            worst = sum.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(worst, f64::max);
        }
        Ok(SecAggBench {
            setup_s: median(setup),
            mask_s: median(mask),
            server_s: median(server),
            plain_s: median(plain),
            worst_error: worst,
            bits: fp.bits,
        })
    }
}
