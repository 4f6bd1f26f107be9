"""Builds a LeRobot 0.6.1 SmolVLA policy from a covla/LeRobot policy folder and a VLM config
JSON, with the hub look-ups patched out (as the smolvla_tiny fixture generator does)."""

import json
import types

import torch


def patch_hub(vlm_config_path):
    from transformers import SmolVLMConfig

    import lerobot.policies.smolvla.smolvlm_with_expert as swe

    with open(vlm_config_path) as f:
        d = json.load(f)
    cfg = SmolVLMConfig(**{k: v for k, v in d.items() if k not in ("architectures",)})
    swe.AutoConfig = types.SimpleNamespace(from_pretrained=lambda *_a, **_k: cfg)
    tok = types.SimpleNamespace(fake_image_token_id=100, global_image_token_id=101)
    swe.AutoProcessor = types.SimpleNamespace(
        from_pretrained=lambda *_a, **_k: types.SimpleNamespace(tokenizer=tok)
    )


def load_config(policy_dir, **overrides):
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.configs.policies import PreTrainedConfig

    cfg = PreTrainedConfig.from_pretrained(policy_dir)
    assert isinstance(cfg, SmolVLAConfig)
    cfg.load_vlm_weights = False
    for k, v in overrides.items():
        setattr(cfg, k, v)
    cfg.device = overrides.get("device", "cpu")
    return cfg


def build(policy_dir, vlm_config_path, **overrides):
    """The policy, with the weights of `policy_dir/model.safetensors` when that file exists
    (covla's bench writes its own random weights there, so both sides compute on the same
    values), LeRobot's random init otherwise."""
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    patch_hub(vlm_config_path)
    torch.manual_seed(0)
    policy = SmolVLAPolicy(load_config(policy_dir, **overrides))
    load_weights_if_present(policy, policy_dir)
    return policy


def load_weights_if_present(policy, policy_dir):
    """Loads `policy_dir/model.safetensors` into `policy` as LeRobot's `from_pretrained` does
    (`safetensors.torch.load_model`, strict, tied weights stored once), if the file exists."""
    import os

    weights = os.path.join(policy_dir, "model.safetensors")
    if os.path.exists(weights):
        from safetensors.torch import load_model

        load_model(policy, weights, strict=True)


def one_step(policy, batch, opt, trainable, clip_norm):
    """One `update_policy` body without AMP: forward, backward, clip_grad_norm_, opt.step,
    zero_grad. Returns (step, forward, backward, clip + AdamW) seconds."""
    import time

    # CUDA runs asynchronously: a phase ends when the device has finished it.
    cuda = trainable[0].is_cuda

    def now():
        if cuda:
            torch.cuda.synchronize()
        return time.perf_counter()

    t0 = now()
    loss, _ = policy.forward(batch)
    t1 = now()
    loss.backward()
    t2 = now()
    torch.nn.utils.clip_grad_norm_(trainable, clip_norm)
    opt.step()
    opt.zero_grad()
    t3 = now()
    return t3 - t0, t1 - t0, t2 - t1, t3 - t2


def peak_rss_mib():
    """This process's own peak RSS: `VmHWM` on Linux. `ru_maxrss` survives `execve`, so a
    script started by a large process (covla's bench, after it built its model) would report
    that process's peak instead of its own."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def counts(policy, trainable):
    return {
        "params": sum(p.numel() for p in policy.parameters()),
        "trainable": sum(p.numel() for p in trainable),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }


def serve_steps(policy, batch, opt, trainable, clip_norm):
    """The interleaved benchmark's LeRobot side: prints a JSON `ready` line with the counts,
    then runs one step per `step` line on stdin (answering its times as JSON) until `done`,
    answered with the peak RSS. `covla policy bench` alternates these with its own steps."""
    import sys

    print(json.dumps({"ready": True, **counts(policy, trainable)}), flush=True)
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "step":
            s, f, b, u = one_step(policy, batch, opt, trainable, clip_norm)
            print(json.dumps({"step_s": s, "forward_s": f, "backward_s": b, "clip_adamw_s": u}),
                  flush=True)
        elif cmd == "done":
            print(json.dumps({"peak_rss_mib": peak_rss_mib()}), flush=True)
            return
        else:
            raise SystemExit(f"unknown command {cmd!r}")


def time_steps(policy, batch, opt, trainable, clip_norm, steps, warmup):
    """`warmup + steps` steps of `one_step`. Returns the result fields both benchmark scripts
    print (median step and phases, peak RSS, counts)."""
    import statistics

    times, fwd, bwd, upd = [], [], [], []
    for i in range(warmup + steps):
        s, f, b, u = one_step(policy, batch, opt, trainable, clip_norm)
        if i >= warmup:
            times.append(s)
            fwd.append(f)
            bwd.append(b)
            upd.append(u)
    return {
        **counts(policy, trainable),
        "median_step_s": statistics.median(times),
        "peak_rss_mib": peak_rss_mib(),
        "median_forward_s": statistics.median(fwd),
        "median_backward_s": statistics.median(bwd),
        "median_clip_adamw_s": statistics.median(upd),
    }
