#!/usr/bin/env python3
"""LeRobot 0.6.1 SmolVLA training-step benchmark on the CPU: the counterpart of
`covla policy bench`.

Builds `SmolVLAPolicy` (default expert-only training) from a folder holding `config.json` and
`vlm_config.json` (what `covla policy bench` writes) with the weights of its `model.safetensors`
when there is one (covla's bench writes its own there; LeRobot's random init otherwise), loads
the batch it wrote
(`batch.safetensors`), and times `policy.forward(batch)` + `loss.backward()` +
`clip_grad_norm_(trainable, grad_clip_norm)` + `AdamW(trainable, SmolVLA preset).step()` +
`zero_grad()`, the body of `lerobot-train`'s `update_policy` without AMP. Prints the median step
time over `--steps` after `--warmup` untimed steps, and the peak RSS of the process.

    python scripts/bench/lerobot_train_step.py --config-dir DIR [--steps 20] [--warmup 3] \
        [--threads 2] [--json]
"""

import argparse
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from lerobot_common import build, serve_steps, time_steps  # noqa: E402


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
    ap.add_argument("--flops", action="store_true", help="also count FLOPs of one extra step")
    a = ap.parse_args()

    torch.set_num_threads(a.threads)
    from safetensors.torch import load_file

    policy = build(a.config_dir, os.path.join(a.config_dir, "vlm_config.json"), device=a.device)
    policy.to(a.device)
    policy.train()
    cfg = policy.config
    batch = load_file(a.batch or os.path.join(a.config_dir, "batch.safetensors"), device=a.device)
    for k in list(batch):
        if k.endswith("attention_mask") or k.endswith("_is_pad") or k.endswith("_padding_mask"):
            batch[k] = batch[k].bool()
    trainable = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(
        trainable,
        lr=cfg.optimizer_lr,
        betas=cfg.optimizer_betas,
        eps=cfg.optimizer_eps,
        weight_decay=cfg.optimizer_weight_decay,
    )
    if a.serve:
        serve_steps(policy, batch, opt, trainable, cfg.optimizer_grad_clip_norm)
        return
    res = time_steps(policy, batch, opt, trainable, cfg.optimizer_grad_clip_norm, a.steps, a.warmup)
    flops = None
    if a.flops:
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as fc:
            loss, _ = policy.forward(batch)
            loss.backward()
        opt.zero_grad()
        flops = fc.get_total_flops()
    res["flops_fwd_bwd"] = flops
    if a.json:
        print(json.dumps(res))
    else:
        print(f"median step {res['median_step_s'] * 1e3:.2f} ms, peak RSS {res['peak_rss_mib']:.1f} MiB, "
              f"{res['params']} params ({res['trainable']} trainable), {res['threads']} threads")


if __name__ == "__main__":
    main()
