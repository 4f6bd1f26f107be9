#!/usr/bin/env python3
"""Reference epsilons for covla's RDP accountant, from Google's dp-accounting.

Run by hand, never in CI: covla's build and tests only read the JSON fixture this
writes, ``crates/covla-fed/tests/fixtures/dp_accounting_reference.json``. It pins
``dp-accounting==0.6.0`` (the full pinned set is ``requirements.txt`` beside this
file).

For each case of a fixed grid it composes
``PoissonSampledDpEvent(q, GaussianDpEvent(sigma))`` ``rounds`` times in
dp-accounting's ``RdpAccountant`` with the orders covla uses, the integers 2..=256 (so
no fractional order is involved), and records ``get_epsilon(delta)``. dp-accounting
converts RDP to (epsilon, delta) with Balle et al. 2020, Prop. 12, as covla does.

Regenerate (from the repository root, with a throwaway venv outside the repo)::

    python3 -m venv /tmp/dpref-venv
    /tmp/dpref-venv/bin/pip install -r scripts/dp_reference/requirements.txt
    /tmp/dpref-venv/bin/python scripts/dp_reference/accountant_reference.py
"""

from __future__ import annotations

import json
import os
import tempfile
from importlib.metadata import version
from pathlib import Path
from typing import TypedDict

import dp_accounting

REPO = Path(__file__).resolve().parents[2]
GENERATOR = "scripts/dp_reference/accountant_reference.py"
FIXTURE = REPO / "crates/covla-fed/tests/fixtures/dp_accounting_reference.json"

PACKAGE = "dp-accounting"
PINNED_VERSION = "0.6.0"

# covla's `ORDERS` (crates/covla-fed/src/privacy.rs): the integers 2..=256.
ORDERS: list[int] = list(range(2, 257))

SAMPLING_RATES: list[float] = [0.01, 0.05, 0.1, 0.3, 0.5, 1.0]
NOISE_MULTIPLIERS: list[float] = [0.7, 1.0, 2.0, 5.0]
ROUNDS: list[int] = [1, 24, 500]
DELTAS: list[float] = [1e-5, 1e-7]
# Past the first delta, only this many rounds (keeps the grid under 100 cases).
ROUNDS_AT_OTHER_DELTAS = 24


class Case(TypedDict):
    """One fixture case: the accountant's inputs and dp-accounting's epsilon."""

    q: float
    sigma: float
    rounds: int
    delta: float
    epsilon: float


class Fixture(TypedDict):
    """The fixture file's contents."""

    generator: str
    package: str
    orders: str
    cases: list[Case]


def grid() -> list[tuple[float, float, int, float]]:
    """The (q, sigma, rounds, delta) cases.

    Every (q, sigma, rounds) at delta 1e-5, and every (q, sigma) at 24 rounds for the
    other deltas.
    """
    return [
        (q, sigma, rounds, delta)
        for delta in DELTAS
        for q in SAMPLING_RATES
        for sigma in NOISE_MULTIPLIERS
        for rounds in ROUNDS
        if delta == DELTAS[0] or rounds == ROUNDS_AT_OTHER_DELTAS
    ]


def reference_epsilon(q: float, sigma: float, rounds: int, delta: float) -> float:
    """dp-accounting's epsilon after `rounds` rounds of the Poisson-sampled Gaussian."""
    event = dp_accounting.SelfComposedDpEvent(
        dp_accounting.PoissonSampledDpEvent(q, dp_accounting.GaussianDpEvent(sigma)),
        rounds,
    )
    accountant = dp_accounting.rdp.RdpAccountant(orders=ORDERS)
    accountant.compose(event)
    return float(accountant.get_epsilon(delta))


def build() -> Fixture:
    """Computes every case of the grid."""
    cases: list[Case] = [
        Case(
            q=q,
            sigma=sigma,
            rounds=rounds,
            delta=delta,
            epsilon=reference_epsilon(q, sigma, rounds, delta),
        )
        for q, sigma, rounds, delta in grid()
    ]
    return Fixture(
        generator=GENERATOR,
        package=f"{PACKAGE}=={PINNED_VERSION}",
        orders="2..=256",
        cases=cases,
    )


def write_atomically(path: Path, text: str) -> None:
    """Writes `text` to `path` via a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        Path(tmp).chmod(0o644)  # mkstemp makes it 0600
        Path(tmp).replace(path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main() -> None:
    """Checks the installed version, then writes the fixture."""
    installed = version(PACKAGE)
    if installed != PINNED_VERSION:
        raise SystemExit(
            f"{PACKAGE} {installed} is installed, but this script pins "
            f"{PINNED_VERSION}: pip install -r scripts/dp_reference/requirements.txt"
        )
    fixture = build()
    write_atomically(FIXTURE, json.dumps(fixture, indent=2) + "\n")
    print(f"wrote {len(fixture['cases'])} cases to {FIXTURE.relative_to(REPO)}")


if __name__ == "__main__":
    main()
