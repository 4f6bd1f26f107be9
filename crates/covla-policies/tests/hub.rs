//! Hub ids resolved through a Hugging Face cache folder built here (the layout
//! `huggingface_hub` writes: `models--{org}--{name}/refs/main`, `snapshots/{commit}/`).
#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use common::*;
use covla_policies::hub::{HubCache, resolve_dir, resolve_file};
use covla_policies::nn::Device;
use covla_policies::pretrained::load_pretrained;
use covla_policies::tabletop::tabletop_tokenizer_json;

const COMMIT: &str = "0123456789abcdef0123456789abcdef01234567";
const OLD: &str = "fedcba9876543210fedcba9876543210fedcba98";

fn snapshot(cache: &Path, repo: &str, commit: &str, files: &[(&str, &[u8])]) -> PathBuf {
    let r = cache.join(format!("models--{}", repo.replace('/', "--")));
    let s = r.join("snapshots").join(commit);
    std::fs::create_dir_all(&s).unwrap();
    std::fs::create_dir_all(r.join("refs")).unwrap();
    std::fs::write(r.join("refs/main"), format!("{COMMIT}\n")).unwrap();
    for (name, bytes) in files {
        std::fs::write(s.join(name), bytes).unwrap();
    }
    s
}

/// A cache with the fixture policy as `lerobot/smolvla_tiny` (its config naming the VLM
/// `org/tiny-vlm`) and the VLM's config and a tokenizer.
fn build_cache(name: &str) -> PathBuf {
    let cache = std::env::temp_dir().join(format!("covla-hub-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&cache);
    let f = fixture();
    let cfg = std::fs::read_to_string(f.join("policy/config.json")).unwrap();
    let cfg = cfg.replace("\"tiny-offline-smolvlm\"", "\"org/tiny-vlm\"");
    assert!(cfg.contains("org/tiny-vlm"));
    let weights = std::fs::read(f.join("policy/model.safetensors")).unwrap();
    let pre = std::fs::read(f.join("processor/policy_preprocessor.json")).unwrap();
    let pre_st = std::fs::read(
        f.join("processor/policy_preprocessor_step_4_normalizer_processor.safetensors"),
    )
    .unwrap();
    let post = std::fs::read(f.join("processor/policy_postprocessor.json")).unwrap();
    let post_st = std::fs::read(
        f.join("processor/policy_postprocessor_step_0_unnormalizer_processor.safetensors"),
    )
    .unwrap();
    snapshot(
        &cache,
        "lerobot/smolvla_tiny",
        COMMIT,
        &[
            ("config.json", cfg.as_bytes()),
            ("model.safetensors", &weights),
            ("policy_preprocessor.json", &pre),
            ("policy_preprocessor_step_4_normalizer_processor.safetensors", &pre_st),
            ("policy_postprocessor.json", &post),
            ("policy_postprocessor_step_0_unnormalizer_processor.safetensors", &post_st),
        ],
    );
    // An older snapshot that refs/main no longer points at.
    snapshot(&cache, "lerobot/smolvla_tiny", OLD, &[("config.json", b"{}")]);
    let vlm = std::fs::read(f.join("vlm_config.json")).unwrap();
    let tok = tabletop_tokenizer_json().unwrap();
    snapshot(
        &cache,
        "org/tiny-vlm",
        COMMIT,
        &[("config.json", &vlm), ("tokenizer.json", tok.as_bytes())],
    );
    cache
}

#[test]
fn policy_and_tokenizer_resolve_through_the_cache() {
    let dir = build_cache("resolve");
    let cache = HubCache::new(&dir);
    let snap = resolve_dir("lerobot/smolvla_tiny", &cache, &["config.json"]).unwrap();
    assert_eq!(snap, dir.join(format!("models--lerobot--smolvla_tiny/snapshots/{COMMIT}")));
    assert_eq!(cache.snapshot("lerobot/smolvla_tiny", OLD).unwrap().file_name().unwrap(), OLD);
    let tok = resolve_file("org/tiny-vlm", &cache, "tokenizer.json").unwrap();
    assert!(tok.ends_with(format!("models--org--tiny-vlm/snapshots/{COMMIT}/tokenizer.json")));
    // A local folder is used as is.
    assert_eq!(resolve_dir(snap.to_str().unwrap(), &cache, &[]).unwrap(), snap);

    let p = load_pretrained("lerobot/smolvla_tiny", &cache, Device::Cpu).unwrap();
    assert_eq!(p.dir, snap);
    assert_eq!(p.tokenizer.max_length(), p.policy.config.tokenizer_max_length);
    assert!(p.processors.is_some());
    // Same weights as the fixture loaded from its folder.
    let direct = policy();
    for (n, v) in direct.store.iter() {
        assert!(p.policy.store.get(n).unwrap().tensor.equal(&v.tensor), "{n}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn saved_tokenizer_step_overrides_the_config() {
    let dir = build_cache("tokstep");
    let cache = HubCache::new(&dir);
    let snap = cache.snapshot("lerobot/smolvla_tiny", "main").unwrap();
    // A full pipeline's tokenizer step (LeRobot's format), naming another tokenizer repo.
    let pre = snap.join("policy_preprocessor.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&pre).unwrap()).unwrap();
    let step = serde_json::json!({"registry_name": "tokenizer_processor", "config": {
        "max_length": 5, "task_key": "task", "padding_side": "right", "padding": "max_length",
        "truncation": true, "tokenizer_name": "org/other-tok"}});
    v["steps"].as_array_mut().unwrap().insert(3, step);
    std::fs::write(&pre, serde_json::to_string(&v).unwrap()).unwrap();
    let err = load_pretrained("lerobot/smolvla_tiny", &cache, Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("org/other-tok"), "{err}");
    let tok = tabletop_tokenizer_json().unwrap();
    snapshot(&dir, "org/other-tok", COMMIT, &[("tokenizer.json", tok.as_bytes())]);
    let p = load_pretrained("lerobot/smolvla_tiny", &cache, Device::Cpu).unwrap();
    assert_eq!(p.tokenizer.max_length(), 5);
    assert_eq!(p.tokenizer.padding(), covla_policies::tokenizer::PadTo::MaxLength);
    assert_eq!(p.tokenizer.encode_tasks(&["put"]).unwrap().ids[0].len(), 5);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_entries_are_reported() {
    let dir = build_cache("missing");
    let cache = HubCache::new(&dir);
    let msg = |r: covla_policies::Result<PathBuf>| r.unwrap_err().to_string();
    assert!(msg(cache.snapshot("lerobot/smolvla_tiny", "v2")).contains("revision `v2`"));
    assert!(msg(cache.snapshot("nobody/nothing", "main")).contains("revision `main`"));
    assert!(
        msg(cache.file("org/tiny-vlm", "main", "model.safetensors"))
            .contains("not in the cached snapshot")
    );
    let marker = dir.join(format!("models--org--tiny-vlm/.no_exist/{COMMIT}"));
    std::fs::create_dir_all(&marker).unwrap();
    std::fs::write(marker.join("tokenizer_config.json"), b"").unwrap();
    assert!(msg(cache.file("org/tiny-vlm", "main", "tokenizer_config.json")).contains(".no_exist"));
    assert!(msg(cache.repo_dir("a/b/c")).contains("org/name"));
    assert!(msg(cache.repo_dir("../x")).contains("org/name"));
    let _ = std::fs::remove_dir_all(&dir);
}
