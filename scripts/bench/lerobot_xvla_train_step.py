#!/usr/bin/env python3
"""LeRobot 0.6.1 X-VLA training-step benchmark on the CPU: the counterpart of
`covla policy bench --config xvla-...`.

Builds `XVLAPolicy` (LeRobot's default: every parameter trains) from a folder holding
`config.json` (what `covla policy bench` writes) with the weights of its `model.safetensors`
when there is one (covla's own; LeRobot's random init otherwise), loads the batch it wrote
(`batch.safetensors`), and times `policy.forward(batch)` (train mode: dropout on) +
`loss.backward()` + `clip_grad_norm_(trainable, grad_clip_norm)` + the `XVLAAdamWConfig`
optimiser's step (the vlm group at 0.1x) + `zero_grad()`, the body of `lerobot-train`'s
`update_policy` without AMP. Prints the median step time over `--steps` after `--warmup`
untimed steps, and the peak RSS of the process.

    python scripts/bench/lerobot_xvla_train_step.py --config-dir DIR [--steps 20] \
        [--warmup 3] [--threads 2] [--json]
"""

import argparse
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from lerobot_common import load_weights_if_present, serve_steps, time_steps  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config-dir", required=True)
    ap.add_argument("--batch", help="default: CONFIG_DIR/batch.safetensors")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    ap.add_argument("--serve", action="store_true",
                    help="step on command (stdin `step` / `done`, JSON replies): the interleaved mode")
    a = ap.parse_args()

    torch.set_num_threads(a.threads)
    from safetensors.torch import load_file
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    cfg = PreTrainedConfig.from_pretrained(a.config_dir)
    cfg.device = a.device
    torch.manual_seed(0)
    policy = XVLAPolicy(cfg)
    # covla's bench writes its weights beside the config: both sides then share them.
    load_weights_if_present(policy, a.config_dir)
    policy.to(a.device)
    policy.train()
    batch = load_file(a.batch or os.path.join(a.config_dir, "batch.safetensors"), device=a.device)
    params = policy.get_optim_params()
    opt = cfg.get_optimizer_preset().build(params)
    trainable = [p for p in params.values()]
    if a.serve:
        serve_steps(policy, batch, opt, trainable, cfg.optimizer_grad_clip_norm)
        return
    res = time_steps(policy, batch, opt, trainable, cfg.optimizer_grad_clip_norm, a.steps, a.warmup)
    if a.json:
        print(json.dumps(res))
    else:
        print(f"median step {res['median_step_s'] * 1e3:.2f} ms, peak RSS {res['peak_rss_mib']:.1f} MiB, "
              f"{res['params']} params ({res['trainable']} trainable), {res['threads']} threads")


if __name__ == "__main__":
    main()
