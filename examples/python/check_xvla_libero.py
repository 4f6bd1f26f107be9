"""Checks libero_client.py's X-VLA LIBERO conversions (state, cameras, 20 -> 7 actions)
against LeRobot 0.6.1's own steps; needs the LeRobot venv (not grpc): python check_xvla_libero.py"""
import numpy as np, torch
from lerobot.policies.xvla.processor_xvla import XVLARotation6DToAxisAngleProcessorStep, LiberoProcessorStep
from lerobot.policies.xvla.utils import rotate6d_to_axis_angle
import importlib.util, sys, numpy as np, torch
import types; sys_mod = __import__("sys"); sys_mod.modules["grpc"] = types.ModuleType("grpc")
spec = importlib.util.spec_from_file_location("lc", str(__import__("pathlib").Path(__file__).with_name("libero_client.py")))
lc = importlib.util.module_from_spec(spec); spec.loader.exec_module(lc)
rng = np.random.default_rng(0)
r6 = rng.standard_normal((50, 6)).astype(np.float32)
a = lc.rotate6d_to_axis_angle(r6); b = rotate6d_to_axis_angle(r6)
print("axis-angle max diff", np.abs(a - b).max())
chunk = rng.standard_normal((50, 20)).astype(np.float32)
mine = lc.xvla_libero_actions(chunk)
step = XVLARotation6DToAxisAngleProcessorStep()
theirs = step({"action": torch.from_numpy(chunk)})["action"].numpy()
print("actions max diff", np.abs(mine - theirs).max(), mine.shape, theirs.shape)
# state: a rotation matrix from a random quaternion
q = rng.standard_normal(4); q /= np.linalg.norm(q)
x, y, z, w = q
R = np.array([[1-2*(y*y+z*z), 2*(x*y-z*w), 2*(x*z+y*w)], [2*(x*y+z*w), 1-2*(x*x+z*z), 2*(y*z-x*w)], [2*(x*z-y*w), 2*(y*z+x*w), 1-2*(x*x+y*y)]])
raw = {"agentview_image": rng.integers(0, 255, (8, 8, 3), dtype=np.uint8), "robot0_eye_in_hand_image": rng.integers(0, 255, (8, 8, 3), dtype=np.uint8), "robot0_eef_pos": rng.standard_normal(3)}
imgs, st = lc.xvla_libero_observation(raw, ["observation.images.image", "observation.images.image2"], R)
obs = {"observation.images.image": torch.from_numpy(raw["agentview_image"]).permute(2, 0, 1)[None].float(),
       "observation.images.image2": torch.from_numpy(raw["robot0_eye_in_hand_image"]).permute(2, 0, 1)[None].float(),
       "observation.robot_state": {"eef": {"pos": torch.tensor(raw["robot0_eef_pos"])[None].float(), "mat": torch.tensor(R)[None].float()}}}
out = LiberoProcessorStep()._process_observation(obs)
print("state max diff", np.abs(out["observation.state"][0].numpy() - st).max(), st.shape)
for k in imgs:
    mine = torch.from_numpy(imgs[k]).permute(2, 0, 1).float()
    print(k, "image equal", torch.equal(mine, out[k][0]))
