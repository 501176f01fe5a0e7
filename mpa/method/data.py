"""Training tables for the method's models, built from counterfactual datasets.

``load_counterfactual`` joins one or more datasets (state indices made global). Per state:
its images / ego features, the base plan and the best candidate a* (and whether a* collided).
Per transition: the state, the candidate plan and its per-principle returns."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mpa.counterfactual.shards import load_shards
from mpa.errors import InputError
from mpa.sim.rewards import Principle


def load_counterfactual(dirs: list[Path]) -> dict[str, np.ndarray]:
    if not dirs:
        raise InputError("no counterfactual dataset given")
    parts = [load_shards(d) for d in dirs]
    out: dict[str, list] = {}
    offset = 0
    for p in parts:
        for k, v in p.items():
            out.setdefault(k, []).append(v + offset if k == "state" else v)
        offset += len(p["state_ego"])
    data = {k: np.concatenate(v) for k, v in out.items()}
    if not len(data["state"]):
        raise InputError(f"counterfactual data in {', '.join(map(str, dirs))} holds no transitions")
    return data


def without_braking_check(data: dict[str, np.ndarray], dirs: list[Path]) -> dict[str, np.ndarray]:
    """``data`` with the paper's T-step returns (the discounted stored per-step rewards) in place
    of the stored ones, i.e. without the braking check's colliding step at T
    (``mpa.counterfactual.returns``). Every stored return must be that plus at most the check's
    mark on the collision principle; anything else means the data are not what this assumes."""
    from mpa.counterfactual.shards import load_manifest

    gammas = {float(load_manifest(d)["config"]["gamma"]) for d in dirs}
    if len(gammas) != 1:
        raise InputError(f"counterfactual data in {', '.join(map(str, dirs))} mix discounts {sorted(gammas)}")
    gamma = gammas.pop()
    rewards = data["rewards"].astype(np.float64)
    horizon = rewards.shape[1]
    plain = (rewards * gamma ** np.arange(horizon)[None, :, None]).sum(1)
    extra = data["returns"] - plain
    mark = -(gamma**horizon)
    col = int(Principle.COLLISION)
    others = np.delete(extra, col, axis=1)
    marked = np.isclose(extra[:, col], mark, atol=1e-4)
    if np.abs(others).max(initial=0.0) > 1e-3 or not (marked | np.isclose(extra[:, col], 0.0, atol=1e-4)).all():
        raise InputError(
            f"counterfactual data in {', '.join(map(str, dirs))}: stored returns are not the discounted rewards"
            " plus the braking check's mark"
        )
    return {**data, "returns": plain.astype(data["returns"].dtype)}


def per_state(data: dict[str, np.ndarray], weights=None) -> dict[str, np.ndarray]:
    """(S, ...) per-state table: base_plan, best, best_safe, base_safe, has_transitions.

    ``best`` is a* of the state: with ``weights`` the stored transition with the largest
    weighted return among those that neither collide nor leave the drivable area within the T
    steps of their returns (so a* follows the selection weights, not those the beam search
    ranked by); without, the a* stored at generation. ``best_safe``: that a* is safe.
    ``base_safe``: the state's base plan is among its transitions, and safe (the same test)."""
    s = data["state"]
    n = len(data["state_ego"])
    horizon = data["plan"].shape[1]
    base = np.zeros((n, horizon, 2), np.float32)
    best = np.zeros((n, horizon, 2), np.float32)
    base[s] = data["base_plan"]
    has = np.zeros(n, bool)
    has[s] = True
    safe = np.zeros(n, bool)
    # collides or leaves the drivable area within the T steps of its return
    unsafe = data["collided"] | (data["returns"][:, int(Principle.COLLISION)] < 0)
    if weights is None:
        best[s] = data["best"]
        is_best = np.abs(data["plan"] - data["best"]).sum((1, 2)) < 1e-4
        np.logical_or.at(safe, s[is_best & ~data["collided"]], True)
    else:
        totals = np.where(unsafe, -np.inf, data["returns"] @ np.asarray(weights, float))
        order = np.lexsort((-totals, s))  # by state, best first
        first = order[np.unique(s[order], return_index=True)[1]]
        best[s[first]] = data["plan"][first]
        safe[s[first]] = np.isfinite(totals[first])
    is_base = np.abs(data["plan"] - data["base_plan"]).max((1, 2)) < 1e-3
    base_safe = np.zeros(n, bool)
    base_safe[s[is_base & ~unsafe]] = True
    return {"base_plan": base, "best": best, "best_safe": safe & has, "base_safe": base_safe, "has_transitions": has}


def state_table(state: np.ndarray) -> np.ndarray:
    """(S, K) the transition indices of each state that has any, in stored order, padded with
    -1 to the largest count K (states in increasing id)."""
    state = np.asarray(state)
    order = np.argsort(state, kind="stable")
    ids, first, counts = np.unique(state[order], return_index=True, return_counts=True)
    table = np.full((len(ids), counts.max() if len(ids) else 0), -1, np.int64)
    col = np.arange(len(order)) - np.repeat(first, counts)  # rank of each transition within its state
    table[np.repeat(np.arange(len(ids)), counts), col] = order
    return table


@torch.no_grad()
def batched(fn, arrays: list[np.ndarray], batch_size: int = 64) -> np.ndarray:
    """fn over aligned numpy arrays in batches (torch in, numpy out)."""
    outs = []
    for s in range(0, len(arrays[0]), batch_size):
        outs.append(fn(*[torch.as_tensor(a[s : s + batch_size]) for a in arrays]).cpu().numpy())
    return np.concatenate(outs)
