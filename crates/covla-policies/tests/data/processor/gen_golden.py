"""Expected normaliser outputs from LeRobot 0.6.1 (run with the lerobot venv; not run by tests).

    /work/lerobot-venv/bin/python gen_golden.py ../smolvla_tiny/processor golden.safetensors
"""
import json, sys
import torch
from safetensors.torch import load_file, save_file
from lerobot.processor.normalize_processor import NormalizerProcessorStep, UnnormalizerProcessorStep

src, out_path = sys.argv[1], sys.argv[2]
torch.manual_seed(0)

def step_from(json_name, cls, norm_map=None, state=None):
    cfg = json.load(open(f"{src}/{json_name}"))
    s = [x for x in cfg["steps"] if x["registry_name"].endswith("normalizer_processor")][0]
    c = dict(s["config"])
    if norm_map is not None:
        c["norm_map"] = norm_map
    step = cls(**c)
    step.load_state_dict(state if state is not None else load_file(f"{src}/{s['state_file']}"))
    return step

out = {}
state = torch.randn(2, 6) * 3 + 2
action = torch.randn(2, 3, 5) * 4
image = torch.rand(2, 3, 48, 64)
out.update({"in.state": state, "in.action": action})

pre = step_from("policy_preprocessor.json", NormalizerProcessorStep)
obs = pre._normalize_observation({"observation.state": state, "observation.images.top": image}, inverse=False)
out["pre.state"] = obs["observation.state"]
assert obs["observation.images.top"] is image  # IDENTITY: returned as is
image = image[:, :, :4, :4]
out["pre.action"] = pre._normalize_action(action, inverse=False)

post = step_from("policy_postprocessor.json", UnnormalizerProcessorStep)
out["post.action"] = post._normalize_action(action, inverse=True)

# MIN_MAX on the fixture's state stats (min 0, max 1).
mm = step_from("policy_preprocessor.json", NormalizerProcessorStep,
               norm_map={"VISUAL": "IDENTITY", "STATE": "MIN_MAX", "ACTION": "MEAN_STD"})
out["minmax.state"] = mm._normalize_observation({"observation.state": state}, inverse=False)["observation.state"]
out["minmax.state_inv"] = mm._normalize_observation({"observation.state": state}, inverse=True)["observation.state"]

# Quantile modes and MIN_MAX with one zero-width dimension (the eps substitution).
lo = torch.tensor([-1.0, 0.0, 2.0, 0.5, -3.0])
hi = torch.tensor([1.0, 2.0, 2.0, 1.5, 3.0])
custom = {"action.min": lo, "action.max": hi, "action.q01": lo, "action.q99": hi,
          "action.q10": lo * 0.5, "action.q90": hi * 0.5}
for k, v in custom.items():
    out["stats." + k] = v
for mode in ["MIN_MAX", "QUANTILES", "QUANTILE10"]:
    st = step_from("policy_postprocessor.json", UnnormalizerProcessorStep,
                   norm_map={"ACTION": mode}, state=dict(custom))
    out[f"{mode}.action_inv"] = st._normalize_action(action, inverse=True)
    out[f"{mode}.action_fwd"] = st._normalize_action(action, inverse=False)
save_file({k: v.clone().contiguous() for k, v in out.items()}, out_path)
print(sorted(out))
