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
    cfg.device = "cpu"
    return cfg


def build(policy_dir, vlm_config_path, **overrides):
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    patch_hub(vlm_config_path)
    torch.manual_seed(0)
    return SmolVLAPolicy(load_config(policy_dir, **overrides))
