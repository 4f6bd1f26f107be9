//! Helpers shared by the deployment tests: throwaway TLS certificates, `covla` child processes
//! whose output is kept for assertions, and safetensors comparisons.
// Each test binary uses its own subset of these helpers.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use covla_net::ClientCredential;

/// A fresh, empty folder under the system's temporary folder, removed when the test passes
/// (a deployment test writes hundreds of MB there) and kept, with its path printed, when it
/// fails.
pub fn tempdir(tag: &str) -> TempDir {
    let dir = std::env::temp_dir().join(format!("covla-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    TempDir(dir)
}

/// See [`tempdir`].
pub struct TempDir(PathBuf);

impl TempDir {
    /// The path, no longer removed on drop (for a fixture that outlives one test).
    pub fn keep(mut self) -> PathBuf {
        std::mem::take(&mut self.0)
    }
}

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if self.0.as_os_str().is_empty() {
            return;
        }
        if std::thread::panicking() {
            println!("kept for inspection: {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// Runs `covla ARGS` to completion.
pub fn covla(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_covla")).args(args).output().unwrap()
}

/// The path as a `&str`.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A running `covla` process, killed however the test ends; its stdout and stderr lines are
/// echoed (prefixed with its name) and kept.
pub struct Proc {
    child: Child,
    name: String,
    lines: Arc<Mutex<Vec<String>>>,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn pump(name: String, stream: impl Read + Send + 'static, lines: Arc<Mutex<Vec<String>>>) {
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            println!("{name}: {line}");
            lines.lock().unwrap().push(line);
        }
    });
}

impl Proc {
    /// Starts `covla ARGS`.
    pub fn spawn(name: &str, args: &[&str]) -> Self {
        let mut command = Command::new(env!("CARGO_BIN_EXE_covla"));
        command.args(args);
        Self::spawn_command(name, command)
    }

    /// Starts `command` (a shell around covla, say), its output kept like [`Self::spawn`]'s.
    pub fn spawn_command(name: &str, mut command: Command) -> Self {
        let mut child = command.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        let lines = Arc::new(Mutex::new(Vec::new()));
        pump(name.to_owned(), child.stdout.take().unwrap(), lines.clone());
        pump(name.to_owned(), child.stderr.take().unwrap(), lines.clone());
        Self { child, name: name.to_owned(), lines }
    }

    /// The process's peak resident memory so far (VmHWM, KiB; Linux), while it runs.
    pub fn peak_rss_kib(&self) -> Option<u64> {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).ok()?;
        let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
        line.split_whitespace().nth(1)?.parse().ok()
    }

    /// Whether the process has not exited yet.
    pub fn running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Waits for the process to exit (at most `limit`); its success.
    pub fn wait_for(&mut self, limit: Duration) -> bool {
        let until = Instant::now() + limit;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                // Let the pumps drain what is left in the pipes.
                std::thread::sleep(Duration::from_millis(200));
                return status.success();
            }
            assert!(Instant::now() < until, "{} did not exit within {limit:?}", self.name);
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Waits for an output line containing `needle` (at most `limit`); returns it.
    pub fn wait_line(&mut self, needle: &str, limit: Duration) -> String {
        let until = Instant::now() + limit;
        loop {
            if let Some(l) = self.lines.lock().unwrap().iter().find(|l| l.contains(needle)) {
                return l.clone();
            }
            if let Some(status) = self.child.try_wait().unwrap() {
                panic!("{} exited ({status}) before printing {needle:?}", self.name);
            }
            assert!(Instant::now() < until, "{} printed no {needle:?} within {limit:?}", self.name);
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Whether some output line so far contains `needle`.
    pub fn printed(&self, needle: &str) -> bool {
        self.lines.lock().unwrap().iter().any(|l| l.contains(needle))
    }

    /// Everything printed so far.
    pub fn output(&self) -> String {
        self.lines.lock().unwrap().join("\n")
    }

    /// SIGKILL (what `Child::kill` sends on Unix), then reaps it.
    pub fn kill(&mut self) {
        self.child.kill().unwrap();
        let _ = self.child.wait();
    }
}

/// Starts `covla server ARGS` and waits for its "listening on ADDR" line; returns the port.
pub fn start_server(args: &[&str]) -> (Proc, u16) {
    let mut full = vec!["server"];
    full.extend_from_slice(args);
    let mut p = Proc::spawn("server", &full);
    let line = p.wait_line("covla server: listening on ", Duration::from_secs(300));
    let addr = line.split("listening on ").nth(1).unwrap();
    let port = addr.trim().rsplit(':').next().unwrap().parse().unwrap();
    (p, port)
}

/// Where a loopback TLS deployment's server finds its files.
pub struct ServerFiles<'a> {
    /// The experiment file.
    pub exp: &'a Path,
    /// The server's certificate and key.
    pub cert: &'a Path,
    /// See `cert`.
    pub key: &'a Path,
    /// The credential registry.
    pub registry: &'a Path,
}

/// `covla server` flags for run `run` of `files.exp`, bound to `bind`, writing into `out`,
/// giving the clients `join_timeout_s` to join.
pub fn server_flags<'a>(
    files: &ServerFiles<'a>,
    run: &'a str,
    bind: &'a str,
    out: &'a Path,
    join_timeout_s: &'a str,
) -> Vec<&'a str> {
    vec![
        "--config",
        s(files.exp),
        "--run",
        run,
        "--bind",
        bind,
        "--tls-cert",
        s(files.cert),
        "--tls-key",
        s(files.key),
        "--registry",
        s(files.registry),
        "--out",
        s(out),
        "--join-timeout-s",
        join_timeout_s,
    ]
}

/// A throwaway CA and a server certificate for 127.0.0.1 / localhost: (ca, cert, key) paths.
pub fn pki(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    let ca_key = KeyPair::generate().unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(DnType::CommonName, "covla deploy test CA");
    let ca_cert = ca_params.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca_params, ca_key);
    let key = KeyPair::generate().unwrap();
    let params =
        CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()]).unwrap();
    let cert = params.signed_by(&key, &issuer).unwrap();
    let paths = (dir.join("ca.pem"), dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&paths.0, ca_cert.pem()).unwrap();
    std::fs::write(&paths.1, cert.pem()).unwrap();
    std::fs::write(&paths.2, key.serialize_pem()).unwrap();
    paths
}

/// Every tensor of a safetensors file: name -> (dtype, shape, bytes).
pub fn tensors(path: &Path) -> Vec<(String, String, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, format!("{:?}", v.dtype()), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Asserts that the file holds exactly `want`, bit for bit.
pub fn assert_same_tensors(path: &Path, want: &[(String, String, Vec<usize>, Vec<u8>)]) {
    let got = tensors(path);
    assert_eq!(got.len(), want.len(), "different tensor sets");
    let mut differing = Vec::new();
    for (g, w) in got.iter().zip(want) {
        assert_eq!((&g.0, &g.1, &g.2), (&w.0, &w.1, &w.2), "names, dtypes or shapes differ");
        if g.3 != w.3 {
            differing.push(g.0.clone());
        }
    }
    assert!(
        differing.is_empty(),
        "{}: {} tensors differ from the simulation: {differing:?}",
        path.display(),
        differing.len()
    );
}

/// The experiment file of the deployment tests: the smoke preset on CPU, with `federation`
/// lines added to its `[federation]` table.
pub fn write_experiment(path: &Path, out_dir: &Path, federation: &str) {
    std::fs::write(
        path,
        format!(
            "preset = \"tabletop-smoke\"\nout_dir = {:?}\n\n[eval]\nepisodes_per_task = 0\n\n\
             [runtime]\ndevices = [\"cpu\"]\ncheckpoint_every = 1\n\n\
             [data]\nloader_workers = 0\n\n[federation]\n{federation}\n\n\
             [[runs]]\nstrategy = {{ name = \"co_vla\", rho = 0.01, alpha = 1.8 }}\n",
            s(out_dir)
        ),
    )
    .unwrap();
}

/// Issues credentials `site-0..n` into `dir` (`site-i.issued.toml`) and their registry.
pub fn issue_credentials(dir: &Path, ca: &Path, n: usize) -> PathBuf {
    let reg = dir.join("registry.toml");
    for i in 0..n {
        let out = covla(&[
            "credentials",
            "issue",
            "--client-id",
            &format!("site-{i}"),
            "--server-url",
            "https://127.0.0.1:1",
            "--ca-cert",
            s(ca),
            "--out",
            s(&dir.join(format!("site-{i}.issued.toml"))),
            "--registry",
            s(&reg),
            "--max-samples",
            "100000",
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    reg
}

/// Credential `i` of `dir` pointed at `port` (the issued ones name a placeholder), saved as
/// `<dir>/<tag>-site-i.toml`.
pub fn credential_for_port(dir: &Path, tag: &str, i: usize, port: u16) -> PathBuf {
    let mut c = ClientCredential::load(&dir.join(format!("site-{i}.issued.toml"))).unwrap();
    c.server_url = format!("https://127.0.0.1:{port}");
    let p = dir.join(format!("{tag}-site-{i}.toml"));
    c.save(&p).unwrap();
    p
}

/// The `round` of each line of a metrics.jsonl, with its `participants`.
pub fn participants(metrics: &Path) -> Vec<(u64, f64)> {
    let text = std::fs::read_to_string(metrics).unwrap_or_default();
    // A line being written while this reads it does not parse yet: skipped.
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|v| (v["round"].as_u64().unwrap(), v["participants"].as_f64().unwrap()))
        .collect()
}

/// Issues the token of a caller `sim` of a policy server whose certificate `ca` signed:
/// (credential, registry) paths in `dir`.
pub fn issue_serve_credential(dir: &Path, ca: &Path) -> (PathBuf, PathBuf) {
    let (cred, reg) = (dir.join("sim.toml"), dir.join("registry.toml"));
    let out = covla(&[
        "credentials",
        "issue",
        "--client-id",
        "sim",
        "--server-url",
        "https://127.0.0.1:1",
        "--ca-cert",
        s(ca),
        "--out",
        s(&cred),
        "--registry",
        s(&reg),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    (cred, reg)
}

/// `n` connections to `url` that finish TLS (trusting the CA PEM file `ca`) and the HTTP/2
/// handshake and then send nothing, as a flooding peer with no token would; the ones the
/// server accepted, held open until dropped.
pub fn idle_tls_flood(
    rt: &tokio::runtime::Runtime,
    url: &str,
    ca: &Path,
    n: usize,
) -> Vec<tonic::transport::Channel> {
    let pem = std::fs::read(ca).unwrap();
    rt.block_on(async {
        let tls = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(&pem));
        let mut open = Vec::new();
        for _ in 0..n {
            let ep = tonic::transport::Endpoint::from_shared(url.to_owned())
                .unwrap()
                .tls_config(tls.clone())
                .unwrap()
                .connect_timeout(Duration::from_secs(5));
            if let Ok(ch) = ep.connect().await {
                open.push(ch);
            }
        }
        open
    })
}

/// `covla ARGS` behind a shell that first lowers the descriptor limit to `nofile`.
pub fn covla_with_nofile(nofile: u32, args: &[&str]) -> Command {
    let mut command = Command::new("bash");
    command
        .arg("-c")
        .arg(format!("ulimit -n {nofile} && exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_covla"))
        .args(args);
    command
}
