use std::path::Path;

/// Writes `bytes` to `path` through a temporary file and a rename, so readers never see half.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    Ok(covla_policies::write_atomic(path, bytes)?)
}

/// The transport-security flags of `covla serve` and `covla server`.
#[derive(clap::Args)]
pub struct TlsArgs {
    /// Server certificate chain, PEM (with `--tls-key`).
    #[arg(long, requires = "tls_key", conflicts_with = "plaintext_loopback")]
    pub tls_cert: Option<std::path::PathBuf>,
    /// Server private key, PEM (with `--tls-cert`).
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<std::path::PathBuf>,
    /// Unencrypted HTTP/2 instead of TLS; refused unless the bind address is loopback.
    #[arg(long)]
    pub plaintext_loopback: bool,
    /// Mutual TLS: callers must also present a certificate signed by this CA (PEM), besides
    /// their bearer token.
    #[arg(long, requires = "tls_cert")]
    pub tls_client_ca: Option<std::path::PathBuf>,
}

impl TlsArgs {
    /// The security a server bound to `bind` runs with. Plain text on a non-loopback address
    /// is refused here, before any slow start-up work (covla-net refuses it too).
    pub fn security(&self, bind: std::net::IpAddr) -> anyhow::Result<covla_net::ServerSecurity> {
        Ok(match (&self.tls_cert, &self.tls_key, self.plaintext_loopback) {
            (Some(cert), Some(key), false) => {
                covla_net::ServerSecurity::tls_from_files(cert, key, self.tls_client_ca.as_deref())?
            }
            (None, None, true) if !bind.is_loopback() => {
                anyhow::bail!("--plaintext-loopback needs a loopback bind address, not {bind}")
            }
            (None, None, true) => covla_net::ServerSecurity::PlaintextLoopbackOnly,
            _ => anyhow::bail!("give either --tls-cert and --tls-key, or --plaintext-loopback"),
        })
    }
}

/// Model flags every training command shares; they override the experiment file's `[model]`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ModelArgs {
    /// Start from this SmolVLA policy folder or hub id in the Hugging Face cache
    /// (`lerobot/smolvla_base`; `model.init`).
    #[arg(long)]
    pub init: Option<std::path::PathBuf>,
    /// Map a dataset camera onto the policy's: `DATASET_KEY=POLICY_KEY` (repeatable;
    /// `model.rename_map`).
    #[arg(long = "rename", value_name = "FROM=TO")]
    pub rename: Vec<String>,
}

impl ModelArgs {
    /// Applies the flags to `cfg`.
    pub fn apply(&self, cfg: &mut covla_runtime::ExperimentConfig) -> anyhow::Result<()> {
        if let Some(i) = &self.init {
            cfg.model.init = Some(i.clone());
        }
        for r in &self.rename {
            let (from, to) =
                r.split_once('=').filter(|(a, b)| !a.is_empty() && !b.is_empty()).ok_or_else(
                    || anyhow::anyhow!("--rename {r:?}: expected DATASET_KEY=POLICY_KEY"),
                )?;
            cfg.model.rename_map.insert(from.to_owned(), to.to_owned());
        }
        Ok(())
    }
}
