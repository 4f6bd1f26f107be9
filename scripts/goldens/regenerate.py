#!/usr/bin/env python3
"""Regenerate covla's golden data from LeRobot 0.6.1, and check covla's files with LeRobot.

Needs Python 3.12 and `pip install "lerobot[smolvla,xvla,dataset,peft]==0.6.1"` (see README.md
next to this file). Nothing in covla's build or CI runs this script; it documents, and lets
anyone redo, how the goldens under `crates/*/tests/data/` were made.

Subcommands:

  smolvla OUT_DIR                 rebuild the tiny SmolVLA goldens (smolvla_tiny/README.md)
  xvla OUT_DIR                    rebuild the tiny X-VLA goldens, one folder per case
                                  (xvla/README.md); ee6d must reproduce the shared
                                  xvla_tiny fixture [--fixture DIR] [--fixture-atol X]
  compare OUT_DIR REF_DIR         compare every tensor of every safetensors file (and the JSONs)
  check-checkpoint POLICY_DIR     LeRobot loads a (covla-written) policy folder [--adapter DIR]
                                  and reproduces the golden loss and action chunk
  datasets OUT_DIR                rebuild the tiny v3.0 datasets (video and image) with LeRobot
  check-dataset DATASET_DIR       LeRobot opens a dataset folder [--frames F.safetensors from
                                  `covla dataset frames`] and compares its items with covla's
  check-folder POLICY_DIR         LeRobot opens a covla-written policy folder with no patch;
                                  its loss and action chunk equal `covla policy forward`'s
  check-xvla-folder POLICY_DIR    the same for an X-VLA folder (`covla policy init --like
                                  xvla_tiny`, or trained: then through its saved processors):
                                  loss terms, prediction, generated chunk
  xvla-pipeline POLICY_DIR OUT    LeRobot's saved X-VLA pre/post-processors on a raw
                                  observation, end to end (xvla_pipeline/README.md)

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
# X-VLA: tiny random policies built from configs (no hub), explicit time/noise, gradients
# --------------------------------------------------------------------------------------------

XVLA_OUT_REF = REPO / "crates/covla-policies/tests/data/xvla"
XVLA_SHARED_FIXTURE = Path("/work/shared/fixtures/xvla_tiny")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
XVLA_SEED_TRAIN = 7  # torch.rand(1) then torch.randn_like(action) in XVLAModel.forward
XVLA_SEED_GENERATE = 8  # the x1 torch.randn of XVLAModel.generate_actions
XVLA_PERTURB_STD = 0.05

# The Florence-2 config of /work/shared/fixtures/xvla_tiny (lerobot's own X-VLA test config).
XVLA_FLORENCE_FIXTURE = {
    "vision_config": {
        "depths": [1, 1], "patch_size": [7, 3], "patch_stride": [4, 2], "patch_padding": [3, 1],
        "patch_prenorm": [False, True], "embed_dim": [16, 32], "num_heads": [1, 2],
        "num_groups": [1, 2], "window_size": 2, "projection_dim": 32,
    },
    "text_config": {
        "vocab_size": 64, "d_model": 32, "encoder_layers": 1, "decoder_layers": 1,
        "encoder_attention_heads": 2, "decoder_attention_heads": 2, "encoder_ffn_dim": 64,
        "decoder_ffn_dim": 64, "max_position_embeddings": 64,
    },
}


def xvla_small_florence(embed_dim=(8, 16), window_size: int = 2, mlp_ratio: float = 2.0,
                        max_position_embeddings: int = 64, **text_extra) -> dict:
    """A smaller Florence-2 than the fixture's (DaViT [8, 16] or [8, 8], mlp_ratio 2,
    projection / BART d_model 16) so that all goldens, gradients included, stay < 3 MB."""
    return {
        "vision_config": {
            "depths": [1, 1], "patch_size": [7, 3], "patch_stride": [4, 2], "patch_padding": [3, 1],
            "patch_prenorm": [False, True], "embed_dim": list(embed_dim), "num_heads": [1, 2],
            "num_groups": [1, 2], "window_size": window_size, "mlp_ratio": mlp_ratio,
            "projection_dim": 16,
        },
        "text_config": {
            "vocab_size": 64, "d_model": 16, "encoder_layers": 1, "decoder_layers": 1,
            "encoder_attention_heads": 2, "decoder_attention_heads": 2, "encoder_ffn_dim": 32,
            "decoder_ffn_dim": 32, "max_position_embeddings": max_position_embeddings,
            **text_extra,
        },
    }


XVLA_SMALL_HEAD = dict(hidden_size=16, depth=2, num_heads=2, mlp_ratio=2.0, dim_time=8)


@dataclasses.dataclass
class XvlaCase:
    name: str
    description: str
    config: dict  # XVLAConfig kwargs besides the features
    cameras: dict  # configured camera key -> (3, H, W), in config order
    batch_cameras: list  # the camera keys present in the batch (a subset, config order)
    state_dim: int | None  # observation.state feature (and batch) dim; None: no state at all
    action_dim: int  # the `action` output feature dim (the batch's action last dim)
    batch: int
    lang_len: int
    domain_id: list
    action_layout: dict  # how the target action is drawn (see xvla_draw_action)
    seed_model: int
    seed_inputs: int
    seed_perturb: int | None = None  # N(0, 0.05) on every parameter after init, or None


def xvla_cases() -> list:
    cam = "observation.images."
    return [
        XvlaCase(
            name="ee6d",
            description="the shared fixture xvla_tiny: its config, seeds, inputs and tensor names "
                        "(its outputs are checked against the fixture's, see *ee6d and the shared "
                        "fixture*), plus the gradients of the total loss",
            config=dict(chunk_size=5, n_action_steps=5, florence_config=XVLA_FLORENCE_FIXTURE,
                        hidden_size=32, depth=2, num_heads=2, mlp_ratio=4.0, num_domains=3,
                        len_soft_prompts=2, dim_time=8, max_len_seq=128, use_hetero_proj=False,
                        action_mode="ee6d", num_denoising_steps=3, use_proprio=True,
                        max_state_dim=32, num_image_views=2),
            cameras={cam + "image": (3, 32, 32), cam + "image2": (3, 32, 32)},
            batch_cameras=[cam + "image", cam + "image2"],
            state_dim=6, action_dim=20, batch=2, lang_len=6, domain_id=[0, 2],
            action_layout={"kind": "ee6d"}, seed_model=0, seed_inputs=11,
        ),
        XvlaCase(
            name="joint_hetero",
            description="joint action space (dim 14, BCE grippers 6 and 13), use_hetero_proj "
                        "(DomainAwareLinear vlm/aux projections), 4 domains, batch 3, three "
                        "configured cameras with the middle one absent from the batch (views = "
                        "[image, image3, zero view with mask False]), BART with scale_embedding "
                        "and gelu_new, DaViT window 3 on 28x28 images (7x7 and 4x4 maps: "
                        "windows padded), 3 soft prompts, perturbed weights",
            config=dict(chunk_size=6, n_action_steps=6,
                        florence_config=xvla_small_florence(
                            window_size=3, max_position_embeddings=32, scale_embedding=True,
                            activation_function="gelu_new"),
                        **XVLA_SMALL_HEAD, num_domains=4, len_soft_prompts=3, max_len_seq=64,
                        use_hetero_proj=True, action_mode="joint", num_denoising_steps=4,
                        use_proprio=True, max_state_dim=16, num_image_views=3),
            cameras={cam + "image": (3, 28, 28), cam + "image2": (3, 28, 28),
                     cam + "image3": (3, 28, 28)},
            batch_cameras=[cam + "image", cam + "image3"],
            state_dim=10, action_dim=14, batch=3, lang_len=5, domain_id=[1, 3, 0],
            action_layout={"kind": "joints", "gripper": [6, 13]},
            seed_model=1, seed_inputs=21, seed_perturb=101,
        ),
        XvlaCase(
            name="auto_noproprio",
            description="auto action space (7-dim action feature, model dim max_action_dim 20, "
                        "MSE on the first 7), use_proprio False (the state is in the config and "
                        "the batch but ignored: proprio is (B, 0)), no soft prompts, one camera "
                        "of 30x36 (H x W) resized with padding to resize_imgs_with_padding = "
                        "(48, 40) = (height, width), chunk 4, perturbed weights",
            config=dict(chunk_size=4, n_action_steps=4, florence_config=xvla_small_florence(),
                        **XVLA_SMALL_HEAD, num_domains=2, len_soft_prompts=0, max_len_seq=48,
                        use_hetero_proj=False, action_mode="auto", max_action_dim=20,
                        num_denoising_steps=3, use_proprio=False, max_state_dim=32,
                        resize_imgs_with_padding=(48, 40)),
            cameras={cam + "front": (3, 30, 36)},
            batch_cameras=[cam + "front"],
            state_dim=6, action_dim=7, batch=2, lang_len=6, domain_id=[1, 0],
            action_layout={"kind": "joints", "gripper": []},
            seed_model=2, seed_inputs=31, seed_perturb=102,
        ),
        XvlaCase(
            name="so101",
            description="so101_bimanual action space (12 real dims padded to 20; MSE terms; "
                        "grippers 5 and 11 zeroed in proprio and noisy action), max_state_dim 20 "
                        "(the 14-dim state is zero-padded to 20, which preprocess requires), "
                        "perturbed weights",
            config=dict(chunk_size=5, n_action_steps=5, florence_config=xvla_small_florence(
                            embed_dim=(8, 8), max_position_embeddings=32),
                        **XVLA_SMALL_HEAD, num_domains=3, len_soft_prompts=2, max_len_seq=32,
                        use_hetero_proj=False, action_mode="so101_bimanual",
                        num_denoising_steps=3, use_proprio=True, max_state_dim=20),
            cameras={cam + "top": (3, 16, 16), cam + "wrist": (3, 16, 16)},
            batch_cameras=[cam + "top", cam + "wrist"],
            state_dim=14, action_dim=12, batch=2, lang_len=6, domain_id=[2, 0],
            action_layout={"kind": "joints", "gripper": [5, 11]},
            seed_model=3, seed_inputs=41, seed_perturb=103,
        ),
        XvlaCase(
            name="agibot_ee6d",
            description="agibot_ee6d action space (ee6d layout, MSE grippers x 10, no "
                        "preprocess / postprocess), perturbed weights",
            config=dict(chunk_size=5, n_action_steps=5, florence_config=xvla_small_florence(
                            embed_dim=(8, 8), max_position_embeddings=32),
                        **XVLA_SMALL_HEAD, num_domains=3, len_soft_prompts=2, max_len_seq=32,
                        use_hetero_proj=False, action_mode="agibot_ee6d",
                        num_denoising_steps=3, use_proprio=True, max_state_dim=16),
            cameras={cam + "image": (3, 16, 16), cam + "image2": (3, 16, 16)},
            batch_cameras=[cam + "image", cam + "image2"],
            state_dim=8, action_dim=20, batch=2, lang_len=6, domain_id=[1, 2],
            action_layout={"kind": "ee6d"},
            seed_model=4, seed_inputs=51, seed_perturb=104,
        ),
        XvlaCase(
            name="franka_joint7",
            description="franka_joint7 action space (7-dim action feature padded to 20, MSE on "
                        "the first 7, output trimmed to 7), perturbed weights",
            config=dict(chunk_size=5, n_action_steps=5, florence_config=xvla_small_florence(
                            embed_dim=(8, 8), max_position_embeddings=32),
                        **XVLA_SMALL_HEAD, num_domains=3, len_soft_prompts=2, max_len_seq=32,
                        use_hetero_proj=False, action_mode="franka_joint7",
                        num_denoising_steps=3, use_proprio=True, max_state_dim=8),
            cameras={cam + "image": (3, 16, 16), cam + "image2": (3, 16, 16)},
            batch_cameras=[cam + "image", cam + "image2"],
            state_dim=7, action_dim=7, batch=2, lang_len=6, domain_id=[0, 1],
            action_layout={"kind": "joints", "gripper": []},
            seed_model=5, seed_inputs=61, seed_perturb=105,
        ),
    ]


def xvla_config(case: XvlaCase):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.xvla.configuration_xvla import XVLAConfig

    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=s) for k, s in case.cameras.items()}
    if case.state_dim is not None:
        inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(case.state_dim,))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(case.action_dim,))}
    return XVLAConfig(input_features=inputs, output_features=outputs, device="cpu",
                      push_to_hub=False, **case.config)


def xvla_build_policy(case: XvlaCase):
    """`torch.manual_seed(seed_model)`, `XVLAPolicy(config)`, then (perturbed cases) every
    parameter, in `named_parameters()` order, += 0.05 * randn from Generator(seed_perturb)."""
    import torch
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    torch.manual_seed(case.seed_model)
    policy = XVLAPolicy(xvla_config(case))
    if case.seed_perturb is not None:
        g = torch.Generator().manual_seed(case.seed_perturb)
        with torch.no_grad():
            for _, p in policy.named_parameters():
                p.add_(torch.randn(p.shape, generator=g) * XVLA_PERTURB_STD)
    policy.eval()
    return policy


def xvla_draw_action(case: XvlaCase, g, chunk: int):
    """The target action (B, chunk, action_dim).

    ee6d layout: xyz (B, chunk, 6) = randn x 0.1 at 0-2 and 10-12, rotations (B, chunk, 12) =
    randn x 0.5 at 3-8 and 13-18, grippers (B, chunk, 2) = (rand > 0.5) at 9 and 19.
    joints layout: the non-gripper channels randn x 0.5, then the gripper channels (rand > 0.5).
    """
    import torch

    b, d = case.batch, case.action_dim
    a = torch.zeros((b, chunk, d))
    if case.action_layout["kind"] == "ee6d":
        xyz = torch.randn((b, chunk, 6), generator=g) * 0.1
        rot = torch.randn((b, chunk, 12), generator=g) * 0.5
        grip = (torch.rand((b, chunk, 2), generator=g) > 0.5).float()
        a[..., [0, 1, 2, 10, 11, 12]] = xyz
        a[..., [3, 4, 5, 6, 7, 8, 13, 14, 15, 16, 17, 18]] = rot
        a[..., [9, 19]] = grip
        return a
    grip_idx = list(case.action_layout["gripper"])
    joint_idx = [i for i in range(d) if i not in grip_idx]
    a[..., joint_idx] = torch.randn((b, chunk, len(joint_idx)), generator=g) * 0.5
    if grip_idx:
        a[..., grip_idx] = (torch.rand((b, chunk, len(grip_idx)), generator=g) > 0.5).float()
    return a


def xvla_make_inputs(case: XvlaCase, policy) -> dict:
    """The batch (ImageNet-normalised views in batch order, state, tokens, action, domain ids)
    from Generator(seed_inputs), then t/noise from Generator(7) and x1 from Generator(8): the
    very draws lerobot makes after `torch.manual_seed(7)` / `torch.manual_seed(8)`."""
    import torch

    cfg = policy.config
    g = torch.Generator().manual_seed(case.seed_inputs)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    t = {}
    for key in case.batch_cameras:
        img = torch.rand((case.batch, *case.cameras[key]), generator=g)
        t[key] = (img - mean) / std
    if case.state_dim is not None:
        t["observation.state"] = torch.randn((case.batch, case.state_dim), generator=g)
    vocab = cfg.florence_config["text_config"]["vocab_size"]
    t["observation.language.tokens"] = torch.randint(0, vocab, (case.batch, case.lang_len), generator=g)
    t["action"] = xvla_draw_action(case, g, cfg.chunk_size)
    t["domain_id"] = torch.tensor(case.domain_id, dtype=torch.int64)

    gt = torch.Generator().manual_seed(XVLA_SEED_TRAIN)
    t_rand = torch.rand(1, generator=gt)
    t["t_rand_train"] = t_rand
    b = case.batch
    t["t_train"] = (t_rand + torch.arange(b, dtype=torch.float32) / b) % (1 - 1e-5)
    dim_action = policy.model.dim_action
    t["noise_train"] = torch.randn((b, cfg.chunk_size, dim_action), generator=gt)
    gg = torch.Generator().manual_seed(XVLA_SEED_GENERATE)
    t["x1_generate"] = torch.randn((b, cfg.chunk_size, dim_action), generator=gg)
    return t


XVLA_EXTRA_INPUTS = ("t_rand_train", "t_train", "noise_train", "x1_generate")


def xvla_batch(inputs: dict) -> dict:
    """The dict XVLAPolicy sees, a fresh copy for every call."""
    return {k: v.clone() for k, v in inputs.items() if k not in XVLA_EXTRA_INPUTS}


def xvla_forward_vlm(model, input_ids, pixel_values, image_mask):
    """Line-by-line copy of `XVLAModel.forward_vlm` that also returns the per-view features."""
    import torch

    batch_size, num_views = pixel_values.shape[:2]
    flat_mask = image_mask.view(-1).to(dtype=torch.bool)
    flat_images = pixel_values.flatten(0, 1)
    valid_images = flat_images[flat_mask]
    valid_feats = model.vlm.get_image_features(valid_images).pooler_output
    tokens_per_view, hidden_dim = valid_feats.shape[1:]
    image_features = valid_feats.new_zeros((batch_size * num_views, tokens_per_view, hidden_dim))
    image_features[flat_mask] = valid_feats
    image_features = image_features.view(batch_size, num_views, tokens_per_view, hidden_dim)
    inputs_embeds = model.vlm.get_input_embeddings()(input_ids)
    merged_embeds = torch.cat([image_features[:, 0], inputs_embeds], dim=1)
    attention_mask = torch.ones(merged_embeds.shape[:2], dtype=torch.long, device=merged_embeds.device)
    enc_out = model.vlm.language_model.encoder(attention_mask=attention_mask,
                                               inputs_embeds=merged_embeds)[0]
    aux_visual_inputs = image_features[:, 1:].reshape(batch_size, -1, hidden_dim)
    return {"vlm_features": enc_out, "aux_visual_inputs": aux_visual_inputs}, image_features


def xvla_train_explicit(model, mi: dict, action, t_rand, noise, rec: dict | None):
    """Line-by-line copy of `XVLAModel.forward` with the `torch.rand(1)` draw (t_rand) and the
    `torch.randn_like(action)` draw (noise) passed in. Returns compute_loss's dict."""
    import torch
    from lerobot.policies.xvla.soft_transformer import timestep_embedding

    target_dtype = model._get_target_dtype()
    input_ids = mi["input_ids"]
    image_input = mi["image_input"].to(dtype=target_dtype)
    proprio = mi["proprio"].to(dtype=target_dtype)
    action = action.to(dtype=target_dtype)
    enc, image_features = xvla_forward_vlm(model, input_ids, image_input, mi["image_mask"])
    batch_size = input_ids.shape[0]
    t = (t_rand + torch.arange(batch_size, device=input_ids.device, dtype=target_dtype) / batch_size) % (
        1 - 1e-5)
    action_noisy = noise * t.view(-1, 1, 1) + action * (1 - t).view(-1, 1, 1)
    proprio_m, action_noisy_m = model.action_space.preprocess(proprio, action_noisy)
    pred_action = model.transformer(domain_id=mi["domain_id"], action_with_noise=action_noisy_m, t=t,
                                    proprio=proprio_m, **enc)
    losses = model.action_space.compute_loss(pred_action, action)
    if rec is not None:
        rec["image_features"] = image_features
        rec["vlm_features"] = enc["vlm_features"]
        rec["aux_visual_inputs"] = enc["aux_visual_inputs"]
        rec["t_train"] = t
        rec["time_emb_train"] = timestep_embedding(t, model.transformer.dim_time)
        rec["action_noisy"] = action_noisy
        rec["proprio_m"] = proprio_m
        rec["action_noisy_m"] = action_noisy_m
        rec["pred_action"] = pred_action
    return losses


def xvla_generate_explicit(model, mi: dict, x1, steps: int, rec: dict):
    """Line-by-line copy of `XVLAModel.generate_actions` with x1 passed in."""
    import torch

    target_dtype = model._get_target_dtype()
    input_ids = mi["input_ids"]
    image_input = mi["image_input"].to(dtype=target_dtype)
    proprio = mi["proprio"].to(dtype=target_dtype)
    enc, _ = xvla_forward_vlm(model, input_ids, image_input, mi["image_mask"])
    batch_size = input_ids.shape[0]
    action = torch.zeros_like(x1)
    steps = max(1, int(steps))
    for k, i in enumerate(range(steps, 0, -1)):
        t = torch.full((batch_size,), i / steps, device=proprio.device, dtype=target_dtype)
        x_t = x1 * t.view(-1, 1, 1) + action * (1 - t).view(-1, 1, 1)
        proprio_m, x_t_m = model.action_space.preprocess(proprio, x_t)
        action = model.transformer(domain_id=mi["domain_id"], action_with_noise=x_t_m,
                                   proprio=proprio_m, t=t, **enc)
        rec[f"gen_t_step{k}"] = t.clone()
        rec[f"gen_x_t_step{k}"] = x_t.clone()
        rec[f"gen_pred_step{k}"] = action.clone()
    return model.action_space.postprocess(action)


def bit_equal(a, b) -> bool:
    import torch

    return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b) and (
        tensor_bytes(a.detach().contiguous()) == tensor_bytes(b.detach().contiguous()))


def xvla_run(policy, inputs: dict) -> tuple[dict, dict]:
    """Every golden output of one case, with lerobot's own forward / predict_action_chunk
    (replayed seeds 7 / 8) checked bit for bit against the explicit copies."""
    import torch

    model = policy.model
    cfg = policy.config
    out, info, checks = {}, {}, {}
    policy.eval()
    with torch.no_grad():
        b = xvla_batch(inputs)
        mi = policy._build_model_inputs(b)
        targets = policy._prepare_action_targets(b)
        out["prep_image_input"] = mi["image_input"]
        out["prep_image_mask"] = mi["image_mask"]
        out["prep_proprio"] = mi["proprio"]
        out["prep_domain_id"] = mi["domain_id"]
        out["prep_action_targets"] = targets
        rec = {}
        losses = xvla_train_explicit(model, mi, targets, inputs["t_rand_train"], inputs["noise_train"], rec)
        total = sum(losses.values())
        lerobot_enc = model.forward_vlm(mi["input_ids"], mi["image_input"], mi["image_mask"])
        checks["forward_vlm_copy_equals_lerobot"] = all(
            bit_equal(rec[k], lerobot_enc[k]) for k in ("vlm_features", "aux_visual_inputs"))
        checks["t_train_equals_input"] = bit_equal(rec["t_train"], inputs["t_train"])
        for k in ("image_features", "vlm_features", "aux_visual_inputs", "time_emb_train",
                  "action_noisy", "proprio_m", "action_noisy_m", "pred_action"):
            out[k] = rec[k]
        for k, v in losses.items():
            out[f"loss_{k}"] = v.reshape(1)
        out["loss"] = total.reshape(1)

        # lerobot's own forward under torch.manual_seed(7): same t, noise, transformer output, loss
        seen = {}

        def hook(_mod, _args, kwargs, output):
            seen["t"] = kwargs["t"].clone()
            seen["action_with_noise"] = kwargs["action_with_noise"].clone()
            seen["out"] = output.clone()

        h = model.transformer.register_forward_hook(hook, with_kwargs=True)
        try:
            torch.manual_seed(XVLA_SEED_TRAIN)
            lr_loss, lr_log = policy.forward(xvla_batch(inputs))
        finally:
            h.remove()
        checks["lerobot_forward_loss"] = bit_equal(lr_loss.reshape(1), out["loss"])
        checks["lerobot_forward_t"] = bit_equal(seen["t"], rec["t_train"])
        checks["lerobot_forward_noisy_action"] = bit_equal(seen["action_with_noise"], rec["action_noisy_m"])
        checks["lerobot_forward_pred_action"] = bit_equal(seen["out"], rec["pred_action"])
        info["lerobot_log_dict"] = lr_log

        # generation: explicit x1 vs lerobot's predict_action_chunk under torch.manual_seed(8)
        gen = xvla_generate_explicit(model, mi, inputs["x1_generate"], cfg.num_denoising_steps, out)
        out["generated_actions"] = gen
        policy.reset()
        torch.manual_seed(XVLA_SEED_GENERATE)
        chunk = policy.predict_action_chunk(xvla_batch(inputs))
        policy.reset()
        checks["lerobot_predict_action_chunk"] = bit_equal(chunk, gen)

    # gradients of the total loss (eval mode: dropout off), explicit t / noise
    named = [(n, p) for n, p in policy.named_parameters() if p.requires_grad]
    for _, p in named:
        p.grad = None
    b = xvla_batch(inputs)
    mi = policy._build_model_inputs(b)
    targets = policy._prepare_action_targets(b)
    g_losses = xvla_train_explicit(model, mi, targets, inputs["t_rand_train"], inputs["noise_train"], None)
    g_total = sum(g_losses.values())
    g_total.backward()
    checks["grad_pass_loss_equals_no_grad_loss"] = bit_equal(g_total.detach().reshape(1), out["loss"])
    no_grad = []
    for n, p in named:
        if p.grad is None:
            no_grad.append(n)
            out[f"grad.{n}"] = torch.zeros_like(p)
        else:
            out[f"grad.{n}"] = p.grad.detach().clone()
        p.grad = None
    info["params_without_grad_stored_as_zeros"] = no_grad
    info["grad_total_norm"] = torch.sqrt(sum((out[f"grad.{n}"].double() ** 2).sum() for n, _ in named)).item()
    info["loss_terms"] = {k: v.item() for k, v in losses.items()}
    info["loss"] = total.item()
    info["checks"] = checks
    return out, info


def xvla_save_policy(policy, folder: Path) -> dict:
    """save_pretrained, then reload with XVLAPolicy.from_pretrained and compare the state dict."""
    import torch
    from safetensors import safe_open
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    policy.save_pretrained(folder)
    with safe_open(str(folder / "model.safetensors"), framework="pt") as fh:
        stored = list(fh.keys())
        st_meta = fh.metadata()
    sd = policy.state_dict()
    re = XVLAPolicy.from_pretrained(str(folder))
    rsd = re.state_dict()
    same = set(sd) == set(rsd) and all(torch.equal(sd[k], rsd[k]) for k in sd)
    return {
        "reload": re,
        "reload_state_dict_equal": same,
        "state_dict_keys_not_in_model_safetensors": sorted(set(sd) - set(stored)),
        "model_safetensors_metadata": st_meta,
    }


# ---- the old vendored (Microsoft remote-code) Florence-2 layout ---------------------------


def xvla_to_vendored_state_dict(sd: dict, prefix: str = "model.vlm.") -> dict:
    """The inverse of lerobot's `_remap_vendored_florence_state_dict`: native transformers
    Florence-2 keys -> the vendored remote-code keys (+ `final_logits_bias`). The tied token
    embedding is stored once, as `language_model.model.shared.weight`."""
    import re as _re

    import torch

    vision = _re.escape(prefix) + r"vision_tower\."
    block = vision + r"blocks\.(\d+)\.(\d+)\.(spatial_block|channel_block)\."
    nb = prefix + r"vision_tower.blocks.\1.\2.\3."
    attn = {"spatial_block": "window_attn", "channel_block": "channel_attn"}
    p = _re.escape(prefix)
    rules = [
        (vision + r"convs\.(\d+)\.conv\.", lambda m: f"{prefix}vision_tower.convs.{m.group(1)}.proj."),
        (block + r"conv1\.", lambda m: m.expand(nb + "conv1.fn.dw.")),
        (block + r"conv2\.", lambda m: m.expand(nb + "conv2.fn.dw.")),
        (block + r"norm1\.", lambda m: m.expand(nb) + attn[m.group(3)] + ".norm."),
        (block + r"(window_attn|channel_attn)\.", lambda m: m.expand(nb + r"\4.fn.")),
        (block + r"norm2\.", lambda m: m.expand(nb + "ffn.norm.")),
        (block + r"ffn\.", lambda m: m.expand(nb + "ffn.fn.net.")),
        (p + r"multi_modal_projector\.image_proj_norm\.", lambda m: prefix + "image_proj_norm."),
        (p + r"multi_modal_projector\.image_position_embed\.", lambda m: prefix + "image_pos_embed."),
        (p + r"multi_modal_projector\.visual_temporal_embed\.", lambda m: prefix + "visual_temporal_embed."),
        (p + r"language_model\.", lambda m: prefix + "language_model.model."),
    ]
    out = {}
    for key, value in sd.items():
        if key == f"{prefix}language_model.encoder.embed_tokens.weight":
            continue  # tied to shared.weight; lerobot's from_pretrained restores the alias
        if key == f"{prefix}multi_modal_projector.image_projection.weight":
            out[f"{prefix}image_projection"] = value.transpose(0, 1).contiguous()
            continue
        new_key = key
        for pattern, repl in rules:
            m = _re.match(pattern, key)
            if m:
                new_key = repl(m) + key[m.end():]
                break
        out[new_key] = value.contiguous()
    vocab = sd[f"{prefix}language_model.shared.weight"].shape[0]
    out[f"{prefix}language_model.final_logits_bias"] = torch.zeros((1, vocab))
    return out


def xvla_vendored_florence_config(native: dict) -> dict:
    """florence_config in the Microsoft remote-code format of existing X-VLA checkpoints."""
    v = dict(native["vision_config"])
    vision = {"model_type": "davit"}
    for k, val in v.items():
        vision["dim_embed" if k == "embed_dim" else k] = val
    vision["enable_checkpoint"] = False
    vision["image_pos_embed"] = {"type": "learned_abs_2d", "max_pos_embeddings": 50}
    vision["visual_temporal_embedding"] = {"type": "COSINE", "max_temporal_embeddings": 100}
    vision["image_feature_source"] = ["spatial_avg_pool", "temporal_avg_pool"]
    text = {"model_type": "florence2_language", **native["text_config"]}
    return {"vision_config": vision, "text_config": text}


def xvla_write_vendored(src_policy, src_folder: Path, folder: Path) -> dict:
    import torch
    from safetensors.torch import save_file
    from lerobot.policies.xvla.modeling_xvla import (
        _is_vendored_florence_state_dict,
        _remap_vendored_florence_state_dict,
    )

    sd = {k: v.detach().clone() for k, v in src_policy.state_dict().items()}
    vend = xvla_to_vendored_state_dict(sd)
    back = _remap_vendored_florence_state_dict(vend)
    emb = "model.vlm.language_model.encoder.embed_tokens.weight"
    back_full = dict(back)
    back_full[emb] = back["model.vlm.language_model.shared.weight"]
    inverse_ok = set(back_full) == set(sd) and all(torch.equal(back_full[k], sd[k]) for k in sd)
    if not inverse_ok:
        missing = sorted(set(sd) ^ set(back_full))[:8]
        raise GoldenError(f"vendored layout is not the inverse of lerobot's remap: {missing}")
    folder.mkdir(parents=True, exist_ok=True)
    save_file(dict(sorted(vend.items())), str(folder / "model.safetensors"),
              metadata={"format": "pt"})
    cfg = json.loads((src_folder / "config.json").read_text())
    cfg["florence_config"] = xvla_vendored_florence_config(cfg["florence_config"])
    (folder / "config.json").write_text(json.dumps(cfg, indent=4))
    return {
        "is_vendored_detected": bool(_is_vendored_florence_state_dict(vend)),
        "remap_of_vendored_equals_native_state_dict": inverse_ok,
        "vendored_keys": sorted(vend),
        "florence_config": cfg["florence_config"],
    }


def xvla_so101_state32_probe() -> str:
    """What lerobot does with so101_bimanual and the default max_state_dim 32."""
    import torch

    case = next(c for c in xvla_cases() if c.name == "so101")
    case = dataclasses.replace(case, config={**case.config, "max_state_dim": 32})
    policy = xvla_build_policy(case)
    inputs = xvla_make_inputs(case, policy)
    try:
        with torch.no_grad():
            torch.manual_seed(XVLA_SEED_TRAIN)
            policy.forward(xvla_batch(inputs))
    except Exception as e:  # noqa: BLE001 - recorded in meta.json
        return f"{type(e).__name__}: {e}"
    return "no error"


def xvla_load_reference(path: Path) -> dict | None:
    from safetensors.torch import load_file

    if not (path / "outputs.safetensors").is_file():
        return None
    return {"inputs": load_file(str(path / "inputs.safetensors")),
            "outputs": load_file(str(path / "outputs.safetensors")),
            "model": load_file(str(path / "policy/model.safetensors")),
            "config": json.loads((path / "policy/config.json").read_text())}


def xvla_check_reference(ref: dict, inputs: dict, outputs: dict, policy, where: Path,
                         atol: float) -> dict:
    """ee6d against the shared xvla_tiny fixture: every input, output and weight bit for bit.

    Raises on any difference unless `atol` > 0 (`--fixture-atol`); then differences up to atol
    are accepted, printed, and recorded in meta.json."""
    bad, diffs, ident = [], {}, []
    for group, mine in (("inputs", inputs), ("outputs", outputs)):
        for k, v in ref[group].items():
            if k not in mine:
                bad.append(f"{group}:{k} missing")
                continue
            m = to_store(mine[k])
            if bit_equal(m, v):
                ident.append(f"{group}:{k}")
                continue
            if m.shape != v.shape or m.dtype != v.dtype:
                bad.append(f"{group}:{k} {m.dtype}{list(m.shape)} vs {v.dtype}{list(v.shape)}")
                continue
            d = max_diff(m, v)
            diffs[f"{group}:{k}"] = d
            if d > atol:
                bad.append(f"{group}:{k} differs (max|diff| {d:.3e})")
    sd = policy.state_dict()
    n_w = 0
    for k, v in ref["model"].items():
        if k not in sd or not bit_equal(sd[k].detach(), v):
            bad.append(f"model:{k} differs")
        else:
            n_w += 1
    if bad:
        raise GoldenError(f"ee6d does not reproduce {where} bit for bit: " + "; ".join(bad[:12])
                          + (f" ... ({len(bad)} in all)" if len(bad) > 12 else "")
                          + ("" if atol else " (--fixture-atol accepts small CPU rounding differences)"))
    n = len(ref["inputs"]) + len(ref["outputs"])
    if diffs:
        print(f"  WARNING: ee6d is NOT bit-identical to {where}: {len(diffs)} of {n} tensors differ "
              f"(max|diff| {max(diffs.values()):.3e} <= --fixture-atol {atol:g}): "
              + ", ".join(sorted(diffs)), file=sys.stderr)
    else:
        print(f"  ee6d reproduces {where}: {n} tensors and {n_w} weights bit for bit")
    return {"reference": str(where), "bit_identical": not diffs, "atol": atol,
            "tensors_compared": n, "tensors_bit_identical": sorted(ident),
            "tensors_differing_max_abs_diff": diffs, "weights_bit_identical": n_w}


def xvla_machine() -> dict:
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "torch_threads": torch.get_num_threads(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability()}


def xvla_meta(case: XvlaCase, policy, inputs: dict, outputs: dict, info: dict, saved: dict) -> dict:
    names = [n for n, _ in policy.named_parameters()]
    shared = "model.vlm.language_model.shared.weight"
    embed = "model.vlm.language_model.encoder.embed_tokens.weight"
    lm = policy.model.vlm.language_model
    model = policy.model
    cfg = policy.config
    return {
        "generator": f"scripts/goldens/regenerate.py xvla (case {case.name})",
        "case": case.name,
        "description": case.description,
        "versions": versions(),
        "machine": xvla_machine(),
        "seeds": {
            "model_init": case.seed_model,
            "perturb": case.seed_perturb,
            "perturb_std": XVLA_PERTURB_STD if case.seed_perturb is not None else None,
            "inputs": case.seed_inputs,
            "train_rng": XVLA_SEED_TRAIN,
            "generate_rng": XVLA_SEED_GENERATE,
        },
        "config_kwargs": json.loads(json.dumps(case.config, default=list)),
        "action_mode": cfg.action_mode,
        "batch": case.batch,
        "chunk_size": cfg.chunk_size,
        "num_denoising_steps": cfg.num_denoising_steps,
        "cameras_configured": {k: list(v) for k, v in case.cameras.items()},
        "cameras_in_batch": list(case.batch_cameras),
        "num_image_views": cfg.num_image_views,
        "state_dim": case.state_dim,
        "action_feature_dim": case.action_dim,
        "dim_action": model.dim_action,
        "dim_proprio": model.dim_proprio,
        "lang_len": case.lang_len,
        "domain_id": list(case.domain_id),
        "tokens_per_view": int(outputs["image_features"].shape[2]),
        "transformer_seq_len": int(cfg.chunk_size + outputs["vlm_features"].shape[1]
                                   + outputs["aux_visual_inputs"].shape[1]),
        "loss_terms": info["loss_terms"],
        "loss": info["loss"],
        "lerobot_log_dict": info["lerobot_log_dict"],
        "grad_total_norm": info["grad_total_norm"],
        "checks": info["checks"],
        "shared_fixture_check": info.get("shared_fixture"),
        "n_params": sum(p.numel() for p in policy.parameters()),
        "n_trainable": sum(p.numel() for p in policy.parameters() if p.requires_grad),
        "n_trainable_tensors": sum(1 for p in policy.parameters() if p.requires_grad),
        "params_without_grad_stored_as_zeros": info["params_without_grad_stored_as_zeros"],
        "tied_embedding": {
            "same_parameter": lm.shared.weight is lm.encoder.embed_tokens.weight,
            "named_parameters_name": shared if shared in names else embed,
            "alias_not_in_named_parameters": embed if shared in names else shared,
            "embed_scale": float(getattr(lm.shared, "embed_scale", 1.0)),
        },
        "bart_activation": type(lm.encoder.layers[0].activation_fn).__name__,
        "bart_config_activation_function": lm.config.activation_function,
        "state_dict_keys_not_in_model_safetensors": saved["state_dict_keys_not_in_model_safetensors"],
        "model_safetensors_metadata": saved["model_safetensors_metadata"],
        "reload_state_dict_equal": saved["reload_state_dict_equal"],
        "buffers": {n: list(b.shape) for n, b in policy.named_buffers()},
        "inputs": shapes_of(inputs),
        "outputs": {k: v for k, v in shapes_of(outputs).items() if not k.startswith("grad.")},
    }


XVLA_TENSOR_DOCS = {
    "inputs": [
        ("observation.images.<cam>", "F32", "(B, 3, H, W) per camera present in the batch: `torch.rand` "
         "images ImageNet-normalised ((x - mean) / std, mean [0.485, 0.456, 0.406], std [0.229, 0.224, "
         "0.225]), i.e. what lerobot's X-VLA processor hands the policy"),
        ("observation.state", "F32", "(B, state_dim) `randn`; zero-padded (or truncated) to max_state_dim "
         "by `_prepare_state` (ignored when use_proprio is False)"),
        ("observation.language.tokens", "I64", "(B, L) `randint(0, vocab)` token ids (tokenizer bypassed)"),
        ("action", "F32", "(B, chunk, action_feature_dim) targets (layouts below)"),
        ("domain_id", "I64", "(B,) embodiment ids, read from `batch[\"domain_id\"]`"),
        ("t_rand_train", "F32", "(1,) the `torch.rand(1)` draw of XVLAModel.forward"),
        ("t_train", "F32", "(B,) t = (t_rand_train + arange(B) / B) % (1 - 1e-5)"),
        ("noise_train", "F32", "(B, chunk, dim_action) the `torch.randn_like(action)` draw of "
         "XVLAModel.forward (action = the padded targets)"),
        ("x1_generate", "F32", "(B, chunk, dim_action) the `torch.randn` x1 of generate_actions"),
    ],
    "outputs": [
        ("prep_image_input", "F32", "(B, V, 3, H', W') `_prepare_images`: present cameras in config order, "
         "resized with padding when resize_imgs_with_padding is set, then zero views up to num_image_views"),
        ("prep_image_mask", "U8", "(B, V) 1 for a present camera, 0 for a padded view"),
        ("prep_proprio", "F32", "(B, max_state_dim) `_prepare_state`, or (B, 0) when use_proprio is False"),
        ("prep_domain_id", "I64", "(B,) `_get_domain_id`"),
        ("prep_action_targets", "F32", "(B, chunk, dim_action) `_prepare_action_targets` (zero-padded "
         "to dim_action when the action feature is narrower)"),
        ("image_features", "F32", "(B, V, T, D) `vlm.get_image_features(valid views).pooler_output` "
         "scattered back per view (zeros for masked views); token 0 is the spatial-mean token"),
        ("vlm_features", "F32", "(B, T + L, D) BART encoder output for [view-0 image tokens; token "
         "embeddings] (`forward_vlm`)"),
        ("aux_visual_inputs", "F32", "(B, (V - 1) * T, D) image tokens of views 1.. (`forward_vlm`); "
         "(B, 0, D) with one view"),
        ("time_emb_train", "F32", "(B, dim_time) `timestep_embedding(t_train, dim_time)`"),
        ("action_noisy", "F32", "(B, chunk, dim_action) noise_train * t + targets * (1 - t)"),
        ("proprio_m", "F32", "proprio after `action_space.preprocess` (transformer input)"),
        ("action_noisy_m", "F32", "action_noisy after `action_space.preprocess` (transformer input)"),
        ("pred_action", "F32", "(B, chunk, dim_action) SoftPromptedTransformer output (gripper "
         "channels are logits where the space uses BCE)"),
        ("loss_<term>", "F32", "(1,) every term `action_space.compute_loss` returns"),
        ("loss", "F32", "(1,) sum of the terms = `XVLAPolicy.forward`'s total loss"),
        ("gen_t_step<k>", "F32", "(B,) t of generation step k: (steps - k) / steps"),
        ("gen_x_t_step<k>", "F32", "x_t = x1 * t + action * (1 - t) at step k (before preprocess)"),
        ("gen_pred_step<k>", "F32", "transformer output at step k (the new `action`, before postprocess)"),
        ("generated_actions", "F32", "`generate_actions` = `predict_action_chunk` result after "
         "`postprocess` (sigmoid on BCE grippers, trimmed to the real dim for auto / franka / so101)"),
        ("grad.<parameter name>", "F32", "gradient of `loss` for every parameter with requires_grad, "
         "named as in `policy.named_parameters()` (eval mode, explicit t / noise)"),
    ],
}


def xvla_case_table_row(m: dict) -> str:
    terms = ", ".join(f"{k} {v!r}" for k, v in m["loss_terms"].items())
    return (f"| `{m['case']}` | {m['action_mode']} | {m['n_params']} | "
            f"{m['seeds']['model_init']} / {m['seeds']['perturb']} / {m['seeds']['inputs']} | "
            f"{terms}; total {m['loss']!r} |")


def xvla_write_readme(out_dir: Path, metas: dict) -> None:
    files = sorted(p for p in out_dir.rglob("*") if p.is_file() and p.name != "README.md")
    total = sum(p.stat().st_size for p in files)
    L = []
    w = L.append
    w("# xvla: tiny random X-VLA goldens (lerobot 0.6.1), one folder per case")
    w("")
    w("Written by `scripts/goldens/regenerate.py xvla` (do not edit by hand). Regenerate from the "
      "repository root with")
    w("")
    w("```sh")
    w("/path/to/venv/bin/python scripts/goldens/regenerate.py xvla crates/covla-policies/tests/data/xvla")
    w("```")
    w("")
    ee = metas.get("ee6d", {})
    fx = ee.get("shared_fixture_check") or {}
    if fx and not fx.get("bit_identical", True):
        w("On a CPU where `ee6d` does not reproduce the shared `xvla_tiny` fixture bit for bit the "
          "command stops with an error; `--fixture-atol 1e-4` accepts the difference and records it "
          "(see *ee6d and the shared fixture* below). These files were written with "
          f"`--fixture-atol {fx.get('atol')}`.")
        w("")
    v = ee.get("versions", {})
    w(f"lerobot {v.get('lerobot')}, torch {v.get('torch')}, transformers {v.get('transformers')}, "
      f"safetensors {v.get('safetensors')}; float32 on CPU ({ee.get('machine', {}).get('cpu')}), "
      "`torch.use_deterministic_algorithms(True)`. No hub access: every model is built from an "
      "`XVLAConfig(...)` with a `florence_config` dict and random weights. Paths are relative to "
      "this folder.")
    w("")
    w("## Cases")
    w("")
    w("| case | action_mode | parameters | seeds model / perturb / inputs | loss terms |")
    w("|---|---|---|---|---|")
    for name, m in metas.items():
        if name != "vendored":
            w(xvla_case_table_row(m))
    if "vendored" in metas:
        vm = metas["vendored"]
        w(f"| `vendored` | ee6d | (ee6d's) | (ee6d's) | as ee6d: total {vm['loss']!r} |")
    w("")
    for name, m in metas.items():
        w(f"### `{name}`")
        w("")
        w(m["description"][0].upper() + m["description"][1:] + ".")
        w("")
        if name == "vendored":
            w("* `policy/` only: inputs and expected outputs (gradients included) are "
              "`../ee6d/inputs.safetensors` and `../ee6d/outputs.safetensors`; "
              "`XVLAPolicy.from_pretrained(\"vendored/policy\")` reproduces every one of them bit for bit.")
            w("* `policy/model.safetensors`: the inverse of lerobot's `_remap_vendored_florence_state_dict` "
              "(keys under `model.vlm.`): `vision_tower.convs.N.conv.` -> `convs.N.proj.`; in "
              "`vision_tower.blocks.i.j.{spatial,channel}_block.`: `conv1.` -> `conv1.fn.dw.`, `conv2.` -> "
              "`conv2.fn.dw.`, `norm1.` -> `window_attn.norm.` / `channel_attn.norm.`, `window_attn.` / "
              "`channel_attn.` -> `window_attn.fn.` / `channel_attn.fn.`, `norm2.` -> `ffn.norm.`, `ffn.` -> "
              "`ffn.fn.net.`; `multi_modal_projector.{image_proj_norm,image_position_embed,"
              "visual_temporal_embed}.` -> `image_proj_norm.`, `image_pos_embed.`, `visual_temporal_embed.`; "
              "`multi_modal_projector.image_projection.weight` (out, in) -> the raw parameter "
              "`image_projection` (in, out) = its transpose; `language_model.` -> `language_model.model.`; "
              "plus a zero `language_model.final_logits_bias` (1, vocab) that lerobot drops. The tied "
              "embedding is stored once as `model.vlm.language_model.model.shared.weight` (ee6d's "
              "save_pretrained stores `encoder.embed_tokens.weight` instead, so the two folders exercise "
              "both branches of lerobot's alias restore). No safetensors alias metadata.")
            w("* `policy/config.json`: ee6d's, with `florence_config` in the Microsoft remote-code format: "
              "vision_config `model_type: davit`, `dim_embed` for `embed_dim`, `image_pos_embed: {type: "
              "learned_abs_2d, max_pos_embeddings: 50}`, `visual_temporal_embedding: {type: COSINE, "
              "max_temporal_embeddings: 100}`, `image_feature_source: [spatial_avg_pool, "
              "temporal_avg_pool]`, `enable_checkpoint: false`; text_config `model_type: "
              "florence2_language`. `get_florence_config()` translates it to the same Florence2Config as ee6d's.")
            w("* `meta.json`: checks, the vendored key list, the config.")
            w("")
            continue
        w(f"* config (besides the features; everything else lerobot's default): "
          f"`{json.dumps(m['config_kwargs'])}`")
        w(f"* cameras configured {m['cameras_configured']}; in the batch {m['cameras_in_batch']}; "
          f"num_image_views {m['num_image_views']}; tokens per view {m['tokens_per_view']}; "
          f"transformer sequence {m['transformer_seq_len']} + {m['config_kwargs'].get('len_soft_prompts')} "
          "soft prompts")
        w(f"* batch {m['batch']}, chunk {m['chunk_size']}, denoising steps {m['num_denoising_steps']}, "
          f"state dim {m['state_dim']} (dim_proprio {m['dim_proprio']}), action feature "
          f"{m['action_feature_dim']} (dim_action {m['dim_action']}), language length {m['lang_len']}, "
          f"domain_id {m['domain_id']}")
        w(f"* seeds: model init {m['seeds']['model_init']}, weight perturbation "
          f"{m['seeds']['perturb']} (N(0, {m['seeds']['perturb_std']}) added to every parameter)"
          if m["seeds"]["perturb"] is not None else
          f"* seeds: model init {m['seeds']['model_init']}, no weight perturbation (lerobot's init: "
          "zero biases, unit LayerNorms)")
        w(f"* loss terms {json.dumps(m['loss_terms'])}; total {m['loss']!r}; gradient norm "
          f"{m['grad_total_norm']!r}")
        if name == "so101":
            w(f"* with max_state_dim 32 (the default) lerobot fails: `{m['so101_with_max_state_dim_32']}` "
              "(preprocess pads only 12 -> 20, so the proprio must already be 12 or 20 wide)")
        w("")
    w("## How the tensors were produced (every case)")
    w("")
    w("* Model: `torch.manual_seed(seed_model)`, `XVLAPolicy(config)`; perturbed cases then add "
      "`0.05 * torch.randn(p.shape, generator=Generator(seed_perturb))` to every parameter in "
      "`named_parameters()` order (the tied embedding once); `.eval()` (the transformer's dropout 0.1 "
      "and DaViT's drop path are off). `policy/` is `save_pretrained`; reloading it with "
      "`XVLAPolicy.from_pretrained` gives the same state dict and every output bit for bit.")
    w("* Inputs from `torch.Generator().manual_seed(seed_inputs)`, drawn in the order: each camera in the "
      "batch (`rand`, then normalised), state (`randn`), tokens (`randint(0, vocab)`), then the action. "
      "ee6d / agibot_ee6d layout: xyz (B, chunk, 6) `randn * 0.1` at 0-2 and 10-12, rotations (B, chunk, "
      "12) `randn * 0.5` at 3-8 and 13-18, grippers (B, chunk, 2) `rand > 0.5` at 9 and 19. Other layouts: "
      "the non-gripper channels (B, chunk, n) `randn * 0.5`, then the gripper channels `rand > 0.5` "
      "(joint: 6 and 13; so101: 5 and 11; auto / franka: none).")
    w(f"* Training: `Generator().manual_seed({XVLA_SEED_TRAIN})` gives `t_rand_train = rand(1)` then "
      "`noise_train = randn(B, chunk, dim_action)`; these are exactly the draws of XVLAModel.forward after "
      f"`torch.manual_seed({XVLA_SEED_TRAIN})`. A line-by-line copy of XVLAModel.forward (and forward_vlm) "
      "takes them explicitly; lerobot's own `XVLAPolicy.forward(batch)` after "
      f"`torch.manual_seed({XVLA_SEED_TRAIN})` gives a bit-identical loss, t, noisy action and "
      "transformer output (checked with a forward hook) in every case.")
    w(f"* Generation: `x1_generate` from `Generator().manual_seed({XVLA_SEED_GENERATE})`; a copy of "
      "generate_actions with x1 passed in equals `predict_action_chunk(batch)` after "
      f"`torch.manual_seed({XVLA_SEED_GENERATE})` bit for bit. Steps: for i = steps..1: t = i / steps, "
      "x_t = x1 * t + action * (1 - t), action = transformer(preprocess(x_t)); x1 is reused at every step; "
      "`action` starts at 0. (0.6.1's `predict_action_chunk(batch, noise=...)` ignores `noise`.)")
    w("* Gradients: the same explicit forward with autograd on (eval mode), `sum(losses.values())."
      "backward()`; its loss is bit-identical to the no-grad one. Every trainable parameter got a "
      "gradient (X-VLA trains everything by default); rows of unused domains, soft prompts and "
      "positions are zeros.")
    w("* Tied embedding: `model.vlm.language_model.shared.weight` and `...encoder.embed_tokens.weight` "
      "are one Parameter; `named_parameters()` lists it as `model.vlm.language_model.shared.weight` "
      "(so the gradient is `grad.model.vlm.language_model.shared.weight`), while `save_pretrained` "
      "stores it as `encoder.embed_tokens.weight` (safetensors metadata maps shared -> embed_tokens).")
    w("* Every generator was run twice; all files were byte-identical.")
    w("")
    if fx:
        w("## ee6d and the shared fixture")
        w("")
        if fx.get("bit_identical"):
            w(f"`ee6d` reproduces `{fx['reference']}` bit for bit: all {fx['tensors_compared']} inputs / "
              f"outputs and {fx['weights_bit_identical']} weights.")
        else:
            d = fx["tensors_differing_max_abs_diff"]
            w(f"The inputs, t / noise / x1 and all {fx['weights_bit_identical']} weights equal "
              f"`{fx['reference']}` bit for bit, and so do the outputs of batch element 0; on this CPU the "
              "DaViT features of batch element 1 differ in the last bits, and so does everything "
              f"downstream: {len(d)} of {fx['tensors_compared']} tensors differ, max |diff| "
              + ", ".join(f"{k.split(':', 1)[1]} {v:.2e}" for k, v in sorted(d.items()))
              + ". Every other output is identical. These goldens hold this machine's values (so the "
              "gradients match them); compare with a tolerance of about 1e-4 on the loss / 1e-6 "
              "elsewhere, not bit for bit, against the shared fixture.")
        w("")
    w("## Tensors")
    w("")
    w("Shapes per case are in each `meta.json` (`inputs`, `outputs`); B batch, V views, T tokens per "
      "view, D projection_dim, L language length.")
    for group in ("inputs", "outputs"):
        w("")
        w(f"### `{group}.safetensors`")
        w("")
        w("| tensor | dtype | meaning |")
        w("|---|---|---|")
        for n, dt, what in XVLA_TENSOR_DOCS[group]:
            w(f"| `{n}` | {dt} | {what} |")
    w("")
    w("## LeRobot behaviour worth knowing")
    w("")
    w("* `resize_imgs_with_padding` is (height, width): `resize_with_pad(img, height, width, "
      "pad_value=0.0)` keeps the aspect ratio (ratio = max(w / W, h / H), sizes truncated with int()), "
      "bilinear with align_corners False and no antialias, then pads on the LEFT and TOP with 0.0 (in "
      "the normalised space). auto_noproprio: 30x36 -> 33x40 -> 15 zero rows on top -> 48x40.")
    w("* The views are the cameras present in the batch, in config order, then zero views: a configured "
      "camera missing from the batch does not keep its slot (joint_hetero: [image, image3, zeros]). "
      "A masked view skips DaViT and its features are zeros, but those zero tokens still go through "
      "aux_visual_proj (bias) and are attended to.")
    w("* BART `scale_embedding` multiplies only the text token embeddings (by sqrt(d_model)): the image "
      "tokens are concatenated after `get_input_embeddings()`. `activation_function: gelu_new` is "
      "accepted (the tanh GELU).")
    w("* use_proprio False gives a (B, 0) proprio and dim_proprio 0 (state ignored); one view gives "
      "aux_visual_inputs (B, 0, D) and runs (reshape of the empty tensor works).")
    w("* so101_bimanual needs max_state_dim 12 or 20 (see so101). auto / franka_joint7 / so101 pad the "
      "targets to 20 in `_prepare_action_targets` already; postprocess trims the output.")
    w("")
    w("## Files")
    w("")
    w(f"{total} bytes in all (this README aside).")
    w("")
    w("| file | bytes |")
    w("|---|---|")
    for p in files:
        w(f"| `{p.relative_to(out_dir)}` | {p.stat().st_size} |")
    w("")
    (out_dir / "README.md").write_text("\n".join(L))


def cmd_xvla(args) -> int:
    require_lerobot()
    import torch

    torch.use_deterministic_algorithms(True)
    out_dir = Path(args.out_dir)
    ref_path = Path(args.fixture) if args.fixture else None
    if ref_path is None:
        for cand in (XVLA_SHARED_FIXTURE, XVLA_OUT_REF / "ee6d"):
            if (cand / "outputs.safetensors").is_file():
                ref_path = cand
                break
    ref = None
    if not args.no_fixture_check:
        if ref_path is None:
            raise GoldenError("no xvla_tiny reference found; pass --fixture DIR or --no-fixture-check")
        ref = xvla_load_reference(ref_path)  # read now: OUT_DIR may be the reference's own folder
        if ref is None:
            raise GoldenError(f"{ref_path} holds no outputs.safetensors")
    out_dir.mkdir(parents=True, exist_ok=True)
    metas = {}
    ee6d = None
    for case in xvla_cases():
        if args.only and case.name not in args.only:
            continue
        print(f"case {case.name}")
        folder = out_dir / case.name
        policy = xvla_build_policy(case)
        saved = xvla_save_policy(policy, folder / "policy")
        inputs = xvla_make_inputs(case, policy)
        outputs, info = xvla_run(policy, inputs)
        if not saved["reload_state_dict_equal"]:
            raise GoldenError(f"{case.name}: from_pretrained does not restore the state dict")
        re_out, _ = xvla_run(saved["reload"], inputs)
        info["checks"]["reloaded_policy_reproduces_outputs"] = (
            set(re_out) == set(outputs) and all(bit_equal(re_out[k], outputs[k]) for k in outputs))
        if case.name == "ee6d" and ref is not None:
            info["shared_fixture"] = xvla_check_reference(ref, inputs, outputs, policy, ref_path,
                                                          args.fixture_atol)
        failed = [k for k, v in info["checks"].items() if v is False]
        if failed:
            raise GoldenError(f"{case.name}: checks failed: {failed}")
        save_st(inputs, folder / "inputs.safetensors")
        save_st(outputs, folder / "outputs.safetensors")
        meta = xvla_meta(case, policy, inputs, outputs, info, saved)
        if case.name == "so101":
            meta["so101_with_max_state_dim_32"] = xvla_so101_state32_probe()
        (folder / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
        metas[case.name] = meta
        print(f"  loss {info['loss']!r} {info['loss_terms']}; {meta['n_params']} parameters; "
              f"checks {sorted(k for k, v in info['checks'].items() if v)}")
        if case.name == "ee6d":
            ee6d = (case, policy, inputs, outputs, folder)

    if ee6d is not None and (not args.only or "vendored" in args.only):
        from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

        print("case vendored")
        case, policy, inputs, outputs, src = ee6d
        folder = out_dir / "vendored"
        vinfo = xvla_write_vendored(policy, src / "policy", folder / "policy")
        loaded = XVLAPolicy.from_pretrained(str(folder / "policy"))
        v_out, v_info = xvla_run(loaded, inputs)
        same = set(v_out) == set(outputs) and all(bit_equal(v_out[k], outputs[k]) for k in outputs)
        native_cfg = policy.config.get_florence_config().to_dict()
        vend_cfg = loaded.config.get_florence_config().to_dict()
        checks = dict(v_info["checks"])
        checks["reproduces_ee6d_outputs_and_grads"] = same
        checks["translated_florence_config_equals_native"] = native_cfg == vend_cfg
        checks["is_vendored_detected"] = vinfo["is_vendored_detected"]
        checks["remap_of_vendored_equals_native_state_dict"] = vinfo["remap_of_vendored_equals_native_state_dict"]
        failed = [k for k, v in checks.items() if v is False]
        if failed:
            raise GoldenError(f"vendored: checks failed: {failed}")
        if args.copy_vendored_io:
            shutil.copyfile(src / "inputs.safetensors", folder / "inputs.safetensors")
            shutil.copyfile(src / "outputs.safetensors", folder / "outputs.safetensors")
        meta = {
            "generator": "scripts/goldens/regenerate.py xvla (case vendored)",
            "case": "vendored",
            "description": "case ee6d's policy written in the old vendored Microsoft remote-code "
                           "Florence-2 layout (state-dict keys and florence_config); "
                           "XVLAPolicy.from_pretrained remaps it and reproduces ee6d's outputs",
            "versions": versions(),
            "same_as": "ee6d",
            "inputs_outputs": ("copied from ee6d" if args.copy_vendored_io
                               else "../ee6d/inputs.safetensors and ../ee6d/outputs.safetensors"),
            "loss_terms": v_info["loss_terms"],
            "loss": v_info["loss"],
            "checks": checks,
            "florence_config": vinfo["florence_config"],
            "vendored_state_dict_keys": vinfo["vendored_keys"],
        }
        (folder / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
        metas["vendored"] = meta
        print(f"  loss {v_info['loss']!r}; checks {sorted(k for k, v in checks.items() if v)}")

    if not args.only:
        xvla_write_readme(out_dir, metas)
    total = sum(p.stat().st_size for p in out_dir.rglob("*") if p.is_file())
    print(f"wrote {out_dir} ({total} bytes)")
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


def cmd_check_xvla_folder(args) -> int:
    """LeRobot's `XVLAPolicy.from_pretrained` opens an X-VLA folder covla wrote (`covla policy
    init --like xvla_tiny`, or a trained one) with no patch, and its loss terms, prediction and
    generated chunk on a seeded batch equal `covla policy forward`'s."""
    require_lerobot()
    import subprocess
    import tempfile

    import torch
    from safetensors.torch import load_file, save_file
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    d = Path(args.policy_dir)
    policy = XVLAPolicy.from_pretrained(str(d))
    policy.eval()
    cfg = policy.config
    g = torch.Generator().manual_seed(args.seed)
    b = args.batch
    batch = {}
    for key, feat in cfg.image_features.items():
        if key.split(".")[-1].startswith("empty_camera_"):
            continue
        c, h, w = feat.shape
        batch[key] = torch.rand(b, c, h, w, generator=g)
    if cfg.robot_state_feature is not None:
        batch["observation.state"] = torch.randn(b, cfg.robot_state_feature.shape[0], generator=g)
    if (d / "policy_preprocessor.json").is_file():
        # A trained folder: LeRobot's own saved pipeline (tokenizer from the folder, image to
        # float, ImageNet, domain id, normaliser) turns a raw observation into the batch.
        import lerobot.policies.xvla.processor_xvla  # noqa: F401  (registers the xvla steps)
        from lerobot.processor import PolicyProcessorPipeline
        from lerobot.processor.converters import (policy_action_to_transition,
                                                  transition_to_policy_action)
        pre = PolicyProcessorPipeline.from_pretrained(str(d), config_filename="policy_preprocessor.json")
        PolicyProcessorPipeline.from_pretrained(
            str(d), config_filename="policy_postprocessor.json",
            to_transition=policy_action_to_transition, to_output=transition_to_policy_action)
        obs = dict(batch)
        obs["task"] = ["put the red block in the bowl"] * b
        batch = {k: v for k, v in pre(obs).items() if torch.is_tensor(v)}
        print(f"processors {[type(s).__name__ for s in pre.steps]}; tokens "
              f"{tuple(batch['observation.language.tokens'].shape)}")
    else:
        vocab = policy.model.vlm.config.text_config.vocab_size
        batch["observation.language.tokens"] = torch.randint(0, vocab, (b, 7), generator=g)
        batch["domain_id"] = torch.randint(0, cfg.num_domains, (b,), generator=g)
    adim = cfg.output_features["action"].shape[0]
    batch["action"] = torch.randn(b, cfg.chunk_size, adim, generator=g) * 0.1
    grippers = {"ee6d": (9, 19), "joint": (6, 13)}.get(cfg.action_mode.lower(), ())
    for gi in grippers:
        if gi < adim:
            batch["action"][..., gi] = (batch["action"][..., gi] > 0).float()
    t_rand = torch.rand(1, generator=g)
    dim_action = policy.model.dim_action
    noise = torch.randn(b, cfg.chunk_size, dim_action, generator=g)
    x1 = torch.randn(b, cfg.chunk_size, dim_action, generator=g)
    with torch.no_grad():
        mi = policy._build_model_inputs(batch)
        targets = policy._prepare_action_targets(batch)
        rec = {}
        losses = xvla_train_explicit(policy.model, mi, targets, t_rand, noise, rec)
        gen = xvla_generate_explicit(policy.model, mi, x1, cfg.num_denoising_steps, {})
    want = {"loss": sum(losses.values()).reshape(1), "pred_action": rec["pred_action"],
            "generated_actions": gen, "vlm_features": rec["vlm_features"]}
    for k, v in losses.items():
        want[f"loss_{k}"] = v.reshape(1)
    with tempfile.TemporaryDirectory() as tmp:
        inp = dict(batch)
        inp["t_train"] = rec["t_train"]
        inp["noise_train"] = noise
        inp["x1_generate"] = x1
        ip, op = Path(tmp) / "in.safetensors", Path(tmp) / "out.safetensors"
        save_file({k: v.contiguous() for k, v in inp.items()}, str(ip))
        subprocess.run([args.covla, "policy", "forward", "--policy", str(d), "--inputs", str(ip),
                        "--out", str(op)], check=True)
        got = load_file(str(op))
    worst = 0.0
    for k, w in want.items():
        if k not in got:
            raise GoldenError(f"covla's output lacks `{k}`")
        rel = ((got[k].double() - w.double()).norm() / w.double().norm().clamp_min(1e-12)).item()
        worst = max(worst, rel)
        print(f"{k}: rel L2 {rel:.3e}")
        if rel > args.rtol:
            raise GoldenError(f"`{k}` differs: relative L2 {rel:.3e} > {args.rtol}")
    print(f"LeRobot {versions().get('lerobot')} opened {d} unpatched; worst relative L2 {worst:.3e}")
    return 0


def cmd_xvla_pipeline(args) -> int:
    """Copies a trained covla X-VLA folder (processors with dataset stats, its own tokenizer)
    into OUT_DIR/policy and writes OUT_DIR/pipeline.safetensors: a raw observation (u8 HWC
    images, state; the task in the metadata), the x1 of sampling, every tensor LeRobot's saved
    preprocessor makes of it (`pre.*`), and the actions of pre -> generate(x1) -> saved
    postprocessor (`actions`). covla's runner must reproduce both from the raw observation."""
    require_lerobot()
    import torch
    from safetensors.torch import save_file
    import lerobot.policies.xvla.processor_xvla  # noqa: F401  (registers the xvla steps)
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

    out = Path(args.out_dir)
    dst = out / "policy"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(args.policy_dir, dst)
    # The copy's tokenizer step names the copy's own tokenizer (covla prefers it anyway).
    pre_path = dst / "policy_preprocessor.json"
    doc = json.loads(pre_path.read_text())
    for step in doc["steps"]:
        if step["registry_name"] == "tokenizer_processor":
            step["config"]["tokenizer_name"] = str((dst / "tokenizer").resolve())
    pre_path.write_text(json.dumps(doc, indent=2))
    policy = XVLAPolicy.from_pretrained(str(dst))
    policy.eval()
    pre = PolicyProcessorPipeline.from_pretrained(str(dst), config_filename="policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(
        str(dst), config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition, to_output=transition_to_policy_action)
    cfg = policy.config
    g = torch.Generator().manual_seed(args.seed)
    b = 2
    raw, obs = {}, {}
    for key, feat in cfg.image_features.items():
        c, h, w = feat.shape
        img = torch.randint(0, 256, (b, h, w, c), generator=g, dtype=torch.uint8)
        raw[f"raw.{key}"] = img
        # LeRobot's env preprocessing: HWC u8 -> CHW float / 255.
        obs[key] = img.permute(0, 3, 1, 2).contiguous().float() / 255.0
    sd = cfg.robot_state_feature.shape[0]
    raw["raw.observation.state"] = torch.randn(b, sd, generator=g)
    obs["observation.state"] = raw["raw.observation.state"].clone()
    task = args.task
    obs["task"] = [task] * b
    batch = pre(obs)
    x1 = torch.randn(b, cfg.chunk_size, policy.model.dim_action, generator=g)
    with torch.no_grad():
        mi = policy._build_model_inputs(batch)
        actions = post(xvla_generate_explicit(policy.model, mi, x1, cfg.num_denoising_steps, {}))
    tensors = dict(raw)
    tensors["x1"] = x1
    tensors["actions"] = actions
    for k, v in batch.items():
        if torch.is_tensor(v):
            tensors[f"pre.{k}"] = v.to(torch.uint8) if v.dtype == torch.bool else v
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(out / "pipeline.safetensors"),
              metadata={"task": task, "lerobot": versions().get("lerobot", "?")})
    print(f"wrote {out}/pipeline.safetensors: {sorted(tensors)}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("smolvla", help="rebuild the tiny SmolVLA goldens")
    p.add_argument("out_dir")
    p.add_argument("--vlm-config", default=str(SMOLVLA_REF / "vlm_config.json"),
                   help="the tiny SmolVLMConfig.to_dict() (default: the repo's copy)")
    p.set_defaults(fn=cmd_smolvla)

    p = sub.add_parser("xvla", help="rebuild the tiny X-VLA goldens (one folder per case)")
    p.add_argument("out_dir")
    p.add_argument("--fixture", help="the xvla_tiny reference ee6d must reproduce bit for bit "
                                     f"(default: {XVLA_SHARED_FIXTURE} if present, else "
                                     "the repo's xvla/ee6d)")
    p.add_argument("--no-fixture-check", action="store_true",
                   help="skip the bit-for-bit comparison of ee6d with the reference")
    p.add_argument("--fixture-atol", type=float, default=0.0,
                   help="accept ee6d differences from the reference up to this (default 0: "
                        "anything but bit-identical is an error); recorded in ee6d/meta.json")
    p.add_argument("--only", action="append", default=[], metavar="CASE",
                   help="build only these cases (repeatable; vendored needs ee6d)")
    p.add_argument("--copy-vendored-io", action="store_true",
                   help="also copy ee6d's inputs/outputs into vendored/")
    p.set_defaults(fn=cmd_xvla)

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

    p = sub.add_parser("xvla-pipeline",
                       help="golden of LeRobot's saved X-VLA processors on a raw observation")
    p.add_argument("policy_dir", help="a trained covla X-VLA folder (with processors)")
    p.add_argument("out_dir")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", default="put the red block in the bowl")
    p.set_defaults(fn=cmd_xvla_pipeline)

    p = sub.add_parser("check-xvla-folder",
                       help="LeRobot opens a covla-written X-VLA folder unpatched; same numbers")
    p.add_argument("policy_dir")
    p.add_argument("--covla", default="target/release/covla", help="the covla binary")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rtol", type=float, default=1e-5)
    p.set_defaults(fn=cmd_check_xvla_folder)

    args = ap.parse_args(argv)
    try:
        return args.fn(args)
    except GoldenError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
