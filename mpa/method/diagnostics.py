"""Offline check of a Q model on counterfactual data it was not trained on: per state, the
candidate its weighted Q picks against the one the stored (true) returns pick.

Reported per dataset: the share of states where Q's pick collides or leaves the road within T
although a safe candidate exists (over all states, and over the states that have both), the
mean regret (true weighted return of the best candidate minus that of Q's pick), and the rank
correlation of Q and the true totals within states."""

from __future__ import annotations

import numpy as np
import torch

from mpa.method.data import load_counterfactual
from mpa.sim.rewards import Principle, PrincipleWeights


@torch.no_grad()
def selection_quality(value, data_dirs, weights=None, batch_states: int = 32, pessimism: float = 0.0) -> dict:
    """``value``: a Q model, or a list of them ranked as an ensemble (MPA's ``ensemble=N``: the
    mean of the members' weighted totals minus ``pessimism`` times their std)."""
    members = list(value) if isinstance(value, (list, tuple)) else [value]
    data = load_counterfactual(list(data_dirs))
    w = np.asarray(PrincipleWeights().as_array() if weights is None else weights, float)
    st = data["state"]
    order = np.argsort(st, kind="stable")
    bounds = np.flatnonzero(np.diff(st[order])) + 1
    groups = [g for g in np.split(order, bounds) if len(g) > 1]
    true_total = data["returns"] @ w
    unsafe = data["collided"] | (data["returns"][:, int(Principle.COLLISION)] < 0)
    picks_unsafe, regrets, corr, with_safe, mixed, mixed_unsafe = 0, [], [], 0, 0, 0
    for m in members:
        m.eval()
    for s in range(0, len(groups), batch_states):
        chunk = groups[s : s + batch_states]
        states = np.array([st[g[0]] for g in chunk])
        k = max(len(g) for g in chunk)
        plans = np.zeros((len(chunk), k, *data["plan"].shape[1:]), np.float32)
        for i, g in enumerate(chunk):
            plans[i, : len(g)] = data["plan"][g]
        totals = []  # (members, states, K) weighted totals
        for m in members:
            tokens, bev = m.scene(torch.as_tensor(data["state_images"][states]))
            q = m(tokens, bev, torch.as_tensor(data["state_features"][states]), torch.as_tensor(plans)).numpy()
            totals.append(q @ w)
        totals = np.stack(totals)
        ranked = totals.mean(0) - (pessimism * totals.std(0) if len(members) > 1 else 0.0)
        for i, g in enumerate(chunk):
            pred = ranked[i, : len(g)]
            pick = g[int(np.argmax(pred))]
            safe = ~unsafe[g]
            if safe.any():
                with_safe += 1
                picks_unsafe += bool(unsafe[pick])
                if not safe.all():  # the states where the choice decides safety
                    mixed += 1
                    mixed_unsafe += bool(unsafe[pick])
            regrets.append(float(true_total[g].max() - true_total[pick]))
            if np.std(pred) > 0 and np.std(true_total[g]) > 0:
                a, b = np.argsort(np.argsort(pred)), np.argsort(np.argsort(true_total[g]))
                corr.append(float(np.corrcoef(a, b)[0, 1]))
    return {
        "states": len(groups),
        "states_with_a_safe_candidate": with_safe,
        "unsafe_pick_rate": picks_unsafe / max(with_safe, 1),
        "mean_regret": float(np.mean(regrets)) if regrets else float("nan"),
        "rank_correlation": float(np.mean(corr)) if corr else float("nan"),
        "states_with_unsafe_candidates": int(sum(unsafe[g].any() for g in groups)),
        "states_with_safe_and_unsafe_candidates": mixed,
        "unsafe_pick_rate_where_both": mixed_unsafe / max(mixed, 1),
    }
