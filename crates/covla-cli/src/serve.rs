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
    /// Session name -> (slot, last use); slots are dense, `0..sessions.len()`.
    sessions: HashMap<String, (usize, u64)>,
    clock: u64,
}

impl Served {
    fn new(policy: PolicyRunner, name: &str) -> anyhow::Result<Self> {
        let info = describe(&policy, name)?;
        Ok(Self { info, state: Mutex::new(State { policy, sessions: HashMap::new(), clock: 0 }) })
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
        let state = &mut *state;
        state.clock += 1;
        let now = state.clock;
        let slot = if let Some(entry) = state.sessions.get_mut(session) {
            entry.1 = now;
            entry.0
        } else if state.sessions.len() < MAX_SESSIONS {
            let slot = state.sessions.len();
            state.sessions.insert(session.to_owned(), (slot, now));
            slot
        } else {
            let oldest = state
                .sessions
                .iter()
                .min_by_key(|(_, (_, used))| *used)
                .map(|(name, (slot, _))| (name.clone(), *slot));
            let Some((old, slot)) = oldest else {
                return Err(ProviderError::Failed("no session to reuse".into()));
            };
            state.sessions.remove(&old);
            state.sessions.insert(session.to_owned(), (slot, now));
            slot
        };
        state.policy.reset_slot(slot, seed);
        Ok(())
    }

    fn infer(&self, observation: Observation) -> Result<Actions, ProviderError> {
        let mut state = self.lock()?;
        let state = &mut *state;
        state.clock += 1;
        let Some(entry) = state.sessions.get_mut(&observation.session) else {
            return Err(ProviderError::Invalid(format!(
                "session {:?} is unknown: call Reset first (sessions beyond {MAX_SESSIONS} \
                 are forgotten, least recently used first)",
                observation.session
            )));
        };
        entry.1 = state.clock;
        let slot = entry.0;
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
