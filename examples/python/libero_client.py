#!/usr/bin/env python3
"""Evaluate a policy served by `covla serve` on LIBERO, or exercise the server with --dry-run.

The stubs are generated at start from crates/covla-net/proto/policy.proto with grpc_tools, so
nothing generated is committed. Observations travel as typed messages (u8 HWC images, float
state, instruction); the server normalises and unnormalises. See docs/serving.md.

    python libero_client.py --credential sim.toml --suite libero_spatial --episodes 10
    python libero_client.py --credential sim.toml --dry-run --steps 5
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import tempfile
import time
import tomllib
import urllib.parse

import grpc
import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_PROTO = REPO / "crates" / "covla-net" / "proto" / "policy.proto"
# Requests carry a few uncompressed cameras; the server's default cap is 16 MiB.
MAX_MESSAGE_BYTES = 16 << 20

# LeRobot's LIBERO settings (lerobot/envs/libero.py): step limits per suite, the no-op action
# and the settling steps after a reset.
TASK_SUITE_MAX_STEPS = {
    "libero_spatial": 280,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
DUMMY_ACTION = [0.0] * 6 + [-1.0]
NUM_STEPS_WAIT = 10


def load_stubs(proto: pathlib.Path, out_dir: str):
    """Compiles policy.proto into out_dir and imports the generated modules."""
    from grpc_tools import protoc

    rc = protoc.main(
        [
            "grpc_tools.protoc",
            f"-I{proto.parent}",
            f"--python_out={out_dir}",
            f"--grpc_python_out={out_dir}",
            str(proto),
        ]
    )
    if rc != 0:
        sys.exit(f"protoc failed on {proto} (exit {rc})")
    sys.path.insert(0, out_dir)
    import policy_pb2  # noqa: E402
    import policy_pb2_grpc  # noqa: E402

    return policy_pb2, policy_pb2_grpc


def connect(credential_path: pathlib.Path):
    """A channel and the call metadata from a covla credential TOML."""
    with open(credential_path, "rb") as f:
        cred = tomllib.load(f)
    url = urllib.parse.urlsplit(cred["server_url"])
    if url.hostname is None or url.port is None:
        sys.exit(f"server_url {cred['server_url']!r} needs a host and a port")
    target = f"{url.hostname}:{url.port}"
    options = [
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ]
    if url.scheme == "https":
        if "ca_cert" not in cred:
            sys.exit("https needs ca_cert in the credential (system roots are not used)")
        # As covla's Rust client does, a relative ca_cert is read from the working directory.
        root = pathlib.Path(cred["ca_cert"]).read_bytes()
        channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(root), options)
    elif url.scheme == "http":
        if url.hostname not in ("localhost", "127.0.0.1", "::1"):
            sys.exit("plain http is for loopback only")
        channel = grpc.insecure_channel(target, options)
    else:
        sys.exit(f"unsupported scheme {url.scheme!r}")
    return channel, [("authorization", f"Bearer {cred['token']}")]


def infer(stub, pb, metadata, session, images, state, instruction, info):
    """One Infer call; returns the chunk as (steps, action_dim) and the server's latency."""
    request = pb.InferRequest(
        session=session,
        images=[
            pb.Image(key=k, height=a.shape[0], width=a.shape[1], channels=a.shape[2], data=a.tobytes())
            for k, a in images.items()
        ],
        state=[float(v) for v in state],
        instruction=instruction,
    )
    reply = stub.Infer(request, metadata=metadata)
    chunk = np.asarray(reply.actions, dtype=np.float32).reshape(reply.steps, reply.action_dim)
    if reply.action_dim != info.action_dim:
        raise RuntimeError(f"server returned action_dim {reply.action_dim}, described {info.action_dim}")
    return chunk, reply.latency_ms


def dry_run(stub, pb, metadata, info, steps: int, seed: int) -> None:
    """Random observations shaped as GetInfo says: checks the plumbing without LIBERO."""
    rng = np.random.default_rng(seed)
    session = f"dry-run-{seed}"
    stub.Reset(pb.ResetRequest(session=session, seed=seed), metadata=metadata)
    for step in range(steps):
        images = {
            s.key: rng.integers(0, 256, size=(s.height, s.width, s.channels), dtype=np.uint8)
            for s in info.image_keys
        }
        state = rng.standard_normal(info.state_dim).astype(np.float32)
        chunk, latency = infer(stub, pb, metadata, session, images, state, "dry run", info)
        if not np.isfinite(chunk).all():
            raise RuntimeError(f"non-finite actions at step {step}: {chunk}")
        print(f"step {step}: chunk {chunk.shape[0]}x{chunk.shape[1]}, server {latency:.1f} ms, first action {np.round(chunk[0], 4).tolist()}")


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion to axis-angle, as LeRobot's LiberoProcessorStep computes it."""
    w = float(np.clip(quat[3], -1.0, 1.0))
    den = math.sqrt(max(1.0 - w * w, 0.0))
    if den <= 1e-10:
        return np.zeros(3, dtype=np.float32)
    return (quat[:3] / den * 2.0 * math.acos(w)).astype(np.float32)


def libero_observation(raw, keys):
    """LeRobot's LIBERO preprocessing: both cameras rotated 180 degrees (LIBERO renders them
    upside down; LeRobot's processor flips H and W), state = eef pos (3) + eef axis-angle (3)
    + gripper qpos (2)."""
    images = {
        keys[0]: np.ascontiguousarray(raw["agentview_image"][::-1, ::-1]),
        keys[1]: np.ascontiguousarray(raw["robot0_eye_in_hand_image"][::-1, ::-1]),
    }
    state = np.concatenate(
        [raw["robot0_eef_pos"], quat2axisangle(np.asarray(raw["robot0_eef_quat"])), raw["robot0_gripper_qpos"]]
    ).astype(np.float32)
    return images, state


def mat2quat(rmat: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix to (x, y, z, w), as robosuite's (and LeRobot's X-VLA utils) compute
    it: the eigenvector of the largest eigenvalue of the symmetric matrix K."""
    m = np.asarray(rmat, dtype=np.float32)[:3, :3]
    k = np.array(
        [
            [m[0, 0] - m[1, 1] - m[2, 2], 0.0, 0.0, 0.0],
            [m[0, 1] + m[1, 0], m[1, 1] - m[0, 0] - m[2, 2], 0.0, 0.0],
            [m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], m[2, 2] - m[0, 0] - m[1, 1], 0.0],
            [m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], m[0, 0] + m[1, 1] + m[2, 2]],
        ],
        dtype=np.float32,
    ) / 3.0
    w, v = np.linalg.eigh(k)
    q = v[[3, 0, 1, 2], np.argmax(w)]
    if q[0] < 0.0:
        q = -q
    return q[[1, 2, 3, 0]]


def rotate6d_to_axis_angle(r6d: np.ndarray) -> np.ndarray:
    """(N, 6) first two rotation-matrix columns -> (N, 3) axis-angle (Gram-Schmidt, then
    quaternion), as LeRobot's XVLARotation6DToAxisAngleProcessorStep."""
    a1, a2 = r6d[:, 0:3], r6d[:, 3:6]
    b1 = a1 / (np.linalg.norm(a1, axis=-1, keepdims=True) + 1e-6)
    b2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = b2 / (np.linalg.norm(b2, axis=-1, keepdims=True) + 1e-6)
    b3 = np.cross(b1, b2, axis=-1)
    mats = np.stack([b1, b2, b3], axis=-1)
    out = []
    for m in mats:
        q = mat2quat(m).astype(np.float64)
        q[3] = min(max(q[3], -1.0), 1.0)
        den = math.sqrt(1.0 - q[3] * q[3])
        out.append(np.zeros(3) if math.isclose(den, 0.0) else q[:3] * 2.0 * math.acos(q[3]) / den)
    return np.stack(out, axis=0)


def xvla_libero_observation(raw, keys, eef_mat):
    """LeRobot's X-VLA LIBERO env step (make_xvla_libero_pre_post_processors): only the
    agentview camera (`keys[0]`) rotated 180 degrees; state = [eef pos (3), rot6d (the first two
    columns of the controller's rotation matrix, 6), 0], zero-padded to 20."""
    images = {
        keys[0]: np.ascontiguousarray(raw["agentview_image"][::-1, ::-1]),
        keys[1]: np.ascontiguousarray(raw["robot0_eye_in_hand_image"]),
    }
    m = np.asarray(eef_mat, dtype=np.float32)
    proprio = np.concatenate([raw["robot0_eef_pos"], m[:3, 0], m[:3, 1], [0.0]]).astype(np.float32)
    return images, np.concatenate([proprio, np.zeros_like(proprio)])


def xvla_libero_actions(chunk: np.ndarray) -> np.ndarray:
    """(T, >=10) X-VLA ee6d actions -> (T, 7) LIBERO actions: [eef (3), axis-angle of the 6-D
    rotation (3), gripper +1 above 0.5 else -1] (XVLARotation6DToAxisAngleProcessorStep)."""
    out = np.concatenate([chunk[:, :3], rotate6d_to_axis_angle(chunk[:, 3:9]), chunk[:, 9:10]], axis=-1)
    out[:, -1] = np.where(out[:, -1] > 0.5, 1.0, -1.0)
    return out.astype(np.float32)


def evaluate_libero(stub, pb, metadata, info, args) -> None:
    """LIBERO's evaluation loop with the served policy: reset, settle, ask, execute the chunk."""
    import torch
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    # An X-VLA trained on LeRobot's LIBERO data takes the 20-D rot6d state and predicts 20-D
    # ee6d actions; LeRobot then converts both sides in its X-VLA LIBERO env processors.
    xvla = info.state_dim == 20 and info.action_dim == 20
    if len(info.image_keys) != 2 or not (xvla or (info.state_dim == 8 and info.action_dim == 7)):
        sys.exit(
            f"the served policy takes {len(info.image_keys)} images, state {info.state_dim}, "
            f"action {info.action_dim}; LIBERO gives 2 cameras, state 8 and takes action 7 "
            "(or an X-VLA's state 20 and ee6d action 20)"
        )
    keys = [s.key for s in info.image_keys]  # (agentview, wrist), in GetInfo's order
    shapes = {(s.height, s.width) for s in info.image_keys}
    if len(shapes) != 1:
        sys.exit(f"cameras of different sizes {shapes}; LIBERO renders all at one size")
    height, width = shapes.pop()
    suite = benchmark.get_benchmark_dict()[args.suite]()
    task_ids = args.tasks if args.tasks else range(suite.n_tasks)
    max_steps = TASK_SUITE_MAX_STEPS.get(args.suite, 500)
    total, successes = 0, 0
    for task_id in task_ids:
        task = suite.get_task(task_id)
        bddl = pathlib.Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
        init_path = pathlib.Path(get_libero_path("init_states")) / task.problem_folder / task.init_states_file
        init_states = torch.load(init_path, weights_only=False)  # LIBERO's own files
        env = OffScreenRenderEnv(bddl_file_name=str(bddl), camera_heights=height, camera_widths=width)
        task_successes = 0
        for episode in range(args.episodes):
            seed = args.seed + episode
            env.seed(seed)
            env.reset()
            raw = env.set_init_state(init_states[episode % len(init_states)])
            for _ in range(NUM_STEPS_WAIT):
                raw, _, _, _ = env.step(DUMMY_ACTION)
            session = f"{args.suite}-{task_id}-{episode}"
            stub.Reset(pb.ResetRequest(session=session, seed=seed), metadata=metadata)
            success, step = False, 0
            while step < max_steps and not success:
                if xvla:
                    mat = env.env.robots[0].controller.ee_ori_mat
                    images, state = xvla_libero_observation(raw, keys, mat)
                else:
                    images, state = libero_observation(raw, keys)
                chunk, _ = infer(stub, pb, metadata, session, images, state, task.language, info)
                if xvla:
                    chunk = xvla_libero_actions(chunk)
                for action in chunk[: info.n_action_steps]:
                    raw, _, done, _ = env.step(action.tolist())
                    step += 1
                    success = bool(env.check_success())
                    if success or done or step >= max_steps:
                        break
            task_successes += success
            print(f"{args.suite} task {task_id} episode {episode}: {'success' if success else 'failure'} after {step} steps")
        env.close()
        total += args.episodes
        successes += task_successes
        print(f"{args.suite} task {task_id} ({task.language}): {task_successes}/{args.episodes}")
    print(f"{args.suite}: {successes}/{total} = {100.0 * successes / max(total, 1):.1f}% success")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--credential", type=pathlib.Path, required=True, help="covla credential TOML")
    p.add_argument("--proto", type=pathlib.Path, default=DEFAULT_PROTO, help="policy.proto")
    p.add_argument("--suite", default="libero_spatial", help="LIBERO suite")
    p.add_argument("--tasks", type=int, nargs="*", help="task ids (default: all)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task")
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--dry-run", action="store_true", help="random observations, no LIBERO")
    p.add_argument("--steps", type=int, default=3, help="Infer calls of --dry-run")
    args = p.parse_args()

    with tempfile.TemporaryDirectory(prefix="covla-stubs-") as stubs:
        pb, pb_grpc = load_stubs(args.proto, stubs)
        channel, metadata = connect(args.credential)
        with channel:
            stub = pb_grpc.PolicyStub(channel)
            start = time.perf_counter()
            info = stub.GetInfo(pb.InfoRequest(), metadata=metadata)
            cams = ", ".join(f"{s.key} {s.height}x{s.width}x{s.channels}" for s in info.image_keys)
            print(
                f"policy {info.name}: images [{cams}], state {info.state_dim}, action {info.action_dim}, "
                f"chunk {info.chunk_size}, execute {info.n_action_steps} "
                f"({(time.perf_counter() - start) * 1e3:.1f} ms)"
            )
            if args.dry_run:
                dry_run(stub, pb, metadata, info, args.steps, args.seed)
            else:
                evaluate_libero(stub, pb, metadata, info, args)


if __name__ == "__main__":
    main()
