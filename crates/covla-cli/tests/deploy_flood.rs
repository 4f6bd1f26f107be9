//! A connection flood against a real `covla server` at the descriptor limit most machines
//! ship (`ulimit -n 1024`): 1,100 connections from a peer that finishes TLS and the HTTP/2
//! handshake and then sends nothing. Before, such a flood kept every client out for as long
//! as it lasted (the handshake deadline covered TLS only), and a flood of bare sockets used
//! every descriptor, so the server failed its checkpoint ("Too many open files") and exited.
//! Now the cap leaves descriptors for the server's files, idle connections are closed after
//! the auth timeout, the three clients finish the run with the simulation's model, and a
//! credential revoked during the flood is reloaded.
#![cfg(target_os = "linux")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::time::{Duration, Instant};

use common::{
    Proc, ServerFiles, assert_same_tensors, covla, covla_with_nofile, credential_for_port,
    idle_tls_flood, issue_credentials, pki, s, server_flags, tempdir, tensors, write_experiment,
};

#[test]
fn a_flood_of_idle_tls_connections_at_ulimit_1024_does_not_stop_a_deployment() {
    let dir = tempdir("deploy-flood");
    let sim_out = dir.join("sim");
    let exp = dir.join("exp.toml");
    write_experiment(&exp, &sim_out, "round_deadline_s = 300");
    let out = covla(&["simulate", "--config", s(&exp)]);
    assert!(out.status.success(), "simulate: {}", String::from_utf8_lossy(&out.stderr));
    let data = sim_out.join("data").join("spatial");
    let want = tensors(&sim_out.join("runs/co_vla/policy/model.safetensors"));
    let (ca, cert, key) = pki(&dir);
    let reg = issue_credentials(&dir, &ca, 3);

    // The server under a hard limit of 1,024 descriptors, with the registry's reloads logged.
    let run_out = dir.join("out");
    let files = ServerFiles { exp: &exp, cert: &cert, key: &key, registry: &reg };
    let flags = server_flags(&files, "co_vla", "127.0.0.1:0", &run_out, "300");
    let mut args = vec!["server"];
    args.extend_from_slice(&flags);
    let mut command = covla_with_nofile(1024, &args);
    command.env("RUST_LOG", "warn,covla=info,covla_net=info");
    let mut server = Proc::spawn_command("server", command);
    let line = server.wait_line("covla server: listening on ", Duration::from_secs(300));
    let port: u16 = line.trim().rsplit(':').next().unwrap().parse().unwrap();
    assert!(
        server.printed("connection cap lowered"),
        "the cap was not sized under the descriptor limit"
    );

    // The flood: connections that finish TLS and HTTP/2 set-up, then nothing.
    // This process holds the flood's sockets: 1,100, or as many as its own limit leaves room
    // for (still more than the server's cap of 768).
    let nofile = covla_net::fdlimit::raise_nofile();
    let n =
        nofile.map_or(1100, |l| usize::try_from(l).unwrap_or(1100).saturating_sub(150).min(1100));
    assert!(n > 800, "the test needs about 1,000 descriptors, has {nofile:?}");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let flood = idle_tls_flood(&rt, &format!("https://127.0.0.1:{port}"), &ca, n);
    let t_flood = Instant::now();
    assert!(flood.len() >= 500, "only {} flood connections were accepted", flood.len());
    assert!(flood.len() < n, "every flood connection was accepted: no cap");

    // During the flood: the operator issues and revokes a credential; the server reloads it.
    let extra = dir.join("site-x.toml");
    let issued = covla(&[
        "credentials",
        "issue",
        "--client-id",
        "site-x",
        "--server-url",
        "https://127.0.0.1:1",
        "--ca-cert",
        s(&ca),
        "--out",
        s(&extra),
        "--registry",
        s(&reg),
    ]);
    assert!(issued.status.success(), "{}", String::from_utf8_lossy(&issued.stderr));
    server.wait_line("registry reloaded", Duration::from_secs(10));
    let revoked = covla(&["credentials", "revoke", "--client-id", "site-x", "--registry", s(&reg)]);
    assert!(revoked.status.success(), "{}", String::from_utf8_lossy(&revoked.stderr));

    // The three clients, started while the flood holds its connections.
    let mut clients: Vec<Proc> = (0..3)
        .map(|i| {
            let cred = credential_for_port(&dir, "flood", i, port);
            let state = dir.join(format!("state-{i}"));
            Proc::spawn(
                &format!("client {i}"),
                &[
                    "client",
                    "--credentials",
                    s(&cred),
                    "--config",
                    s(&exp),
                    "--run",
                    "co_vla",
                    "--data",
                    s(&data),
                    "--task",
                    &i.to_string(),
                    "--state",
                    s(&state),
                ],
            )
        })
        .collect();
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(c.wait_for(Duration::from_secs(600)), "client {i} failed");
    }
    assert!(server.wait_for(Duration::from_secs(120)), "the server failed");
    let log = server.output();
    assert!(!log.contains("Too many open files"), "{log}");
    assert!(!log.contains("registry unreadable"), "{log}");
    assert!(log.matches("registry reloaded").count() >= 2, "the revocation was not reloaded");
    println!("the run finished {:?} after the flood began", t_flood.elapsed());
    drop(flood);
    assert_same_tensors(&run_out.join("runs/co_vla/policy/model.safetensors"), &want);
}
