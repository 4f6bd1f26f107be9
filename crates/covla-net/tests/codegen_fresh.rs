//! Fails when `src/gen/` is not what the protos generate today (needs `--features codegen`).
#![allow(clippy::unwrap_used)]

use covla_net::codegen::{gen_dir, generate, proto_dir};

#[test]
fn committed_generated_code_is_up_to_date() {
    let out = std::env::temp_dir().join(format!("covla-net-codegen-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    generate(&proto_dir(), &out).unwrap();
    let mut names: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names, ["PROTO_SHA256", "covla.federation.v1.rs", "covla.policy.v1.rs"]);
    for name in &names {
        let fresh = std::fs::read_to_string(out.join(name)).unwrap();
        let committed = std::fs::read_to_string(gen_dir().join(name)).unwrap_or_default();
        assert!(
            fresh == committed,
            "src/gen/{name} is stale: run `cargo run -p covla-net --example codegen --features codegen`"
        );
    }
    std::fs::remove_dir_all(&out).unwrap();
}
