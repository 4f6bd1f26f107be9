//! `covla credentials`: bearer-token credentials for covla's servers (`covla serve`, the
//! federation). The token goes to the client's file only; the server's registry keeps its hash.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use covla_net::{RegistryFile, TokenRegistry};

/// What a credential records: who, where, and the TLS files (shared by `issue` and `rotate`).
#[derive(clap::Args)]
pub struct CredentialArgs {
    /// The client's id, as the server will log and identify it.
    #[arg(long)]
    client_id: String,
    /// Where the client reaches the server: `https://host:port` (or `http://` on loopback).
    #[arg(long)]
    server_url: String,
    /// PEM of the CA that signed the server certificate, recorded in the credential as given
    /// (a relative path is resolved from where the client runs).
    #[arg(long)]
    ca_cert: Option<PathBuf>,
    /// The client's credential file to write; never overwritten.
    #[arg(long)]
    out: PathBuf,
    /// Mutual TLS: the client's certificate (PEM, signed by the server's `--tls-client-ca`),
    /// recorded in the credential as given.
    #[arg(long, requires = "client_key")]
    client_cert: Option<PathBuf>,
    /// Mutual TLS: the client's private key (PEM).
    #[arg(long, requires = "client_cert")]
    client_key: Option<PathBuf>,
    /// The server's registry file (TOML).
    #[arg(long)]
    registry: PathBuf,
    /// The most training samples (frames) this client may declare when it joins: its
    /// largest weight in a sample-weighted mean (FedAvg's, Co-VLA's with `sample_weighted`).
    /// A sample-weighted deployment refuses clients without one. `rotate` keeps the old cap
    /// unless this is given.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=covla_net::auth::MAX_SAMPLES))]
    max_samples: Option<u64>,
}

/// `covla credentials ...`.
#[derive(clap::Subcommand)]
pub enum Credentials {
    /// Issues a token for a client: writes its credential file (mode 0600) and appends the
    /// token's hash to the server's registry (created if missing) under a new federation slot.
    Issue(CredentialArgs),
    /// Gives a registered client a new token (same id, same federation slot): writes the new
    /// credential file and replaces the hash; a running server takes it within seconds, and
    /// the old token stops working then.
    Rotate(CredentialArgs),
    /// Sets the most training samples a registered client may declare (its token unchanged).
    /// A running server applies it at the client's next Join; a weight already declared in a
    /// run stays fixed for that run.
    Cap {
        /// The client's id.
        #[arg(long)]
        client_id: String,
        /// The cap (see `issue --max-samples`).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..=covla_net::auth::MAX_SAMPLES))]
        max_samples: u64,
        /// The server's registry file (TOML).
        #[arg(long)]
        registry: PathBuf,
    },
    /// Removes a client from the registry: a running server refuses its token within seconds.
    /// Its federation slot is not reused.
    Revoke {
        /// The client's id.
        #[arg(long)]
        client_id: String,
        /// The server's registry file (TOML).
        #[arg(long)]
        registry: PathBuf,
    },
}

/// Runs a `covla credentials` subcommand.
pub fn run(c: &Credentials) -> anyhow::Result<()> {
    match c {
        Credentials::Issue(a) => issue(a, false),
        Credentials::Rotate(a) => issue(a, true),
        Credentials::Cap { client_id, max_samples, registry } => {
            RegistryFile::update_locked(registry, |r| -> anyhow::Result<()> {
                let Some(e) = r.clients.iter_mut().find(|e| e.id == *client_id) else {
                    bail!("client {client_id:?} is not in {}", registry.display());
                };
                e.max_samples = Some(*max_samples);
                Ok(())
            })?;
            println!(
                "{client_id:?} may declare at most {max_samples} samples: registry {}",
                registry.display()
            );
            Ok(())
        }
        Credentials::Revoke { client_id, registry } => {
            let left = RegistryFile::update_locked(registry, |r| -> anyhow::Result<usize> {
                if !r.revoke(client_id) {
                    bail!("client {client_id:?} is not in {}", registry.display());
                }
                Ok(r.clients.len())
            })?;
            println!(
                "revoked {client_id:?}: registry {} ({left} client(s) left)",
                registry.display()
            );
            Ok(())
        }
    }
}

/// Issues a token for a new client, or (`rotate`) a new token for a registered one.
fn issue(a: &CredentialArgs, rotate: bool) -> anyhow::Result<()> {
    let (client_id, server_url) = (a.client_id.as_str(), a.server_url.as_str());
    let (ca_cert, out, registry_path) =
        (a.ca_cert.as_deref(), a.out.as_path(), a.registry.as_path());
    // Checked early for a clear message; the final link below is what makes it race-free.
    if out.exists() {
        bail!("{} exists; refusing to overwrite a credential", out.display());
    }
    if server_url.starts_with("https://") {
        if ca_cert.is_none() {
            bail!("--server-url {server_url}: https needs --ca-cert (system roots are not used)");
        }
    } else if !server_url.starts_with("http://") {
        bail!("--server-url {server_url}: expected https://host:port (or http:// on loopback)");
    }
    // Under the registry's lock, so that concurrent issues queue instead of dropping entries.
    let mut wrote_secret = false;
    let result = RegistryFile::update_locked(registry_path, |registry| -> anyhow::Result<usize> {
        let known = registry.clients.iter().any(|e| e.id == client_id);
        if known && !rotate {
            bail!("client {client_id:?} is already in {}", registry_path.display());
        }
        if !known && rotate {
            bail!("client {client_id:?} is not in {}", registry_path.display());
        }
        let (mut credential, entry) =
            covla_net::issue_credential(client_id, server_url, ca_cert.map(Path::to_path_buf))?;
        credential.client_cert.clone_from(&a.client_cert);
        credential.client_key.clone_from(&a.client_key);
        if rotate {
            registry.rotate(client_id, entry.token_sha256);
            if let Some(cap) = a.max_samples
                && let Some(e) = registry.clients.iter_mut().find(|e| e.id == client_id)
            {
                e.max_samples = Some(cap);
            }
        } else {
            registry.add(covla_net::RegistryEntry { max_samples: a.max_samples, ..entry });
        }
        // The whole registry must still be one the server accepts.
        TokenRegistry::new(registry).with_context(|| format!("{}", registry_path.display()))?;
        let text = toml::to_string(&credential).context("serialising the credential")?;
        write_secret_new(out, text.as_bytes())?;
        wrote_secret = true;
        Ok(registry.clients.len())
    });
    let count = match result {
        Ok(n) => n,
        Err(e) => {
            // A credential the server will never accept is worse than none.
            if wrote_secret {
                let _ = std::fs::remove_file(out);
            }
            return Err(e);
        }
    };
    println!(
        "{} a token for {client_id:?}: credential {} (keep it secret), registry {} ({} client(s))",
        if rotate { "rotated" } else { "issued" },
        out.display(),
        registry_path.display(),
        count
    );
    Ok(())
}

/// Writes a new file readable by its owner only: a 0600 temporary sibling, then a hard link
/// to `path`, which fails if `path` exists (so nothing is overwritten, nor seen half-written).
fn write_secret_new(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut options = std::fs::OpenOptions::new();
        options.write(true).create_new(true);
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
        let mut file = options.open(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        file.write_all(bytes).with_context(|| format!("writing {}", tmp.display()))?;
        file.sync_all().with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::hard_link(&tmp, path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                anyhow::anyhow!("{} exists; refusing to overwrite a credential", path.display())
            } else {
                anyhow::Error::new(e).context(format!("creating {}", path.display()))
            }
        })
    })();
    let _ = std::fs::remove_file(&tmp);
    result
}
