//! `covla serve`: a trained policy folder behind covla-net's policy service, for a simulator
//! (LIBERO in Python) or a robot loop. See docs/serving.md.

use std::collections::HashMap;
use std::io::Write;
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use anyhow::{Context, bail};
use covla_net::{
    ActionProvider, Actions, DEFAULT_POLICY_MESSAGE_BYTES, ImageSpec, Observation,
    PolicyDescription, ProviderError, ServerOptions, TokenRegistry,
};
use covla_policies::PolicyError;
use covla_policies::nn::Device;
use covla_policies::runner::{PolicyRunner, RawImage, RawQuery};

/// Sessions kept at once; a Reset beyond this reuses the least recently used session's slot,
/// so a client that never reuses session names cannot grow the server without bound.
pub const MAX_SESSIONS: usize = 1024;

/// Sessions one caller (token) may hold: a caller past it reuses its own least recently used
/// session, and when the server is full a new session takes one from the caller holding the
/// most, so no caller's Resets can evict another's episodes while it holds no more than this.
pub const MAX_SESSIONS_PER_CALLER: usize = 64;

/// Longest session name, so that [`MAX_SESSIONS`] names stay small.
pub const MAX_SESSION_NAME_BYTES: usize = 256;

/// `covla serve`.
#[derive(clap::Args)]
pub struct Args {
    /// Policy folder (as written by training: `config.json`, `model.safetensors`, processors).
    #[arg(long)]
    policy: PathBuf,
    /// TCP port (0 picks a free one; the address is printed).
    #[arg(long)]
    port: u16,
    /// Address to listen on; the default keeps the server on this machine.
    #[arg(long, default_value = "127.0.0.1")]
    bind: IpAddr,
    #[command(flatten)]
    tls: crate::util::TlsArgs,
    /// Registry of accepted tokens (TOML, from `covla credentials issue`).
    #[arg(long)]
    registry: PathBuf,
    /// Device of the model: `cpu`, `cuda` or `cuda:N`.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Largest request or reply the transport accepts, in bytes.
    #[arg(long, default_value_t = DEFAULT_POLICY_MESSAGE_BYTES)]
    max_message_bytes: usize,
}

/// Loads the policy and serves it until the process is stopped (there is nothing to flush:
/// the server keeps no state worth saving, so SIGINT/SIGTERM simply end it).
pub fn run(args: &Args) -> anyhow::Result<()> {
    let device = Device::parse(&args.device)
        .with_context(|| format!("--device {:?}: expected cpu, cuda or cuda:N", args.device))?;
    let security = args.tls.security(args.bind)?;
    // Re-read while serving: `covla credentials revoke/rotate` act without a restart.
    let registry = TokenRegistry::watch(&args.registry, covla_net::auth::REGISTRY_RELOAD)
        .with_context(|| format!("registry {}", args.registry.display()))?;
    let n_clients = registry.len();
    if registry.is_empty() {
        bail!(
            "registry {} lists no client: nobody could call; add one with `covla credentials issue`",
            args.registry.display()
        );
    }
    let loaded = covla_policies::vla::load_policy_dir(&args.policy, device)
        .with_context(|| format!("loading policy {}", args.policy.display()))?;
    let mut policy = PolicyRunner::new(loaded.policy, loaded.tokenizer)?.with_steps(loaded.steps);
    if let Some(p) = loaded.processors {
        policy = policy.with_processors(p);
    }
    let name = args
        .policy
        .file_name()
        .map_or_else(|| "policy".to_owned(), |n| n.to_string_lossy().to_string());
    let provider = Arc::new(Served::new(policy, &name)?);
    let info = provider.info();
    let options = ServerOptions::new(SocketAddr::new(args.bind, args.port), security);
    // Two workers are plenty: inference runs one request at a time on a blocking thread.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async {
        let server =
            covla_net::serve_policy(&options, registry, provider, args.max_message_bytes).await?;
        let images: Vec<String> = info
            .images
            .iter()
            .map(|s| format!("{} {}x{}x{}", s.key, s.height, s.width, s.channels))
            .collect();
        // The first line is what scripts (and the test) wait for; keep its shape.
        println!("covla serve: listening on {}", server.local_addr());
        println!(
            "  policy {} ({}): images [{}], state {}, action {}, chunk {}, execute {}; {} client(s)",
            info.name,
            args.device,
            images.join(", "),
            info.state_dim,
            info.action_dim,
            info.chunk_size,
            info.n_action_steps,
            n_clients
        );
        std::io::stdout().flush().context("writing to stdout")?;
        // Serve until killed; `server` stays alive (dropping it would stop the service).
        std::future::pending::<()>().await;
        drop(server);
        Ok(())
    })
}

/// The served policy: one model, many sessions, each on its own noise slot.
///
/// Requests are served one at a time: libtorch modules are not safe to share across threads
/// through `&`, and one CPU or GPU forward at a time is what the hardware runs best anyway.
struct Served {
    info: PolicyDescription,
    state: Mutex<State>,
}

struct State {
    policy: PolicyRunner,
    sessions: Sessions,
}

/// Session key -> noise slot, with per-caller quotas and least-recently-used reuse.
#[derive(Default)]
struct Sessions {
    /// Session key -> (slot, last use); slots are dense, `0..map.len()`.
    map: HashMap<String, (usize, u64)>,
    clock: u64,
}

impl Sessions {
    /// Sessions of `owner`.
    fn owned_by(&self, owner: &str) -> usize {
        self.map.keys().filter(|k| covla_net::session_owner(k) == owner).count()
    }

    /// The slot of session `key` (a provider key, see `covla_net::session_owner`), made or
    /// reused: a new session takes a fresh slot while the server and its caller have room;
    /// else its caller's own least recently used one when the caller is at its quota; else
    /// (the server full) the least recently used of whichever caller holds the most.
    fn reset(&mut self, key: &str) -> Option<usize> {
        self.clock += 1;
        let now = self.clock;
        if let Some(entry) = self.map.get_mut(key) {
            entry.1 = now;
            return Some(entry.0);
        }
        let owner = covla_net::session_owner(key);
        let mine = self.owned_by(owner);
        if self.map.len() < MAX_SESSIONS && mine < MAX_SESSIONS_PER_CALLER {
            let slot = self.map.len();
            self.map.insert(key.to_owned(), (slot, now));
            return Some(slot);
        }
        let victim = if mine >= MAX_SESSIONS_PER_CALLER {
            owner.to_owned()
        } else {
            let mut counts: HashMap<&str, usize> = HashMap::new();
            for k in self.map.keys() {
                *counts.entry(covla_net::session_owner(k)).or_default() += 1;
            }
            // Ties go to the name, so the choice does not depend on the map's order.
            counts.into_iter().max_by_key(|(o, n)| (*n, *o)).map(|(o, _)| o.to_owned())?
        };
        let (old, slot) = self
            .map
            .iter()
            .filter(|(k, _)| covla_net::session_owner(k) == victim)
            .min_by_key(|(_, (_, used))| *used)
            .map(|(k, (slot, _))| (k.clone(), *slot))?;
        self.map.remove(&old);
        self.map.insert(key.to_owned(), (slot, now));
        Some(slot)
    }

    /// The slot of a known session, marked as used now.
    fn touch(&mut self, key: &str) -> Option<usize> {
        self.clock += 1;
        let entry = self.map.get_mut(key)?;
        entry.1 = self.clock;
        Some(entry.0)
    }
}

impl Served {
    fn new(policy: PolicyRunner, name: &str) -> anyhow::Result<Self> {
        let info = describe(&policy, name)?;
        Ok(Self { info, state: Mutex::new(State { policy, sessions: Sessions::default() }) })
    }

    fn lock(&self) -> Result<std::sync::MutexGuard<'_, State>, ProviderError> {
        // A panic inside libtorch while holding the lock leaves the model in an unknown state:
        // refuse further work rather than serve from it.
        self.state.lock().map_err(|_| {
            ProviderError::Failed("the policy failed earlier (panicked); restart the server".into())
        })
    }
}

/// The service description from the policy's config: every camera with its HWC shape, the
/// state and action widths, the chunk and the actions returned per call.
fn describe(policy: &PolicyRunner, name: &str) -> anyhow::Result<PolicyDescription> {
    let p = &policy.policy;
    let mut images = Vec::new();
    for key in p.image_features() {
        let shape = p.input_features().get(&key).map(|f| f.shape.clone()).unwrap_or_default();
        let [c, h, w] = shape[..] else {
            bail!("policy camera {key}: shape {shape:?} is not [channels, height, width]");
        };
        if c != 3 {
            bail!("policy camera {key}: {c} channels; only RGB (3) is served");
        }
        let dim = |d: usize| u32::try_from(d).with_context(|| format!("camera {key}: size {d}"));
        let (height, width) = (dim(h)?, dim(w)?);
        images.push(ImageSpec { key, height, width, channels: 3 });
    }
    let chunk = u32::try_from(p.chunk_size()).context("chunk_size")?;
    let steps = u32::try_from(p.n_action_steps()).context("n_action_steps")?.min(chunk);
    Ok(PolicyDescription {
        name: name.to_owned(),
        images,
        state_dim: u32::try_from(policy.state_dim())?,
        action_dim: u32::try_from(policy.action_dim())?,
        chunk_size: chunk,
        n_action_steps: steps,
    })
}

fn provider_error(e: PolicyError) -> ProviderError {
    match e {
        PolicyError::Input(m) => ProviderError::Invalid(m),
        other => ProviderError::Failed(other.to_string()),
    }
}

impl ActionProvider for Served {
    fn info(&self) -> PolicyDescription {
        self.info.clone()
    }

    fn reset(&self, session: &str, seed: u64) -> Result<(), ProviderError> {
        if session.len() > MAX_SESSION_NAME_BYTES {
            return Err(ProviderError::Invalid(format!(
                "session name has {} bytes, at most {MAX_SESSION_NAME_BYTES} are kept",
                session.len()
            )));
        }
        let mut state = self.lock()?;
        let slot = state
            .sessions
            .reset(session)
            .ok_or_else(|| ProviderError::Failed("no session to reuse".into()))?;
        state.policy.reset_slot(slot, seed);
        Ok(())
    }

    fn infer(&self, observation: Observation) -> Result<Actions, ProviderError> {
        let mut state = self.lock()?;
        let state = &mut *state;
        let Some(slot) = state.sessions.touch(&observation.session) else {
            return Err(ProviderError::Invalid(format!(
                "session {:?} is unknown: call Reset first (a caller keeps at most \
                 {MAX_SESSIONS_PER_CALLER} sessions, least recently used forgotten first)",
                observation.session
            )));
        };
        let images: Vec<RawImage<'_>> = observation
            .images
            .iter()
            .map(|i| RawImage { key: &i.key, height: i.shape[0], width: i.shape[1], data: &i.data })
            .collect();
        let query = RawQuery {
            slot,
            images: &images,
            state: &observation.state,
            instruction: &observation.instruction,
        };
        let chunk = state.policy.infer_raw(&query).map_err(provider_error)?;
        let steps = u32::try_from(chunk.len())
            .map_err(|_| ProviderError::Failed(format!("{} actions", chunk.len())))?;
        Ok(Actions { actions: chunk.concat(), steps, action_dim: self.info.action_dim })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(who: &str, name: &str) -> String {
        format!("{}:{who}/{name}", who.len())
    }

    /// One caller's Resets, however many, evict only its own sessions; when the server is
    /// full, a newcomer takes from the caller holding the most. Before, every caller shared
    /// one LRU, so a loop of Resets under fresh names evicted everyone else's episodes.
    #[test]
    fn a_callers_resets_never_evict_another_callers_sessions() {
        assert_eq!(covla_net::session_owner(&key("a:b/c", "x/y")), "a:b/c");
        let mut t = Sessions::default();
        let victim = t.reset(&key("robot", "ep")).unwrap();
        for i in 0..10 * MAX_SESSIONS {
            t.reset(&key("flood", &format!("s{i}"))).unwrap();
        }
        assert_eq!(t.touch(&key("robot", "ep")), Some(victim), "the flood evicted the robot");
        assert_eq!(t.owned_by("flood"), MAX_SESSIONS_PER_CALLER);
        assert!(t.touch(&key("flood", "s0")).is_none(), "the flood's oldest must go first");
        // Fill the server with callers at their quota; a newcomer then takes from the
        // largest holder, never from a caller with fewer sessions.
        let mut t = Sessions::default();
        for c in 0..MAX_SESSIONS / MAX_SESSIONS_PER_CALLER {
            for i in 0..MAX_SESSIONS_PER_CALLER {
                t.reset(&key(&format!("c{c:02}"), &format!("{i}"))).unwrap();
            }
        }
        assert_eq!(t.map.len(), MAX_SESSIONS);
        let slot = t.reset(&key("new", "0")).unwrap();
        assert!(slot < MAX_SESSIONS);
        assert_eq!(t.map.len(), MAX_SESSIONS);
        assert_eq!(t.owned_by("new"), 1);
    }
}
