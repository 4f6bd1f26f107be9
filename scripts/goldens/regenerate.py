#!/usr/bin/env python3
"""Regenerate covla's golden data from LeRobot 0.6.1, and check covla's files with LeRobot.

Needs Python 3.12 and `pip install "lerobot[smolvla,xvla,dataset,peft]==0.6.1"` (see README.md
next to this file). Nothing in covla's build or CI runs this script; it documents, and lets
anyone redo, how the goldens under `crates/*/tests/data/` were made.

Subcommands:

  smolvla OUT_DIR                 rebuild the tiny SmolVLA goldens (smolvla_tiny/README.md)
  compare OUT_DIR REF_DIR         compare every tensor of every safetensors file (and the JSONs)
  check-checkpoint POLICY_DIR     LeRobot loads a (covla-written) policy folder [--adapter DIR]
                                  and reproduces the golden loss and action chunk
  datasets OUT_DIR                rebuild the tiny v3.0 datasets (video and image) with LeRobot
  check-dataset DATASET_DIR       LeRobot opens a dataset folder [--frames F.safetensors from
                                  `covla dataset frames`] and compares its items with covla's
  check-folder POLICY_DIR         LeRobot opens a covla-written policy folder with no patch;
                                  its loss and action chunk equal `covla policy forward`'s

Everything runs on CPU in float32 and is deterministic (the seeds are those the fixture READMEs
document).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SMOLVLA_REF = REPO / "crates/covla-policies/tests/data/smolvla_tiny"
DATA_REF = REPO / "crates/covla-data/tests/data"

LEROBOT_VERSION = "0.6.1"
INSTALL_HINT = 'pip install "lerobot[smolvla,xvla,dataset,peft]==0.6.1"  (Python 3.12)'


class GoldenError(RuntimeError):
    """A failed check or a bad argument; printed without a traceback."""


# --------------------------------------------------------------------------------------------
# Environment
# --------------------------------------------------------------------------------------------


def require_lerobot(need_peft: bool = False):
    try:
        import lerobot  # noqa: F401
        import torch  # noqa: F401
        from importlib.metadata import version
    except ImportError as e:
        raise GoldenError(f"cannot import lerobot/torch ({e}); install with: {INSTALL_HINT}") from e
    v = version("lerobot")
    if v != LEROBOT_VERSION:
        print(
            f"warning: lerobot {v} is installed; the goldens were made with {LEROBOT_VERSION} "
            "and may not reproduce",
            file=sys.stderr,
        )
    if need_peft:
        try:
            import peft  # noqa: F401
        except ImportError as e:
            raise GoldenError(f"peft is missing; install with: {INSTALL_HINT}") from e


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for p in ["lerobot", "torch", "transformers", "peft", "safetensors", "datasets", "pyarrow", "av",
              "torchcodec", "numpy"]:
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            out[p] = None
    return out


# --------------------------------------------------------------------------------------------
# SmolVLA: the tiny offline VLM and the policy config
# --------------------------------------------------------------------------------------------

FAKE_IMAGE_TOKEN_ID = 100
GLOBAL_IMAGE_TOKEN_ID = 101
SEED_MODEL = 0
SEED_INPUTS = 1234
SEED_LORA_A = 100
SEED_LORA_B = 2024
BATCH = 2
CAMERAS = {"observation.images.top": (3, 48, 64), "observation.images.wrist": (3, 32, 40)}
STATE_DIM = 6
ACTION_DIM = 5


def patch_offline_vlm(vlm_config_path: Path) -> None:
    """Makes SmolVLA build its VLM from `vlm_config.json` without the hub.

    Replaces `AutoConfig` and `AutoProcessor` as seen by
    `lerobot.policies.smolvla.smolvlm_with_expert`: `AutoConfig.from_pretrained(...)` returns the
    tiny `SmolVLMConfig` stored in `vlm_config_path` (a `SmolVLMConfig.to_dict()`), and
    `AutoProcessor.from_pretrained(...)` a stub with only the two token ids SmolVLA reads.
    """
    from transformers import SmolVLMConfig

    import lerobot.policies.smolvla.smolvlm_with_expert as swe

    if not vlm_config_path.is_file():
        raise GoldenError(f"VLM config not found: {vlm_config_path}")
    vlm_dict = json.loads(vlm_config_path.read_text())

    def tiny_config(*_args, **_kwargs):
        cfg = SmolVLMConfig.from_dict(dict(vlm_dict))
        return cfg

    def stub_processor(*_args, **_kwargs):
        tok = types.SimpleNamespace(
            fake_image_token_id=FAKE_IMAGE_TOKEN_ID, global_image_token_id=GLOBAL_IMAGE_TOKEN_ID
        )
        return types.SimpleNamespace(tokenizer=tok)

    swe.AutoConfig = types.SimpleNamespace(from_pretrained=tiny_config)
    swe.AutoProcessor = types.SimpleNamespace(from_pretrained=stub_processor)


def tiny_smolvla_config():
    """The SmolVLAConfig of the fixture (every value that differs from lerobot's defaults)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=s) for k, s in CAMERAS.items()}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    return SmolVLAConfig(
        input_features=inputs,
        output_features=outputs,
        device="cpu",
        chunk_size=8,
        n_action_steps=8,
        max_state_dim=12,
        max_action_dim=10,
        resize_imgs_with_padding=(64, 64),
        tokenizer_max_length=7,
        num_steps=4,
        vlm_model_name="tiny-offline-smolvlm",
        load_vlm_weights=False,
        num_vlm_layers=4,
        self_attn_every_n_layers=2,
        expert_width_multiplier=0.75,
        attention_mode="cross_attn",
        push_to_hub=False,
    )


def make_inputs(cfg) -> dict:
    """The batch and the explicit noise/time, drawn from one generator in the documented order."""
    import torch

    g = torch.Generator().manual_seed(SEED_INPUTS)
    t = {}
    for key in cfg.image_features:  # config order
        t[key] = torch.rand((BATCH, *CAMERAS[key]), generator=g)
    t["observation.state"] = torch.randn((BATCH, STATE_DIM), generator=g)
    L = cfg.tokenizer_max_length
    tokens = torch.randint(0, FAKE_IMAGE_TOKEN_ID, (BATCH, L), generator=g)
    mask = torch.ones((BATCH, L), dtype=torch.bool)
    pad_id = 2
    tokens[1, L - 2:] = pad_id
    mask[1, L - 2:] = False
    t["observation.language.tokens"] = tokens
    t["observation.language.attention_mask"] = mask
    t["action"] = torch.randn((BATCH, cfg.chunk_size, ACTION_DIM), generator=g)
    is_pad = torch.zeros((BATCH, cfg.chunk_size), dtype=torch.bool)
    is_pad[1, 6:] = True
    t["action_is_pad"] = is_pad
    t["noise_train"] = torch.randn((BATCH, cfg.chunk_size, cfg.max_action_dim), generator=g)
    t["noise_sample"] = torch.randn((BATCH, cfg.chunk_size, cfg.max_action_dim), generator=g)
    t["time_train"] = torch.tensor([0.3, 0.85], dtype=torch.float32)
    return t


BATCH_KEYS = [
    *CAMERAS,
    "observation.state",
    "observation.language.tokens",
    "observation.language.attention_mask",
    "action",
    "action_is_pad",
]


def batch_of(inputs: dict) -> dict:
    """The dict SmolVLAPolicy sees (masks as bool), a fresh copy for every call."""
    import torch

    b = {}
    for k in BATCH_KEYS:
        v = inputs[k]
        if k in ("observation.language.attention_mask", "action_is_pad"):
            v = v.to(torch.bool)
        b[k] = v.clone()
    return b


def load_inputs(path: Path) -> dict:
    from safetensors.torch import load_file

    if not path.is_file():
        raise GoldenError(f"inputs not found: {path}")
    return load_file(str(path))


def to_store(x):
    """A tensor as the goldens store it: detached, contiguous, bool -> uint8."""
    import torch

    x = x.detach()
    if x.dtype == torch.bool:
        x = x.to(torch.uint8)
    return x.contiguous().clone()


def save_st(tensors: dict, path: Path) -> None:
    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: to_store(v) for k, v in tensors.items()}, str(path))


# --------------------------------------------------------------------------------------------
# SmolVLA: forward passes through lerobot's own methods
# --------------------------------------------------------------------------------------------


def velocity_nocache(model, prefix, x_t, time):
    """One velocity with a full prefix+suffix pass (no KV cache), as `VLAFlowMatching.forward`."""
    import torch
    from lerobot.policies.common.vla_utils import make_att_2d_masks

    prefix_embs, prefix_pad, prefix_att = prefix
    suffix_embs, suffix_pad, suffix_att = model.embed_suffix(x_t, time)
    pad = torch.cat([prefix_pad, suffix_pad], dim=1)
    att = torch.cat([prefix_att, suffix_att], dim=1)
    att_2d = make_att_2d_masks(pad, att)
    pos = torch.cumsum(pad, dim=1) - 1
    (prefix_out, suffix_out), _ = model.vlm_with_expert.forward(
        attention_mask=att_2d,
        position_ids=pos,
        past_key_values=None,
        inputs_embeds=[prefix_embs, suffix_embs],
        use_cache=False,
    )
    suffix_out_chunk = suffix_out[:, -model.config.chunk_size:].to(dtype=torch.float32)
    v_t = model.action_out_proj(suffix_out_chunk)
    return v_t, dict(att_2d=att_2d, pos=pos, prefix_out=prefix_out, suffix_out=suffix_out,
                     suffix_embs=suffix_embs)


def run_outputs(policy, inputs: dict, full: bool) -> tuple[dict, dict]:
    """Intermediates and results of the forward passes (smolvla_tiny/README.md, outputs)."""
    import torch

    model = policy.model
    cfg = policy.config
    out = {}
    info = {}
    with torch.no_grad():
        b = batch_of(inputs)
        images, img_masks = policy.prepare_images(b)
        state = policy.prepare_state(b)
        actions = policy.prepare_action(b)
        tokens = b["observation.language.tokens"]
        lang_masks = b["observation.language.attention_mask"]
        noise = inputs["noise_train"]
        time = inputs["time_train"]
        if full:
            for i, (img, m) in enumerate(zip(images, img_masks, strict=True)):
                out[f"prep_image_{i}"] = img
                out[f"prep_image_mask_{i}"] = m
            out["prep_state"] = state
            out["prep_actions"] = actions
            for i, img in enumerate(images):
                out[f"img_emb_{i}"] = model.vlm_with_expert.embed_image(img)
        prefix = model.embed_prefix(images, img_masks, tokens, lang_masks, state=state)
        if full:
            out["prefix_embs"], out["prefix_pad_masks"], out["prefix_att_masks"] = prefix
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        u_t = noise - actions
        v_t, parts = velocity_nocache(model, prefix, x_t, time)
        if full:
            out["x_t_train"] = x_t
            out["u_t_train"] = u_t
            out["suffix_embs"] = parts["suffix_embs"]
            out["att_2d_masks"] = parts["att_2d"]
            out["position_ids"] = parts["pos"]
            out["prefix_out"] = parts["prefix_out"]
        out["suffix_out"] = parts["suffix_out"]
        out["v_t_train"] = v_t
        out["losses_elementwise"] = model.forward(
            images, img_masks, tokens, lang_masks, state, actions, noise, time
        )
        loss, loss_dict = policy.forward(batch_of(inputs), noise=noise, time=time)
        out["loss"] = loss.reshape(1)
        per_sample, _ = policy.forward(batch_of(inputs), noise=noise, time=time, reduction="none")
        out["loss_per_sample"] = per_sample
        info["loss"] = loss.item()
        info["loss_dict"] = loss_dict

        # lerobot's cached sampling, then a cache-free Euler loop with the same steps.
        noise_s = inputs["noise_sample"]
        cached = model.sample_actions(images, img_masks, tokens, lang_masks, state, noise=noise_s)
        out["sampled_actions_padded"] = cached
        dt = -1.0 / cfg.num_steps
        x = noise_s
        for step in range(cfg.num_steps):
            tt = torch.tensor(1.0 + step * dt, dtype=torch.float32).expand(BATCH)
            v, _ = velocity_nocache(model, prefix, x, tt)
            out[f"euler_v_step{step}_nocache"] = v
            if step == 0:
                out["v_t_first_step_nocache"] = v
            x = x + dt * v
        out["sampled_actions_padded_nocache"] = x
        out["predict_action_chunk"] = policy.predict_action_chunk(batch_of(inputs), noise=noise_s)
        info["cached_sample_actions"] = "ok"
        info["cache_vs_nocache_max_abs_diff"] = (cached - x).abs().max().item()
    return out, info


def run_train_step(policy, inputs: dict) -> tuple[dict, dict, list[str]]:
    """policy.train(), loss, backward, clip_grad_norm_(10), one AdamW step (SmolVLA's preset)."""
    import torch

    cfg = policy.config
    policy.train()
    named = [(n, p) for n, p in policy.named_parameters() if p.requires_grad]
    names = [n for n, _ in named]
    params = [p for _, p in named]
    for p in params:
        p.grad = None
    loss, _ = policy.forward(
        batch_of(inputs), noise=inputs["noise_train"], time=inputs["time_train"]
    )
    loss.backward()
    out = {}
    without = [n for n, p in named if p.grad is None]
    for n, p in named:
        if p.grad is not None:
            out[f"grad.{n}"] = p.grad.detach().clone()
    norm = torch.nn.utils.clip_grad_norm_(params, cfg.optimizer_grad_clip_norm)
    opt = torch.optim.AdamW(
        params,
        lr=cfg.optimizer_lr,
        betas=tuple(cfg.optimizer_betas),
        eps=cfg.optimizer_eps,
        weight_decay=cfg.optimizer_weight_decay,
    )
    opt.step()
    for n, p in named:
        out[f"after_step.{n}"] = p.detach().clone()
    out["grad_total_norm_before_clip"] = norm.reshape(1)
    nrm = norm.item()
    info = {
        "loss": loss.item(),
        "grad_total_norm_before_clip": nrm,
        "trainable_without_grad": without,
        "clip_coef": min(1.0, cfg.optimizer_grad_clip_norm / (nrm + 1e-6)),
        "n_trainable_tensors": len(names),
    }
    policy.eval()
    return out, info, names


def shapes_of(d: dict) -> dict:
    return {k: [list(v.shape), str(v.dtype) if str(v.dtype) != "torch.bool" else "torch.uint8"]
            for k, v in d.items()}


def cmd_smolvla(args) -> int:
    require_lerobot(need_peft=True)
    import torch
    from lerobot.configs.default import PeftConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    torch.use_deterministic_algorithms(True)
    out_dir = Path(args.out_dir)
    vlm_path = Path(args.vlm_config)
    patch_offline_vlm(vlm_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(vlm_path, out_dir / "vlm_config.json")

    cfg = tiny_smolvla_config()
    torch.manual_seed(SEED_MODEL)
    policy = SmolVLAPolicy(cfg)
    policy.eval()
    policy.save_pretrained(out_dir / "policy")
    print(f"wrote {out_dir / 'policy'}")

    inputs = make_inputs(cfg)
    save_st(inputs, out_dir / "inputs.safetensors")

    outputs, fwd_info = run_outputs(policy, inputs, full=True)
    save_st(outputs, out_dir / "outputs.safetensors")
    print(f"loss {fwd_info['loss']!r}; cached vs cache-free max abs diff "
          f"{fwd_info['cache_vs_nocache_max_abs_diff']}")

    state_dict = policy.state_dict()
    n_total = sum(p.numel() for p in policy.parameters())
    n_train = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    train, train_info, trainable = run_train_step(policy, inputs)
    save_st(train, out_dir / "train_step.safetensors")
    print(f"train step: grad norm {train_info['grad_total_norm_before_clip']!r}, "
          f"{train_info['n_trainable_tensors']} trainable tensors")

    # ---- LoRA: reload the saved base, wrap with lerobot's defaults for `--peft.r=4` ----
    # base_model_name_or_path (and config.pretrained_path) is "policy", relative to OUT_DIR.
    base = SmolVLAPolicy.from_pretrained(str(out_dir / "policy"))
    base.config.pretrained_path = "policy"
    overrides = dataclasses.asdict(PeftConfig(r=4))
    torch.manual_seed(SEED_LORA_A)
    peft_model = base.wrap_with_peft(peft_cli_overrides=overrides)
    lora_policy = peft_model.get_base_model()
    g = torch.Generator().manual_seed(SEED_LORA_B)
    with torch.no_grad():
        for n, p in lora_policy.named_parameters():
            if "lora_B" in n:
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    lora_dir = out_dir / "lora"
    peft_model.save_pretrained(str(lora_dir))
    readme = lora_dir / "README.md"
    if readme.exists():
        readme.unlink()  # PEFT's auto-generated model card
    lora_policy.config.save_pretrained(lora_dir)  # as lerobot's save_checkpoint does with PEFT
    lora_policy.eval()
    lora_out, lora_fwd = run_outputs(lora_policy, inputs, full=False)
    lora_train, lora_train_info, lora_trainable = run_train_step(lora_policy, inputs)
    lora_all = {f"lora.{k}": v for k, v in {**lora_out, **lora_train}.items()}
    save_st(lora_all, out_dir / "lora_outputs.safetensors")
    print(f"lora: loss {lora_fwd['loss']!r}, grad norm "
          f"{lora_train_info['grad_total_norm_before_clip']!r}, "
          f"{lora_train_info['n_trainable_tensors']} trainable tensors")

    vlm = json.loads(vlm_path.read_text())
    meta = {
        "generator": "scripts/goldens/regenerate.py smolvla",
        "versions": versions(),
        "seed_model_init": SEED_MODEL,
        "seed_inputs": SEED_INPUTS,
        "seed_lora_a": SEED_LORA_A,
        "seed_lora_b": SEED_LORA_B,
        "vlm_config": vlm,
        "fake_image_token_id": FAKE_IMAGE_TOKEN_ID,
        "global_image_token_id": GLOBAL_IMAGE_TOKEN_ID,
        "cameras_in_batch": {k: list(v) for k, v in CAMERAS.items()},
        "image_features_in_config_order": list(cfg.image_features),
        "state_dim": STATE_DIM,
        "action_dim": ACTION_DIM,
        "batch": BATCH,
        "param_count_total": n_total,
        "param_count_trainable": n_train,
        "expert_hidden_size": policy.model.vlm_with_expert.expert_hidden_size,
        "num_vlm_layers": policy.model.vlm_with_expert.num_vlm_layers,
        "num_expert_layers": policy.model.vlm_with_expert.num_expert_layers,
        "forward_info": fwd_info,
        "train_step_info": train_info,
        "trainable_keys": trainable,
        "state_dict_keys": {k: [list(v.shape), str(v.dtype)] for k, v in state_dict.items()},
        "inputs": shapes_of(inputs),
        "outputs": shapes_of(outputs),
        "lora": {
            "peft_cli_overrides": overrides,
            "forward_info": lora_fwd,
            "train_step_info": lora_train_info,
            "trainable_keys": lora_trainable,
        },
    }
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {out_dir}")
    return 0


# --------------------------------------------------------------------------------------------
# compare
# --------------------------------------------------------------------------------------------


def tensor_bytes(t) -> bytes:
    import torch

    t = t.contiguous()
    return t.view(torch.uint8).numpy().tobytes() if t.numel() else b""


def cmd_compare(args) -> int:
    import torch
    from safetensors.torch import load_file

    out_dir, ref_dir = Path(args.out_dir), Path(args.ref_dir)
    for d in (out_dir, ref_dir):
        if not d.is_dir():
            raise GoldenError(f"not a folder: {d}")
    import fnmatch

    def ignored(rel: Path) -> bool:
        return any(fnmatch.fnmatch(str(rel), pat) for pat in args.ignore)

    files = sorted(p.relative_to(ref_dir) for p in ref_dir.rglob("*.safetensors"))
    files = [f for f in files if not ignored(f)]
    if not files:
        raise GoldenError(f"no .safetensors files under {ref_dir}")
    rows = []
    bad = 0
    for rel in files:
        a_path, b_path = out_dir / rel, ref_dir / rel
        if not a_path.is_file():
            rows.append((str(rel), "-", "-", "-", "MISSING in OUT_DIR"))
            bad += 1
            continue
        same_file = a_path.read_bytes() == b_path.read_bytes()
        a, b = load_file(str(a_path)), load_file(str(b_path))
        for k in sorted(set(a) | set(b)):
            name = f"{rel}:{k}"
            if k not in a or k not in b:
                rows.append((name, "-", "-", "-", "only in " + ("REF" if k not in a else "OUT")))
                bad += 1
                continue
            x, y = a[k], b[k]
            if x.dtype != y.dtype or x.shape != y.shape:
                rows.append((name, f"{list(x.shape)}", "-", "-",
                             f"MISMATCH {x.dtype}{list(x.shape)} vs {y.dtype}{list(y.shape)}"))
                bad += 1
                continue
            ident = tensor_bytes(x) == tensor_bytes(y)
            if x.numel() == 0:
                diff = 0.0
            else:
                diff = (x.to(torch.float64) - y.to(torch.float64)).abs().max().item()
            ok = ident or (diff <= args.atol)
            bad += 0 if ok else 1
            rows.append((name, f"{list(x.shape)}", str(x.dtype).replace("torch.", ""),
                         f"{diff:.3e}", "identical" if ident else ("ok" if ok else "DIFFERS")))
        rows.append((f"{rel} (whole file)", "", "", "", "byte-identical" if same_file
                     else "file bytes differ"))
    jrows = []
    for p in sorted(ref_dir.rglob("*.json")):
        rel = p.relative_to(ref_dir)
        if ignored(rel):
            continue
        q = out_dir / rel
        if not q.is_file():
            jrows.append((str(rel), "MISSING in OUT_DIR"))
            continue
        if q.read_bytes() == p.read_bytes():
            jrows.append((str(rel), "byte-identical"))
            continue
        ja, jb = json.loads(q.read_text()), json.loads(p.read_text())
        diffs = json_diffs(ja, jb)
        jrows.append((str(rel), "same content, other bytes" if not diffs
                      else "differs: " + "; ".join(diffs[:8]) + (" ..." if len(diffs) > 8 else "")))
    w = max(len(r[0]) for r in rows)
    print(f"{'tensor'.ljust(w)}  {'shape':<16} {'dtype':<8} {'max|diff|':>10}  result")
    for r in rows:
        print(f"{r[0].ljust(w)}  {r[1]:<16} {r[2]:<8} {r[3]:>10}  {r[4]}")
    if jrows:
        print()
        for r in jrows:
            print(f"{r[0]}: {r[1]}")
    n = sum(1 for r in rows if r[1] not in ("", "-"))
    ident = sum(1 for r in rows if r[4] == "identical")
    print(f"\n{n} tensors compared, {ident} byte-identical, {bad} problems (atol {args.atol})")
    return 1 if bad else 0


def json_diffs(a, b, path="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            p = f"{path}.{k}" if path else k
            if k not in a:
                out.append(f"{p} only in REF")
            elif k not in b:
                out.append(f"{p} only in OUT")
            else:
                out += json_diffs(a[k], b[k], p)
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        out = []
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out += json_diffs(x, y, f"{path}[{i}]")
        return out
    if a == b and type(a) is type(b):
        return []
    return [f"{path}: {a!r} vs {b!r}"]


# --------------------------------------------------------------------------------------------
# check-checkpoint
# --------------------------------------------------------------------------------------------


def max_diff(a, b) -> float:
    import torch

    return (a.to(torch.float64) - b.to(torch.float64)).abs().max().item()


def lerobot_results(policy_dir: Path, adapter: Path | None, inputs: dict) -> dict:
    """Loss and action chunk of LeRobot's SmolVLAPolicy loaded from a folder (+ PEFT adapter)."""
    import torch
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    policy = SmolVLAPolicy.from_pretrained(str(policy_dir), strict=True)
    if adapter is not None:
        from peft import PeftModel

        policy = PeftModel.from_pretrained(policy, str(adapter)).get_base_model()
    with torch.no_grad():
        loss, _ = policy.forward(batch_of(inputs), noise=inputs["noise_train"],
                                 time=inputs["time_train"])
        chunk = policy.predict_action_chunk(batch_of(inputs), noise=inputs["noise_sample"])
    return {"loss": loss.reshape(1), "predict_action_chunk": chunk, "policy": policy}


def cmd_check_checkpoint(args) -> int:
    require_lerobot(need_peft=args.adapter is not None)
    import torch
    from safetensors.torch import load_file

    policy_dir = Path(args.policy_dir)
    ref = Path(args.ref)
    for f in ("config.json", "model.safetensors"):
        if not (policy_dir / f).is_file():
            raise GoldenError(f"{policy_dir} is not a policy folder: {f} is missing")
    adapter = Path(args.adapter) if args.adapter else None
    if adapter is not None:
        for f in ("adapter_config.json", "adapter_model.safetensors"):
            if not (adapter / f).is_file():
                raise GoldenError(f"{adapter} is not a PEFT adapter folder: {f} is missing")
    patch_offline_vlm(Path(args.vlm_config) if args.vlm_config else ref / "vlm_config.json")
    inputs = load_inputs(ref / "inputs.safetensors")
    golden = load_file(str(ref / "outputs.safetensors"))
    failures = []

    def check(name, got, want, atol, what):
        d = max_diff(got, want)
        ident = tensor_bytes(got.detach().contiguous()) == tensor_bytes(want.contiguous())
        ok = ident or d <= atol
        print(f"  {name:<26} vs {what:<34} max|diff| {d:.3e}  "
              f"{'identical' if ident else ('ok (atol %g)' % atol if ok else 'FAIL')}")
        if not ok:
            failures.append(f"{name} vs {what}")

    cases = [("", None, golden, ref / "policy", None)]
    if adapter is not None:
        lgold = load_file(str(ref / "lora_outputs.safetensors"))
        lgold = {k.removeprefix("lora."): v for k, v in lgold.items()}
        cases.append(("lora.", adapter, lgold, ref / "policy", ref / "lora"))
    for prefix, ad, gold, ref_policy, ref_adapter in cases:
        print(f"SmolVLAPolicy.from_pretrained({str(policy_dir)!r}, strict=True)"
              + (f" + PeftModel.from_pretrained(policy, {str(ad)!r})" if ad else ""))
        got = lerobot_results(policy_dir, ad, inputs)
        lp = got["policy"]
        if ad is not None:
            n_lora = sum(1 for n, _ in lp.named_parameters() if "lora_" in n)
            print(f"  {n_lora} LoRA tensors injected")
            ref_ad = ref / "lora" / "adapter_model.safetensors"
            if ref_ad.is_file():
                want = load_file(str(ref_ad))
                sd = dict(lp.named_parameters())
                differ = []
                for k, v in want.items():
                    name = k.removeprefix("base_model.model.")
                    name = name.replace(".lora_A.weight", ".lora_A.default.weight")
                    name = name.replace(".lora_B.weight", ".lora_B.default.weight")
                    if name not in sd or not torch.equal(sd[name].detach(), v):
                        differ.append(k)
                print(f"  adapter tensors equal to {ref_ad}: {len(want) - len(differ)}/{len(want)}"
                      + (f"; differ: {differ[:5]}" if differ else ""))
        else:
            ref_w = ref / "policy" / "model.safetensors"
            if ref_w.is_file():
                want = load_file(str(ref_w))
                sd = lp.state_dict()
                differ = [k for k in want if k not in sd or not torch.equal(sd[k], want[k])]
                print(f"  state-dict tensors equal to {ref_w}: {len(want) - len(differ)}/{len(want)}"
                      + (f"; differ: {differ[:5]}" if differ else ""))
                same = (policy_dir / "model.safetensors").read_bytes() == ref_w.read_bytes()
                print(f"  model.safetensors byte-identical to the reference file: {same}")
        # 1) bit-exact against LeRobot's own folder run here, on this machine;
        # 2) against the stored goldens (made on another CPU: MKL may round differently).
        mine = lerobot_results(ref_policy, ref_adapter, inputs) if ref_policy.is_dir() else None
        for key in ("loss", "predict_action_chunk"):
            if mine is not None:
                check(prefix + key, got[key], mine[key], 0.0, "reference folder, this machine")
            check(prefix + key, got[key], gold[key], args.atol, "stored golden")

    if failures:
        raise GoldenError(f"check-checkpoint failed: {', '.join(failures)}")
    print("check-checkpoint: OK (LeRobot loads the folder and reproduces the goldens)")
    return 0


# --------------------------------------------------------------------------------------------
# datasets
# --------------------------------------------------------------------------------------------

DS_FPS = 10
DS_LENGTHS = [12, 16, 20]
DS_TASKS = ["pick up the red cube", "open the drawer", "pick up the red cube"]
DS_CAMS = {"observation.images.front": (48, 64), "observation.images.wrist": (32, 32)}


def ds_image(cam: str, e: int, f: int):
    """The uint8 (H, W, 3) formula image of camera `cam` at (episode e, frame f)."""
    import numpy as np

    h, w = DS_CAMS[cam]
    y, x = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), dtype=np.int64)
    if cam.endswith("front"):
        img[..., 0] = 4 * x
        img[..., 1] = 5 * y
        img[..., 2] = 20 * f + 60 * e
        img %= 256
        x0, y0 = (3 * f) % 56, (2 * f + 4 * e) % 40
        img[y0:y0 + 8, x0:x0 + 8, :] = 255
    else:
        img[..., 0] = 8 * x
        img[..., 1] = 255 - 8 * y
        img[..., 2] = 15 * f + 90 * e
        img %= 256
        x0, y0 = (2 * f) % 26, (f + 3 * e) % 26
        img[y0:y0 + 6, x0:x0 + 6, :] = 0
    return img.astype(np.uint8)


def ds_features(video: bool) -> dict:
    feats = {}
    for cam, (h, w) in DS_CAMS.items():
        feats[cam] = {"dtype": "video" if video else "image", "shape": (h, w, 3),
                      "names": ["height", "width", "channels"]}
    feats["observation.state"] = {"dtype": "float32", "shape": (6,),
                                  "names": [f"s{j}" for j in range(6)]}
    feats["action"] = {"dtype": "float32", "shape": (5,), "names": [f"a{k}" for k in range(5)]}
    return feats


def build_dataset(root: Path, video: bool) -> None:
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    repo_id = "local/tiny_v30_video" if video else "local/tiny_v30_image"
    if root.exists():
        raise GoldenError(f"{root} exists; LeRobotDataset.create needs a new folder")
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=DS_FPS, features=ds_features(video), root=root,
        robot_type="tiny_bot", use_videos=video,
    )
    for e, (n, task) in enumerate(zip(DS_LENGTHS, DS_TASKS, strict=True)):
        for f in range(n):
            base = 1000 * e + 10 * f
            frame = {cam: ds_image(cam, e, f) for cam in DS_CAMS}
            frame["observation.state"] = np.array([base + j for j in range(6)], dtype=np.float32)
            frame["action"] = np.array([-(base + k) - 0.5 for k in range(5)], dtype=np.float32)
            frame["task"] = task
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    images = root / "images"
    if images.is_dir() and not any(p.is_file() for p in images.rglob("*")):
        shutil.rmtree(images)  # lerobot leaves empty per-camera temp folders
    print(f"wrote {root} ({repo_id}, {sum(DS_LENGTHS)} frames)")


def cmd_datasets(args) -> int:
    require_lerobot()
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    build_dataset(out / "lerobot_v30_video", video=True)
    build_dataset(out / "lerobot_v30_image", video=False)
    if args.ref:
        ref = Path(args.ref)
        for name in ("lerobot_v30_video", "lerobot_v30_image"):
            compare_dataset_files(out / name, ref / name)
    return 0


def compare_dataset_files(a: Path, b: Path) -> None:
    """Byte-compares every file of a rebuilt dataset with the reference; parquet by content."""
    import pyarrow.parquet as pq

    print(f"\n{a} vs {b}")
    for p in sorted(q for q in b.rglob("*") if q.is_file() and q.name != "README.md"):
        rel = p.relative_to(b)
        q = a / rel
        if not q.is_file():
            print(f"  {rel}: MISSING")
            continue
        if q.read_bytes() == p.read_bytes():
            print(f"  {rel}: byte-identical")
        elif rel.suffix == ".parquet":
            same = pq.read_table(q).equals(pq.read_table(p))
            print(f"  {rel}: bytes differ, table {'equal' if same else 'DIFFERS'}")
        elif rel.suffix == ".json":
            d = json_diffs(json.loads(q.read_text()), json.loads(p.read_text()))
            print(f"  {rel}: bytes differ, " + ("same content" if not d else
                  f"{len(d)} values differ, e.g. {d[:3]}"))
        else:
            print(f"  {rel}: bytes differ ({q.stat().st_size} vs {p.stat().st_size} bytes)")
    for q in sorted(x for x in a.rglob("*") if x.is_file()):
        if not (b / q.relative_to(a)).exists():
            print(f"  {q.relative_to(a)}: only in the rebuilt dataset")


# --------------------------------------------------------------------------------------------
# check-dataset
# --------------------------------------------------------------------------------------------


def cmd_check_dataset(args) -> int:
    require_lerobot()
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from safetensors import safe_open

    root = Path(args.dataset_dir)
    if not (root / "meta" / "info.json").is_file():
        raise GoldenError(f"{root} is not a LeRobot dataset folder (no meta/info.json)")
    repo_id = args.repo_id or f"local/{root.resolve().name}"
    ds = LeRobotDataset(repo_id=repo_id, root=root, video_backend=args.video_backend)
    m = ds.meta
    print(f"LeRobotDataset(repo_id={repo_id!r}, root={str(root)!r})")
    print(f"  codebase_version {m.info.get('codebase_version')}, fps {m.fps}, robot_type "
          f"{m.robot_type}, episodes {m.total_episodes}, frames {m.total_frames}, "
          f"tasks {m.total_tasks}, video backend {ds._video_backend}")
    print(f"  camera keys {m.camera_keys} (video: {m.video_keys})")
    for k, f in m.features.items():
        print(f"  feature {k}: {f['dtype']} {list(f['shape'])}")
    for task, row in m.tasks.iterrows():
        print(f"  task {int(row['task_index'])}: {task!r}")
    print(f"  len(dataset) = {len(ds)}")
    if not args.frames:
        item = ds[0]
        print("  dataset[0]:")
        for k, v in item.items():
            print(f"    {k}: " + (f"{tuple(v.shape)} {v.dtype}" if torch.is_tensor(v) else repr(v)))
        return 0

    frames = Path(args.frames)
    if not frames.is_file():
        raise GoldenError(f"frames file not found: {frames}")
    with safe_open(str(frames), framework="pt") as fh:
        meta = fh.metadata() or {}
        covla = {k: fh.get_tensor(k) for k in fh.keys()}
    indices = sorted({int(k.split(".", 1)[0]) for k in covla} |
                     {int(k.split(".", 1)[0]) for k in meta if k.endswith(".task")})
    if not indices:
        raise GoldenError(f"{frames} holds no `{{i}}.{{feature}}` tensors")
    video_keys = set(m.video_keys)
    tol = args.video_tol / 255.0
    problems = []
    worst_video = 0.0
    n_checked = 0
    print(f"\ncomparing {len(indices)} items with {frames} (video within {args.video_tol}/255, "
          "everything else exact)")
    for i in indices:
        item = ds[i]
        mine = {k.split(".", 1)[1]: v for k, v in covla.items() if k.split(".", 1)[0] == str(i)}
        lr = {k: v for k, v in item.items() if torch.is_tensor(v)}
        for k in sorted(set(lr) | set(mine)):
            if k not in mine:
                problems.append(f"[{i}] {k}: LeRobot has it, covla does not")
                continue
            if k not in lr:
                problems.append(f"[{i}] {k}: covla has it, LeRobot does not")
                continue
            a, b = lr[k], mine[k]
            if tuple(a.shape) != tuple(b.shape):
                problems.append(f"[{i}] {k}: shape {list(b.shape)} (covla) vs {list(a.shape)} (LeRobot)")
                continue
            if a.dtype != b.dtype:
                problems.append(f"[{i}] {k}: dtype {b.dtype} (covla) vs {a.dtype} (LeRobot)")
                continue
            n_checked += 1
            d = max_diff(a, b) if a.numel() else 0.0
            if k in video_keys:
                worst_video = max(worst_video, d)
                if d > tol + 1e-7:
                    problems.append(f"[{i}] {k}: max|diff| {d * 255:.2f}/255 > {args.video_tol}/255")
            elif not torch.equal(a, b):
                problems.append(f"[{i}] {k}: values differ (max|diff| {d:.3e})")
        want = item.get("task")
        got = meta.get(f"{i}.task")
        if got != want:
            problems.append(f"[{i}] task: {got!r} (covla) vs {want!r} (LeRobot)")
        print(f"  [{i}] episode {int(item['episode_index'])} frame {int(item['frame_index'])}: "
              f"{len(lr)} tensors, task {want!r}")
    print(f"\n{n_checked} tensors compared over {len(indices)} items; worst video diff "
          f"{worst_video * 255:.2f}/255")
    if problems:
        for p in problems:
            print(f"  PROBLEM {p}")
        raise GoldenError(f"check-dataset: {len(problems)} problems")
    print("check-dataset: OK (covla's items equal LeRobot's)")
    return 0


# --------------------------------------------------------------------------------------------
# check-folder
# --------------------------------------------------------------------------------------------


def cmd_check_folder(args) -> int:
    """LeRobot opens a policy folder covla wrote with no patch at all (config, weights, VLM
    config and processor from the folder's own vlm/, the saved pre/post-processors), and its
    loss and action chunk on a seeded batch equal `covla policy forward`'s."""
    require_lerobot()
    import subprocess
    import tempfile

    import torch
    from safetensors.torch import load_file, save_file
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.processor import PolicyProcessorPipeline

    d = Path(args.policy_dir)
    policy = SmolVLAPolicy.from_pretrained(str(d), strict=True)
    policy.eval()
    pre = PolicyProcessorPipeline.from_pretrained(str(d), config_filename="policy_preprocessor.json")
    PolicyProcessorPipeline.from_pretrained(str(d), config_filename="policy_postprocessor.json")
    cfg = policy.config
    print(f"SmolVLAPolicy.from_pretrained({str(d)!r}): "
          f"{sum(p.numel() for p in policy.parameters())} parameters; processors "
          f"{[type(s).__name__ for s in pre.steps]}")
    g = torch.Generator().manual_seed(args.seed)
    b = args.batch
    obs = {}
    for k, f in cfg.input_features.items():
        if k.startswith("observation.images.empty_camera_"):
            continue
        if f.type.name == "VISUAL":
            obs[k] = torch.rand((b, *f.shape), generator=g)
        elif k == "observation.state":
            obs[k] = torch.randn((b, *f.shape), generator=g)
    obs["task"] = ["pick up the black bowl and place it on the plate"] * b
    batch = pre(obs)
    inputs = {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}
    ad = cfg.output_features["action"].shape[0]
    inputs["action"] = torch.randn((b, cfg.chunk_size, ad), generator=g)
    inputs["action_is_pad"] = torch.zeros((b, cfg.chunk_size), dtype=torch.bool)
    inputs["action_is_pad"][0, -3:] = True
    inputs["noise_train"] = torch.randn((b, cfg.chunk_size, cfg.max_action_dim), generator=g)
    inputs["time_train"] = torch.rand((b,), generator=g) * 0.9 + 0.05
    inputs["noise_sample"] = torch.randn((b, cfg.chunk_size, cfg.max_action_dim), generator=g)
    with torch.no_grad():
        loss, _ = policy.forward(dict(inputs), noise=inputs["noise_train"], time=inputs["time_train"])
        chunk = policy.predict_action_chunk(dict(inputs), noise=inputs["noise_sample"])
    work = Path(tempfile.mkdtemp(prefix="covla-check-folder-"))
    stored = {k: (v.to(torch.uint8) if v.dtype == torch.bool else v).contiguous() for k, v in inputs.items()}
    save_file(stored, str(work / "inputs.safetensors"))
    r = subprocess.run([args.covla, "policy", "forward", "--policy", str(d), "--inputs",
                        str(work / "inputs.safetensors"), "--out", str(work / "out.safetensors")],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise GoldenError(f"covla policy forward failed: {r.stderr.strip()}")
    mine = load_file(str(work / "out.safetensors"))
    failures = []
    for name, got in (("loss", loss.reshape(1)), ("predict_action_chunk", chunk)):
        d_ = max_diff(got, mine[name])
        ident = tensor_bytes(got.contiguous()) == tensor_bytes(mine[name].contiguous())
        ok = ident or d_ <= args.atol
        print(f"  {name:<22} LeRobot vs covla max|diff| {d_:.3e}  "
              f"{'identical' if ident else ('ok (atol %g)' % args.atol if ok else 'FAIL')}")
        if not ok:
            failures.append(name)
    if failures:
        raise GoldenError(f"check-folder failed: {', '.join(failures)}")
    print("check-folder: OK (LeRobot opens the folder unpatched and agrees with covla)")
    return 0


# --------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("smolvla", help="rebuild the tiny SmolVLA goldens")
    p.add_argument("out_dir")
    p.add_argument("--vlm-config", default=str(SMOLVLA_REF / "vlm_config.json"),
                   help="the tiny SmolVLMConfig.to_dict() (default: the repo's copy)")
    p.set_defaults(fn=cmd_smolvla)

    p = sub.add_parser("compare", help="compare every tensor of every safetensors file")
    p.add_argument("out_dir")
    p.add_argument("ref_dir")
    p.add_argument("--atol", type=float, default=0.0,
                   help="max abs diff accepted for a non-identical tensor (default 0)")
    p.add_argument("--ignore", action="append", default=[], metavar="GLOB",
                   help="skip reference files matching GLOB (relative path), e.g. 'processor/*'")
    p.set_defaults(fn=cmd_compare)

    p = sub.add_parser("check-checkpoint", help="LeRobot loads a policy folder (covla-written)")
    p.add_argument("policy_dir")
    p.add_argument("--adapter", help="a PEFT adapter folder to load on top of the policy")
    p.add_argument("--ref", default=str(SMOLVLA_REF), help="golden folder (inputs and outputs)")
    p.add_argument("--vlm-config", help="default: REF/vlm_config.json")
    p.add_argument("--atol", type=float, default=1e-5,
                   help="tolerance against the stored goldens (default 1e-5; the comparison with "
                        "the reference folder run on this machine is always exact)")
    p.set_defaults(fn=cmd_check_checkpoint)

    p = sub.add_parser("datasets", help="rebuild the tiny v3.0 datasets with LeRobot's API")
    p.add_argument("out_dir")
    p.add_argument("--ref", help=f"compare the files with these datasets (e.g. {DATA_REF})")
    p.set_defaults(fn=cmd_datasets)

    p = sub.add_parser("check-dataset", help="LeRobot opens a dataset; compare with covla's frames")
    p.add_argument("dataset_dir")
    p.add_argument("--frames", help="safetensors from `covla dataset frames DIR --index ... --out F`")
    p.add_argument("--repo-id", help="default: local/<folder name>")
    p.add_argument("--video-backend", default=None, help="torchcodec or pyav (lerobot's default)")
    p.add_argument("--video-tol", type=float, default=3.0, help="in 1/255 units (default 3)")
    p.set_defaults(fn=cmd_check_dataset)

    p = sub.add_parser("check-folder",
                       help="LeRobot opens a covla-written policy folder unpatched; same numbers")
    p.add_argument("policy_dir")
    p.add_argument("--covla", default="target/release/covla", help="the covla binary")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--atol", type=float, default=1e-5)
    p.set_defaults(fn=cmd_check_folder)

    args = ap.parse_args(argv)
    try:
        return args.fn(args)
    except GoldenError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
