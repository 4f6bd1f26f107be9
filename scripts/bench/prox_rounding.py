"""Can the proximal gradient be folded into the gradient's zeroing without changing rounding?

covla's step adds rho (x - c) after backward: d = x - c, then g.addcmul_(d, rho). A fold would
write rho (x - c) into the gradient before backward and let backward accumulate onto it. This
script counts, on libtorch's CPU kernels, the elements where the two disagree bit for bit, and
checks what addcmul actually computes (one rounding of g + d * rho, i.e. a fused multiply-add).

Run with the project's own torch: .venv/bin/python scripts/bench/prox_rounding.py
"""

import torch

torch.manual_seed(0)
n = 1_000_003
for rho in (0.1, 3.7, 1e4):
    x = torch.randn(n) * 0.3
    c = x + torch.randn(n) * 1e-2
    g = torch.randn(n) * 1e-3  # what backward leaves
    d = x - c
    today = g.clone().addcmul_(d, torch.tensor(rho, dtype=torch.float64))
    r32 = torch.tensor(rho, dtype=torch.float32)
    fma = (g.double() + d.double() * r32.double()).float()  # one rounding
    two = g + d * r32  # two roundings
    # The fold: 2 (x - c) (rho / 2) written first (mse_loss_backward, one kernel, exactly
    # fl(d * rho)), then backward's in-place accumulation of g onto it.
    prefill = torch.ops.aten.mse_loss_backward(r32 / 2, x, c, 0)
    fold = prefill + g

    def differ(a):
        return int((today.view(torch.int32) != a.view(torch.int32)).sum())

    print(
        f"rho {rho:g}: of {n} elements, today's step differs from one rounding in {differ(fma)},"
        f" from two roundings in {differ(two)}, from the fold in {differ(fold)}"
    )
