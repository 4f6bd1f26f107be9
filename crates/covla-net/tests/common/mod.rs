//! Test PKI and server setup shared by the integration tests.
#![allow(clippy::unwrap_used, dead_code)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use covla_net::{ClientCredential, RegistryFile, ServerSecurity, TokenRegistry, issue_credential};

/// A throwaway CA and a server certificate for localhost / 127.0.0.1, made per test.
pub struct Pki {
    pub dir: PathBuf,
    pub ca_path: PathBuf,
    pub security: ServerSecurity,
}

impl Drop for Pki {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

static COUNTER: AtomicUsize = AtomicUsize::new(0);

pub fn temp_dir(tag: &str) -> PathBuf {
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("covla-net-{tag}-{}-{n}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn pki() -> Pki {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    let ca_key = KeyPair::generate().unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(DnType::CommonName, "covla test CA");
    let ca_cert = ca_params.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca_params, ca_key);
    let key = KeyPair::generate().unwrap();
    let params =
        CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()]).unwrap();
    let cert = params.signed_by(&key, &issuer).unwrap();
    let dir = temp_dir("pki");
    let ca_path = dir.join("ca.pem");
    std::fs::write(&ca_path, ca_cert.pem()).unwrap();
    let security = ServerSecurity::Tls {
        cert_pem: cert.pem().into_bytes(),
        key_pem: key.serialize_pem().into_bytes(),
        client_ca_pem: None,
    };
    Pki { dir, ca_path, security }
}

/// `n` credentials `site-0..` and the registry that accepts them.
pub fn credentials(n: usize, ca: Option<&Path>) -> (Vec<ClientCredential>, TokenRegistry) {
    let mut creds = Vec::new();
    let mut file = RegistryFile::default();
    for i in 0..n {
        let (c, e) =
            issue_credential(&format!("site-{i}"), "unset", ca.map(Path::to_path_buf)).unwrap();
        creds.push(c);
        file.clients.push(e);
    }
    (creds, TokenRegistry::new(&file).unwrap())
}

/// Deterministic bytes that compress poorly, different per seed.
pub fn pseudo_random(len: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}
