//! One round of the protocol between machines: the messages of each phase as bytes, and each
//! side's state across the phases. The transport (covla's gRPC federation service) carries
//! the bytes; this module decides what they mean and checks everything that arrives.
//!
//! | phase | server → client i | client i → server |
//! |---|---|---|
//! | keys | [`begin`]: the session id | [`ClientSession::begin`]: i's two public keys |
//! | shares | [`ServerSession::roster`]: i's position, n, t, degree, the graph's kind, every client's keys | [`ClientSession::share`]: i's encrypted shares, one per neighbour |
//! | masked input | [`ServerSession::masking`]: the encoding and the shares addressed to i | [`ClientSession::mask`]: y_i |
//! | unmasking | [`ServerSession::survivors`]: who uploaded y | [`ClientSession::unmask`]: the shares that rebuild the survivors' self-masks and the dropped clients' pair keys |
//!
//! Every message starts with `CSA1`, a kind byte and the session id (little-endian u64), so
//! a message of another kind, another round or another attempt is refused by name. Counts
//! are u16 (at most 255 clients), lengths are checked against what the phase allows before
//! anything is allocated. A session id is fresh for every attempt of every round, and it is
//! the KDF's round, so no two attempts share a mask.
//!
//! A client answers the unmasking once per session: asked twice (with different survivor
//! sets) it would reveal both the self-mask and the pair key of some client.

use std::collections::{BTreeMap, BTreeSet};

use crate::rule::{GraphKind, SecAggConfig};
use crate::{
    Client, EncryptedShare, FixedPoint, Graph, Keys, Result, SHARE_LEN, SecAggError, Server,
    Unmasking, bad,
};

const MAGIC: &[u8; 4] = b"CSA1";

/// The kinds of message, in phase order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
enum Kind {
    Begin = 1,
    Keys = 2,
    Roster = 3,
    Shares = 4,
    Masking = 5,
    Masked = 6,
    Survivors = 7,
    Unmasking = 8,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Begin => "begin",
            Kind::Keys => "keys",
            Kind::Roster => "roster",
            Kind::Shares => "shares",
            Kind::Masking => "masking",
            Kind::Masked => "masked input",
            Kind::Survivors => "survivors",
            Kind::Unmasking => "unmasking",
        }
    }
}

const CIPHER_LEN: usize = crate::CIPHERTEXT_LEN;

fn header(kind: Kind, session: u64) -> Vec<u8> {
    let mut v = MAGIC.to_vec();
    v.push(kind as u8);
    v.extend(session.to_le_bytes());
    v
}

/// A bounds-checked reader of one message.
struct Reader<'a> {
    bytes: &'a [u8],
    what: &'static str,
}

impl<'a> Reader<'a> {
    /// Checks the magic, the kind and the session.
    fn open(bytes: &'a [u8], kind: Kind, session: u64) -> Result<Self> {
        let mut r = Reader { bytes, what: kind.name() };
        if r.take(4)? != MAGIC {
            return bad(format!("a {} message must start with CSA1", kind.name()));
        }
        let k = r.u8()?;
        if k != kind as u8 {
            return bad(format!("expected a {} message, got kind {k}", kind.name()));
        }
        let s = r.u64()?;
        if s != session {
            return bad(format!("a {} message of session {s}, this is session {session}", r.what));
        }
        Ok(r)
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.bytes.len() < n {
            return bad(format!("{} message cut short", self.what));
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Ok(head)
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<usize> {
        let b = self.take(2)?;
        Ok(usize::from(u16::from_le_bytes([b[0], b[1]])))
    }

    fn u64(&mut self) -> Result<u64> {
        let mut a = [0u8; 8];
        a.copy_from_slice(self.take(8)?);
        Ok(u64::from_le_bytes(a))
    }

    fn f32(&mut self) -> Result<f32> {
        let mut a = [0u8; 4];
        a.copy_from_slice(self.take(4)?);
        Ok(f32::from_le_bytes(a))
    }

    fn key(&mut self) -> Result<[u8; 32]> {
        let mut a = [0u8; 32];
        a.copy_from_slice(self.take(32)?);
        Ok(a)
    }

    /// A count of items of `item` bytes each, refused when the message cannot hold them.
    fn count(&mut self, item: usize) -> Result<usize> {
        let n = self.u16()?;
        if n.saturating_mul(item) > self.bytes.len() {
            return bad(format!("{} message declares {n} items it does not hold", self.what));
        }
        Ok(n)
    }

    fn end(self) -> Result<()> {
        if self.bytes.is_empty() {
            Ok(())
        } else {
            bad(format!("{} trailing bytes after a {} message", self.bytes.len(), self.what))
        }
    }
}

fn u16_of(v: usize, what: &str) -> Result<[u8; 2]> {
    u16::try_from(v)
        .map(u16::to_le_bytes)
        .map_err(|_| SecAggError::Invalid(format!("{what} {v} does not fit the wire format")))
}

/// Entropy for one client's secrets, from the operating system's CSPRNG.
pub fn os_entropy() -> Result<[u8; 96]> {
    let mut e = [0u8; 96];
    getrandom::fill(&mut e)
        .map_err(|err| SecAggError::Invalid(format!("the OS random source failed: {err}")))?;
    Ok(e)
}

/// A noise stream seeded from the operating system's CSPRNG (a deployed client's DP noise,
/// which no one else can regenerate).
pub fn os_rng() -> Result<rand::rngs::StdRng> {
    covla_fed::privacy::os_rng().map_err(|err| SecAggError::Invalid(err.to_string()))
}

/// The keys phase's message to every client: the session id.
pub fn begin(session: u64) -> Vec<u8> {
    header(Kind::Begin, session)
}

/// The session a begin message opens.
pub fn session_of_begin(msg: &[u8]) -> Result<u64> {
    if msg.len() != 13 || &msg[..4] != MAGIC || msg[4] != Kind::Begin as u8 {
        return bad(format!("not a begin message ({} bytes)", msg.len()));
    }
    let mut a = [0u8; 8];
    a.copy_from_slice(&msg[5..13]);
    Ok(u64::from_le_bytes(a))
}

/// A client's side of one session, across its phases.
pub struct ClientSession {
    session: u64,
    entropy: [u8; 96],
    keys: Keys,
    client: Option<Client>,
    index: usize,
    fp: Option<FixedPoint>,
    /// The members' total sample count for a weighted mean (0: unweighted).
    total_samples: u64,
    masked: bool,
    answered: bool,
}

impl std::fmt::Debug for ClientSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The entropy and the secrets derived from it stay out of logs.
        f.debug_struct("ClientSession").field("session", &self.session).finish_non_exhaustive()
    }
}

impl ClientSession {
    /// Phase 1: opens the session `msg` names with fresh `entropy` (from [`os_entropy`]);
    /// returns the session and the answer (the public keys).
    pub fn begin(msg: &[u8], entropy: [u8; 96]) -> Result<(Self, Vec<u8>)> {
        let session = session_of_begin(msg)?;
        let keys = Keys::of_entropy(&entropy, session);
        let mut out = header(Kind::Keys, session);
        out.extend(keys.c_pk);
        out.extend(keys.s_pk);
        out.extend(keys.b_commit);
        let s = Self {
            session,
            entropy,
            keys,
            client: None,
            index: 0,
            fp: None,
            total_samples: 0,
            masked: false,
            answered: false,
        };
        Ok((s, out))
    }

    /// The session id.
    pub fn session(&self) -> u64 {
        self.session
    }

    /// The session's Shamir threshold (known from the roster).
    pub fn threshold(&self) -> Result<usize> {
        self.client.as_ref().map(|c| c.threshold).ok_or_else(|| {
            SecAggError::Invalid(format!(
                "session {}: no threshold before the roster",
                self.session
            ))
        })
    }

    /// The encoding the server announced with the shares (phase 3a).
    pub fn encoding(&self) -> Result<FixedPoint> {
        self.fp.ok_or_else(|| {
            SecAggError::Invalid(format!("session {}: no encoding before the shares", self.session))
        })
    }

    /// Phase 2: from the roster, this client's encrypted shares for its neighbours.
    pub fn share(&mut self, msg: &[u8]) -> Result<Vec<u8>> {
        if self.client.is_some() {
            return bad(format!("session {}: a second roster", self.session));
        }
        let mut r = Reader::open(msg, Kind::Roster, self.session)?;
        let (index, threshold, degree) = (r.u16()?, r.u16()?, r.u16()?);
        let kind = match r.u8()? {
            0 => GraphKind::Ring,
            1 => GraphKind::Random,
            k => return bad(format!("session {}: graph kind {k}", self.session)),
        };
        let n = r.count(96)?;
        let mut keys = BTreeMap::new();
        for i in 0..n {
            keys.insert(i, Keys { c_pk: r.key()?, s_pk: r.key()?, b_commit: r.key()? });
        }
        r.end()?;
        // A roster that puts other keys at this client's position would have it share with,
        // and mask against, a party it never agreed with.
        if keys.get(&index) != Some(&self.keys) {
            return bad(format!(
                "session {}: the roster puts other keys at this client's position {index}",
                self.session
            ));
        }
        let graph = kind.graph(n, degree, self.session);
        let mut client = Client::in_graph(index, &graph, threshold, self.session, &self.entropy)?;
        let shares = client.share(&keys)?;
        let mut out = header(Kind::Shares, self.session);
        out.extend(u16_of(shares.len(), "share count")?);
        for s in &shares {
            out.extend(u16_of(s.to, "client")?);
            out.extend(&s.ciphertext);
        }
        self.client = Some(client);
        self.index = index;
        Ok(out)
    }

    /// Phase 3a: receives the encoding and the shares addressed to this client.
    pub fn receive(&mut self, msg: &[u8]) -> Result<()> {
        let session = self.session;
        let Some(client) = self.client.as_mut() else {
            return bad(format!("session {session}: shares before the roster"));
        };
        if self.fp.is_some() {
            return bad(format!("session {session}: a second masking message"));
        }
        let mut r = Reader::open(msg, Kind::Masking, session)?;
        let bits = u32::from(r.u8()?);
        let range = r.f32()?;
        let total_samples = r.u64()?;
        let fp = FixedPoint { bits, range };
        let want = FixedPoint::for_clients(client.n, range)?;
        if fp != want {
            return bad(format!(
                "session {session}: encoding of {bits} bits for range {range} cannot sum {} \
                 clients ({} bits can)",
                client.n, want.bits
            ));
        }
        let count = r.count(2 + CIPHER_LEN)?;
        let mut shares = Vec::with_capacity(count);
        for _ in 0..count {
            let from = r.u16()?;
            shares.push(EncryptedShare {
                from,
                to: self.index,
                ciphertext: r.take(CIPHER_LEN)?.to_vec(),
            });
        }
        r.end()?;
        let expected: BTreeSet<usize> =
            client.neighbours.iter().copied().filter(|&j| j != self.index).collect();
        let got: BTreeSet<usize> = shares.iter().map(|s| s.from).collect();
        if got != expected || got.len() != shares.len() {
            return bad(format!(
                "session {session}: shares from {got:?}, expected one from each of {expected:?}"
            ));
        }
        client.receive(&shares)?;
        self.fp = Some(fp);
        self.total_samples = total_samples;
        Ok(())
    }

    /// This client's weight in the mean for its `num_samples` (1 when the mean is
    /// unweighted), refused outside (0, n]: the honest server's total is at least this
    /// client's own count.
    pub fn weight(&self, num_samples: u64) -> Result<f64> {
        let (Some(client), Some(_)) = (&self.client, self.fp) else {
            return bad(format!("session {}: a weight before the shares", self.session));
        };
        if self.total_samples == 0 {
            return Ok(1.0);
        }
        let w = crate::rule::sample_weight(num_samples, client.n, self.total_samples);
        if !(w > 0.0 && w <= client.n as f64) {
            return bad(format!(
                "session {}: a weight of {w} ({num_samples} of {} samples) is outside (0, {}]",
                self.session, self.total_samples, client.n
            ));
        }
        Ok(w)
    }

    /// Phase 3b: the masked input of `x` (values beyond the encoding's range are clipped).
    pub fn mask(&mut self, x: &[f32]) -> Result<Vec<u8>> {
        let (Some(client), Some(fp)) = (&self.client, self.fp) else {
            return bad(format!("session {}: masking before the shares", self.session));
        };
        if self.masked {
            return bad(format!("session {}: a second masked input", self.session));
        }
        let y = client.masked_input(x, &fp)?;
        let mut out = header(Kind::Masked, self.session);
        out.reserve(8 + 4 * y.len());
        out.extend((y.len() as u64).to_le_bytes());
        for w in y {
            out.extend(w.to_le_bytes());
        }
        self.masked = true;
        Ok(out)
    }

    /// Phase 4: the shares for the survivors `msg` names; once per session, and only after
    /// this client's own masked input.
    pub fn unmask(&mut self, msg: &[u8]) -> Result<Vec<u8>> {
        let session = self.session;
        let Some(client) = &self.client else {
            return bad(format!("session {session}: unmasking before the roster"));
        };
        if self.answered {
            return bad(format!("session {session}: asked to unmask a second time"));
        }
        let mut r = Reader::open(msg, Kind::Survivors, session)?;
        let count = r.count(2)?;
        let mut survivors = Vec::with_capacity(count);
        for _ in 0..count {
            survivors.push(r.u16()?);
        }
        r.end()?;
        if !self.masked || !survivors.contains(&self.index) {
            return bad(format!(
                "session {session}: unmasking for survivors {survivors:?}, which must include \
                 this client ({}) after its masked input",
                self.index
            ));
        }
        if survivors.len() < client.threshold {
            return bad(format!(
                "session {session}: {} survivors, below the threshold {}",
                survivors.len(),
                client.threshold
            ));
        }
        self.answered = true;
        let u = client.unmask(&survivors);
        let mut out = header(Kind::Unmasking, session);
        for shares in [&u.b_shares, &u.s_shares] {
            out.extend(u16_of(shares.len(), "share count")?);
            for (id, s) in shares {
                out.extend(u16_of(*id, "client")?);
                out.extend(s);
            }
        }
        Ok(out)
    }
}

/// The server's side of one session, from the clients' keys on; clients are numbered by
/// their position `0..n` in the roster.
#[derive(Debug)]
pub struct ServerSession {
    session: u64,
    threshold: usize,
    graph: Graph,
    kind: GraphKind,
    fp: FixedPoint,
    keys: BTreeMap<usize, Keys>,
    /// Recipient -> (sender, ciphertext).
    relay: BTreeMap<usize, Vec<(usize, Vec<u8>)>>,
    shared: BTreeSet<usize>,
    /// Each position's sample count for a weighted mean (empty: unweighted).
    samples: Vec<u64>,
}

/// Parses a client's keys answer.
pub fn parse_keys(session: u64, msg: &[u8]) -> Result<Keys> {
    let mut r = Reader::open(msg, Kind::Keys, session)?;
    let k = Keys { c_pk: r.key()?, s_pk: r.key()?, b_commit: r.key()? };
    r.end()?;
    Ok(k)
}

impl ServerSession {
    /// A session over the clients that answered the keys phase (position -> keys), with
    /// `config`'s threshold, degree and range.
    pub fn new(session: u64, config: &SecAggConfig, keys: Vec<Keys>) -> Result<Self> {
        let plan = config.plan(keys.len())?;
        let distinct: BTreeSet<[u8; 32]> = keys.iter().flat_map(|k| [k.c_pk, k.s_pk]).collect();
        if distinct.len() != 2 * keys.len() {
            // A client replaying another's keys would receive shares meant for it.
            return bad(format!("session {session}: two clients advertised the same key"));
        }
        Ok(Self {
            session,
            threshold: plan.threshold,
            graph: plan.graph(keys.len(), session),
            kind: plan.graph,
            fp: plan.fp,
            keys: keys.into_iter().enumerate().collect(),
            relay: BTreeMap::new(),
            shared: BTreeSet::new(),
            samples: Vec::new(),
        })
    }

    /// Clients in the session.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether the session has no clients (never: `new` needs two).
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The Shamir threshold.
    pub fn threshold(&self) -> usize {
        self.threshold
    }

    /// The fixed-point encoding of the session's inputs.
    pub fn encoding(&self) -> FixedPoint {
        self.fp
    }

    /// Weighs the mean by these sample counts (one per position; FedAvg's mean), which every
    /// client learns the total of with its shares.
    pub fn weigh_by_samples(&mut self, samples: Vec<u64>) -> Result<()> {
        let total = samples.iter().try_fold(0u64, |a, &b| a.checked_add(b));
        if samples.len() != self.keys.len() || total.is_none_or(|t| t == 0) {
            return bad(format!(
                "session {}: {} sample counts for {} clients, or none above 0",
                self.session,
                samples.len(),
                self.keys.len()
            ));
        }
        self.samples = samples;
        Ok(())
    }

    /// The weight of each position in `positions`, added up: what the decoded sum is divided
    /// by.
    pub fn total_weight(&self, positions: &[usize]) -> f64 {
        let total: u64 = self.samples.iter().sum();
        positions
            .iter()
            .map(|&p| match self.samples.get(p) {
                Some(&n) => crate::rule::sample_weight(n, self.keys.len(), total),
                None => 1.0,
            })
            .sum()
    }

    /// The shares phase's message to the client at `position`.
    pub fn roster(&self, position: usize) -> Result<Vec<u8>> {
        let mut out = header(Kind::Roster, self.session);
        out.extend(u16_of(position, "position")?);
        out.extend(u16_of(self.threshold, "threshold")?);
        out.extend(u16_of(self.graph.degree(), "degree")?);
        out.push(u8::from(self.kind == GraphKind::Random));
        out.extend(u16_of(self.keys.len(), "client count")?);
        for k in self.keys.values() {
            out.extend(k.c_pk);
            out.extend(k.s_pk);
            out.extend(k.b_commit);
        }
        Ok(out)
    }

    /// Takes the shares of the client at `position`: exactly one for each of its neighbours,
    /// each of the ciphertext's length; anything else is refused and nothing is kept.
    pub fn accept_shares(&mut self, position: usize, msg: &[u8]) -> Result<()> {
        if self.shared.contains(&position) || !self.keys.contains_key(&position) {
            return bad(format!("session {}: unexpected shares from {position}", self.session));
        }
        let mut r = Reader::open(msg, Kind::Shares, self.session)?;
        let count = r.count(2 + CIPHER_LEN)?;
        let mut got = Vec::with_capacity(count);
        for _ in 0..count {
            let to = r.u16()?;
            got.push((to, r.take(CIPHER_LEN)?.to_vec()));
        }
        r.end()?;
        let expected: BTreeSet<usize> =
            self.graph.neighbours(position).into_iter().filter(|&j| j != position).collect();
        let to: BTreeSet<usize> = got.iter().map(|(j, _)| *j).collect();
        if to != expected || to.len() != got.len() {
            return bad(format!(
                "session {}: client {position} sent shares to {to:?}, its neighbours are \
                 {expected:?}",
                self.session
            ));
        }
        for (j, c) in got {
            self.relay.entry(j).or_default().push((position, c));
        }
        self.shared.insert(position);
        Ok(())
    }

    /// Whether every client of the session sent its shares (otherwise the survivors would
    /// mask against a client whose key nobody can rebuild: the session must start again
    /// with those who did).
    pub fn everyone_shared(&self) -> bool {
        self.shared.len() == self.keys.len()
    }

    /// The masked-input phase's message to the client at `position`: the encoding and the
    /// shares addressed to it.
    pub fn masking(&self, position: usize) -> Result<Vec<u8>> {
        let mut out = header(Kind::Masking, self.session);
        out.push(u8::try_from(self.fp.bits).map_err(|_| SecAggError::Invalid("bits".into()))?);
        out.extend(self.fp.range.to_le_bytes());
        out.extend(self.samples.iter().sum::<u64>().to_le_bytes());
        let shares = self.relay.get(&position).map(Vec::as_slice).unwrap_or_default();
        out.extend(u16_of(shares.len(), "share count")?);
        for (from, c) in shares {
            out.extend(u16_of(*from, "client")?);
            out.extend(c);
        }
        Ok(out)
    }

    /// Parses a masked input of exactly `len` values.
    pub fn parse_masked(&self, msg: &[u8], len: usize) -> Result<Vec<u32>> {
        let mut r = Reader::open(msg, Kind::Masked, self.session)?;
        let n = r.u64()?;
        if n != len as u64 || r.bytes.len() != 4 * len {
            return bad(format!(
                "session {}: a masked input of {n} values ({} bytes), the model has {len}",
                self.session,
                r.bytes.len()
            ));
        }
        let y = r.bytes.chunks_exact(4).map(|w| u32::from_le_bytes([w[0], w[1], w[2], w[3]]));
        Ok(y.collect())
    }

    /// The unmasking phase's message: the survivors' positions.
    pub fn survivors(&self, survivors: &[usize]) -> Result<Vec<u8>> {
        let mut out = header(Kind::Survivors, self.session);
        out.extend(u16_of(survivors.len(), "survivor count")?);
        for &s in survivors {
            out.extend(u16_of(s, "client")?);
        }
        Ok(out)
    }

    /// Parses an unmasking answer: b-shares only of `survivors`, s-shares only of the others,
    /// each of a share's length.
    pub fn parse_unmasking(&self, msg: &[u8], survivors: &[usize]) -> Result<Unmasking> {
        let mut r = Reader::open(msg, Kind::Unmasking, self.session)?;
        let mut u = Unmasking::default();
        for (of_survivors, map) in [(true, &mut u.b_shares), (false, &mut u.s_shares)] {
            let count = r.count(2 + SHARE_LEN)?;
            for _ in 0..count {
                let id = r.u16()?;
                let share = r.take(SHARE_LEN)?.to_vec();
                if !self.keys.contains_key(&id) || survivors.contains(&id) != of_survivors {
                    return bad(format!(
                        "session {}: an unmasking share of client {id} that was not asked for",
                        self.session
                    ));
                }
                if map.insert(id, share).is_some() {
                    return bad(format!("session {}: two shares of client {id}", self.session));
                }
            }
        }
        r.end()?;
        Ok(u)
    }

    /// The decoded sum of the survivors' inputs (`masked`: position -> y).
    pub fn aggregate(
        &self,
        masked: &BTreeMap<usize, Vec<u32>>,
        answers: &BTreeMap<usize, Unmasking>,
    ) -> Result<Vec<f64>> {
        Server::in_graph(self.threshold, self.session, self.keys.clone(), self.graph.clone())?
            .aggregate(masked, answers, &self.fp)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn entropy(i: u8) -> [u8; 96] {
        let mut e = [0u8; 96];
        for (k, b) in e.iter_mut().enumerate() {
            *b = i.wrapping_mul(37).wrapping_add(k as u8);
        }
        e
    }

    fn config() -> SecAggConfig {
        SecAggConfig {
            range: 1.0,
            threshold: None,
            degree: Some(2),
            seed: 0,
            graph: GraphKind::Random,
        }
    }

    /// Runs the phases over bytes for `n` clients, `dropped` vanishing after the shares.
    fn run(n: usize, dropped: &[usize]) -> (Vec<f64>, Vec<Vec<f32>>) {
        let session = 77;
        let mut clients = Vec::new();
        let mut keys = Vec::new();
        for i in 0..n {
            let (c, k) = ClientSession::begin(&begin(session), entropy(i as u8)).unwrap();
            keys.push(parse_keys(session, &k).unwrap());
            clients.push(c);
        }
        let mut server = ServerSession::new(session, &config(), keys).unwrap();
        for (i, c) in clients.iter_mut().enumerate() {
            let shares = c.share(&server.roster(i).unwrap()).unwrap();
            server.accept_shares(i, &shares).unwrap();
        }
        assert!(server.everyone_shared());
        let xs: Vec<Vec<f32>> =
            (0..n).map(|i| (0..5).map(|k| (i * 5 + k) as f32 / 40.0 - 0.3).collect()).collect();
        let survivors: Vec<usize> = (0..n).filter(|i| !dropped.contains(i)).collect();
        let mut masked = BTreeMap::new();
        for &i in &survivors {
            clients[i].receive(&server.masking(i).unwrap()).unwrap();
            let y = clients[i].mask(&xs[i]).unwrap();
            masked.insert(i, server.parse_masked(&y, 5).unwrap());
        }
        let ask = server.survivors(&survivors).unwrap();
        let mut answers = BTreeMap::new();
        for &i in &survivors {
            let a = clients[i].unmask(&ask).unwrap();
            answers.insert(i, server.parse_unmasking(&a, &survivors).unwrap());
            // Asked again, with any survivor set, it refuses.
            assert!(clients[i].unmask(&ask).is_err());
        }
        (server.aggregate(&masked, &answers).unwrap(), xs)
    }

    #[test]
    fn the_phases_over_bytes_sum_the_survivors_inputs() {
        for dropped in [vec![], vec![1]] {
            let (sum, xs) = run(4, &dropped);
            let fp = FixedPoint::for_clients(4, 1.0).unwrap();
            for (k, s) in sum.iter().enumerate() {
                let want: f64 =
                    (0..4).filter(|i| !dropped.contains(i)).map(|i| f64::from(xs[i][k])).sum();
                assert!((s - want).abs() <= 4.0 * fp.step_error(), "{s} vs {want}");
            }
        }
    }

    #[test]
    fn messages_of_another_kind_session_or_shape_are_refused() {
        let (mut c, k) = ClientSession::begin(&begin(5), entropy(1)).unwrap();
        assert!(parse_keys(6, &k).unwrap_err().to_string().contains("session 6"));
        assert!(c.share(&k).unwrap_err().to_string().contains("expected a roster"));
        let (_, k2) = ClientSession::begin(&begin(5), entropy(2)).unwrap();
        let keys = vec![parse_keys(5, &k).unwrap(), parse_keys(5, &k2).unwrap()];
        let server = ServerSession::new(5, &config(), keys.clone()).unwrap();
        // The roster naming this client at another position is refused.
        assert!(c.share(&server.roster(1).unwrap()).unwrap_err().to_string().contains("position"));
        // A roster declaring more clients than it carries.
        let mut r = server.roster(0).unwrap();
        r[20] = 200;
        assert!(c.share(&r).unwrap_err().to_string().contains("does not hold"));
        // Masking before the shares, and a replayed key.
        assert!(c.mask(&[0.0]).is_err());
        assert!(ServerSession::new(5, &config(), vec![keys[0], keys[0]]).is_err());
        // A client's shares addressed to someone other than its neighbours.
        let mut server = server;
        let shares = c.share(&server.roster(0).unwrap()).unwrap();
        let mut wrong = shares.clone();
        wrong[15] = 7;
        assert!(server.accept_shares(0, &wrong).unwrap_err().to_string().contains("neighbours"));
        server.accept_shares(0, &shares).unwrap();
        assert!(server.accept_shares(0, &shares).is_err(), "shares accepted twice");
        assert!(!server.everyone_shared());
        // A masked input of the wrong length.
        let y = header(Kind::Masked, 5);
        assert!(server.parse_masked(&y, 3).is_err());
    }

    #[test]
    fn arbitrary_bytes_never_panic() {
        let (mut c, k) = ClientSession::begin(&begin(9), entropy(3)).unwrap();
        let (_, k2) = ClientSession::begin(&begin(9), entropy(4)).unwrap();
        let keys = vec![parse_keys(9, &k).unwrap(), parse_keys(9, &k2).unwrap()];
        let mut server = ServerSession::new(9, &config(), keys).unwrap();
        let mut seed = 12345u64;
        let kinds = [
            Kind::Begin,
            Kind::Keys,
            Kind::Roster,
            Kind::Shares,
            Kind::Masking,
            Kind::Masked,
            Kind::Survivors,
            Kind::Unmasking,
        ];
        for len in 0..600usize {
            let mut msg = header(kinds[len % kinds.len()], 9);
            for _ in 0..len / 2 {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                msg.push((seed >> 33) as u8);
            }
            let _ = server.accept_shares(1, &msg);
            let _ = server.parse_unmasking(&msg, &[0]);
            let _ = server.parse_masked(&msg, 2);
            let _ = c.receive(&msg);
            let _ = c.unmask(&msg);
            let _ = c.share(&msg);
        }
    }
}
