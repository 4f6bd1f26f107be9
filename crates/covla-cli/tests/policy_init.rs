//! `covla policy init` as a user runs it: a LIBERO-shaped random policy of smolvla_base's
//! architecture (every width, one layer per tower), opened by `covla policy info` with no
//! extra flags and served by `covla serve` with every shape taken from the folder; and a folder
//! `covla simulate` wrote, opened the same way.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{covla, s, tempdir};
use covla_net::proto::policy::{Image, InferRequest};
use covla_net::{ClientCredential, DEFAULT_POLICY_MESSAGE_BYTES, PolicyClient};

fn ok(out: &std::process::Output) -> String {
    assert!(
        out.status.success(),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn info_json(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&ok(&covla(&["policy", "info", s(dir), "--json"]))).unwrap()
}

#[test]
fn a_libero_shaped_smolvla_base_folder_is_written_opened_and_served() {
    let dir = tempdir("policy-init");
    let policy = dir.join("libero-policy");
    let printed = ok(&covla(&[
        "policy",
        "init",
        "--like",
        "smolvla_base",
        "--layers",
        "1",
        "--features",
        "libero",
        "--out",
        s(&policy),
    ]));
    assert!(printed.contains("parameters"), "{printed}");
    // Refused over an existing folder without --force.
    let again = covla(&["policy", "init", "--layers", "1", "--out", s(&policy)]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));

    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(policy.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(cfg["type"], "smolvla");
    assert_eq!(
        cfg["input_features"]["observation.images.image"]["shape"],
        serde_json::json!([3, 256, 256])
    );
    assert_eq!(cfg["input_features"]["observation.state"]["shape"], serde_json::json!([8]));
    assert_eq!(cfg["output_features"]["action"]["shape"], serde_json::json!([7]));
    let vlm_name = cfg["vlm_model_name"].as_str().unwrap();
    assert!(std::path::Path::new(vlm_name).join("config.json").is_file(), "{vlm_name}");
    for f in ["tokenizer.json", "tokenizer_config.json"] {
        assert!(policy.join("vlm").join(f).is_file(), "{f}");
    }

    // `covla policy info` opens it with no flags; its counts are the printed ones.
    let info = info_json(&policy);
    let total = info["base_total"].as_u64().unwrap_or_else(|| panic!("{info}"));
    assert!(printed.contains(&format!("({total} parameters")), "{printed} vs {info}");

    // `covla serve` takes cameras, state and action from the folder.
    let (ca, cert, key) = common::pki(&dir);
    let (cred_path, reg) = common::issue_serve_credential(&dir, &ca);
    let mut server = common::Proc::spawn(
        "serve",
        &[
            "serve",
            "--policy",
            s(&policy),
            "--port",
            "0",
            "--tls-cert",
            s(&cert),
            "--tls-key",
            s(&key),
            "--registry",
            s(&reg),
        ],
    );
    let line = server.wait_line("covla serve: listening on ", std::time::Duration::from_secs(300));
    let port: u16 = line.trim().rsplit(':').next().unwrap().parse().unwrap();
    let mut cred = ClientCredential::load(&cred_path).unwrap();
    cred.server_url = format!("https://127.0.0.1:{port}");
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let mut client = PolicyClient::connect(&cred, DEFAULT_POLICY_MESSAGE_BYTES).await.unwrap();
        let d = client.info().await.unwrap();
        let keys: Vec<(&str, u32, u32)> =
            d.image_keys.iter().map(|k| (k.key.as_str(), k.height, k.width)).collect();
        assert_eq!(
            keys,
            [("observation.images.image", 256, 256), ("observation.images.image2", 256, 256)]
        );
        assert_eq!((d.state_dim, d.action_dim, d.chunk_size, d.n_action_steps), (8, 7, 50, 50));
        let img = |key: &str, v: u8| Image {
            key: key.into(),
            height: 256,
            width: 256,
            channels: 3,
            data: vec![v; 256 * 256 * 3].into(),
        };
        let request = InferRequest {
            session: "episode".into(),
            images: vec![
                img("observation.images.image", 90),
                img("observation.images.image2", 200),
            ],
            state: vec![0.1, -0.2, 0.3, 0.0, 1.0, 0.0, 0.02, -0.02],
            instruction: "put the bowl on the plate".into(),
        };
        client.reset("episode", 1).await.unwrap();
        let got = client.infer(request.clone()).await.unwrap();
        assert_eq!((got.steps, got.action_dim), (50, 7));
        assert_eq!(got.actions.len(), 350);
        assert!(got.actions.iter().all(|v| v.is_finite()));
        // A LIBERO-sized state of the wrong width is refused by name.
        let mut bad = request;
        bad.state.pop();
        let e = client.infer(bad).await.unwrap_err();
        assert!(e.to_string().contains("state has 7 values"), "{e}");
    });
}

#[test]
fn a_folder_covla_simulate_wrote_opens_with_no_extra_flags() {
    let dir = tempdir("sim-folder");
    let out = dir.join("run");
    ok(&covla(&[
        "simulate",
        "--preset",
        "tabletop-smoke",
        "--only",
        "centralized",
        "--out",
        s(&out),
    ]));
    let policy = out.join("runs").join("centralized").join("policy");
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(policy.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(cfg["type"], "smolvla");
    let info = info_json(&policy);
    assert!(info["base_total"].as_u64().unwrap() > 100_000, "{info}");
    // And from another working directory, as LeRobot would resolve the tokenizer step.
    let pre: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(policy.join("policy_preprocessor.json")).unwrap(),
    )
    .unwrap();
    let names: Vec<&str> = pre["steps"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|st| st["config"]["tokenizer_name"].as_str())
        .collect();
    assert_eq!(names.len(), 1);
    assert!(std::path::Path::new(names[0]).is_absolute(), "{names:?}");
    assert!(std::path::Path::new(names[0]).join("tokenizer.json").is_file());
}

#[test]
fn simulate_fine_tunes_a_hub_id_from_the_cache_with_the_example_config() {
    let dir = tempdir("hub-init");
    let policy = dir.join("random");
    ok(&covla(&["policy", "init", "--layers", "1", "--out", s(&policy)]));
    // The Hugging Face cache layout: refs/main names a snapshot holding the folder's files.
    let commit = "0123456789abcdef0123456789abcdef01234567";
    let repo = dir.join("hub").join("models--lerobot--smolvla_base");
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::create_dir_all(repo.join("snapshots")).unwrap();
    std::fs::write(repo.join("refs").join("main"), commit).unwrap();
    std::os::unix::fs::symlink(&policy, repo.join("snapshots").join(commit)).unwrap();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out = dir.join("run");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_covla"))
        .current_dir(&root)
        .env("HF_HUB_CACHE", dir.join("hub"))
        .args(["simulate", "--config", "examples/configs/smolvla_base_federated.toml"])
        .args(["--init", "lerobot/smolvla_base", "--only", "co_vla", "--out", s(&out)])
        .output()
        .unwrap();
    let table = ok(&run);
    assert!(table.contains("co_vla"), "{table}");
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("runs/co_vla/policy/config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        cfg["input_features"]["observation.images.camera1"]["shape"],
        serde_json::json!([3, 48, 64])
    );
    // Without the cache entry: one clear error, nothing downloaded.
    let missing = std::process::Command::new(env!("CARGO_BIN_EXE_covla"))
        .current_dir(&root)
        .env("HF_HUB_CACHE", dir.join("empty-hub"))
        .args(["simulate", "--config", "examples/configs/smolvla_base_federated.toml"])
        .args(["--init", "lerobot/smolvla_base", "--only", "co_vla", "--out", s(&out)])
        .output()
        .unwrap();
    assert!(!missing.status.success());
    let e = String::from_utf8_lossy(&missing.stderr);
    assert!(e.contains("lerobot/smolvla_base") && e.contains("cache"), "{e}");
}
