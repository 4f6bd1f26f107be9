//! Regeneration of `src/gen/` from `proto/` with protox, so no system `protoc` is ever needed.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

/// The `.proto` files that make up covla's protocol, relative to `proto/`.
pub const PROTO_FILES: [&str; 2] = ["federation.proto", "policy.proto"];

/// Name of the file in `src/gen/` that records the SHA-256 of the protos the code came from.
pub const PROTO_DIGEST_FILE: &str = "PROTO_SHA256";

/// Errors of code generation.
#[derive(Debug, thiserror::Error)]
pub enum CodegenError {
    /// protox could not parse or resolve the protos.
    #[error("compiling {dir}: {message}")]
    Compile {
        /// The proto directory.
        dir: PathBuf,
        /// protox's diagnostic.
        message: String,
    },
    /// Reading protos or writing generated code failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// Where the crate's protos live.
pub fn proto_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("proto")
}

/// Where the committed generated code lives.
pub fn gen_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src").join("gen")
}

/// SHA-256 (hex) over the protos, in `PROTO_FILES` order, each prefixed by its name and length
/// so that moving text between files changes the digest.
pub fn proto_digest(dir: &Path) -> Result<String, CodegenError> {
    let mut hasher = Sha256::new();
    for name in PROTO_FILES {
        let path = dir.join(name);
        let text = std::fs::read(&path).map_err(|source| CodegenError::Io { path, source })?;
        hasher.update(name.as_bytes());
        hasher.update((text.len() as u64).to_le_bytes());
        hasher.update(&text);
    }
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Compiles the protos in `proto_dir` and writes Rust (messages, tonic client and server) and
/// the proto digest into `out_dir`.
pub fn generate(proto_dir: &Path, out_dir: &Path) -> Result<(), CodegenError> {
    let fds = protox::compile(PROTO_FILES, [proto_dir]).map_err(|e| CodegenError::Compile {
        dir: proto_dir.to_path_buf(),
        message: e.to_string(),
    })?;
    std::fs::create_dir_all(out_dir)
        .map_err(|source| CodegenError::Io { path: out_dir.to_path_buf(), source })?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .build_transport(false)
        // Payload chunks are slices of one shared buffer: `Bytes` avoids a copy per chunk.
        .bytes(".covla")
        .out_dir(out_dir)
        .compile_fds(fds)
        .map_err(|source| CodegenError::Io { path: out_dir.to_path_buf(), source })?;
    let digest = proto_digest(proto_dir)?;
    let path = out_dir.join(PROTO_DIGEST_FILE);
    std::fs::write(&path, format!("{digest}\n")).map_err(|source| CodegenError::Io { path, source })
}
