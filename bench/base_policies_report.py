"""Base-policy report (issue 5): open-loop L2 on held-out frames, L2 along the policies' own
closed-loop rollouts (the paper's Figure 2) and closed-loop HUGSIM metrics per split.

    python -m bench.base_policies_report --seed 0

Writes docs/base_policies.md, docs/figures/base_policies_*.png and bench/results_base_policies.json.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]
SPLITS = ("in_domain", "unseen", "safety_critical")


def _episode(args):
    name, scene_path, seed = args
    import torch

    torch.set_num_threads(1)  # one process per core: no thread oversubscription
    from mpa.episodes.runner import run_episode
    from mpa.geometry import world_to_ego
    from mpa.registry import make_agent
    from mpa.scene.io import load_scene

    scene = load_scene(scene_path)
    rec = run_episode(scene, make_agent(name), seed=seed, agent_name=name)
    a = rec.arrays
    # L2 of the 3 s waypoint against the expert drive's position 3 s after the same time,
    # expressed in the current ego frame, as the rollout goes on
    log = scene.ego_log
    from mpa.policies.dataset import drive_length

    n_drive = drive_length(log)
    errs, by_h = [], []
    t_star = 0
    for t in range(rec.num_steps):
        # the expert's time at the point of its drive nearest to where the policy is now (kept
        # monotonic), so that the comparison is about the plan, not about being late or early
        d = np.linalg.norm(log[t_star:n_drive, :2] - a.ego_state[t, :2], axis=1)
        t_star = t_star + int(np.argmin(d)) if len(d) else t_star
        ks = np.minimum(t_star + 2 * np.arange(1, 7), len(log) - 1)
        expert = world_to_ego(log[None, ks, :2], a.ego_state[t, :3][None])[0]
        e = np.linalg.norm(a.plan[t] - expert, axis=-1)
        errs.append(float(e[-1]))
        by_h.append(e[[1, 3, 5]])
    return name, scene.id, rec.meta["metrics"], errs, np.mean(by_h, axis=0).tolist()


def main(
    seed: int = typer.Option(0, help="seed of the closed-loop episodes"),
    workers: int = typer.Option(2, help="processes"),
    data: Path = Path("data"),
) -> None:
    import multiprocessing

    from mpa.policies.dataset import load_dataset
    from mpa.policies.models import load_policy
    from mpa.policies.train import open_loop_l2
    from mpa.scene.catalog import list_scenes
    from mpa.training import loss_curve_png as _loss_png

    names = ("ad-mlp", "ltf", "vad")
    for n in names:  # loss curves, also copied next to the report
        hist = json.loads((REPO / "assets" / "policies" / n / "history.json").read_text())
        _loss_png(hist, REPO / "assets" / "policies" / n / "loss.png", n)
        _loss_png(hist, REPO / "docs" / "figures" / f"base_policies_loss_{n}.png", n)
    val = load_dataset(data / "val.zarr")
    results: dict = {"open_loop_l2": {}, "closed_loop": {}, "rollout_l2": {}}
    for n in names:
        pol = load_policy(REPO / "assets" / "policies" / n)
        l2 = open_loop_l2(pol, val)
        results["open_loop_l2"][n] = {"1s": float(l2[1]), "2s": float(l2[3]), "3s": float(l2[5])}
        t0 = time.perf_counter()
        for _ in range(20):
            pol.predict(val["images"][:1], val["ego"][:1])
        results.setdefault("latency_ms", {})[n] = 1e3 * (time.perf_counter() - t0) / 20
    entries = [e for e in list_scenes() if e["split"] in SPLITS]
    jobs = [(n, e["path"], seed) for n in names for e in entries]
    split_of = {}
    for e in entries:
        split_of.setdefault(Path(e["path"]).name, []).append(e["split"])
    import os

    os.environ["NUMBA_NUM_THREADS"] = "1"  # inherited by the spawned workers
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        outs = list(pool.map(_episode, jobs))
    for n in names:
        per_split = {}
        curves = []
        horizon = []
        for name, sid, m, errs, hz in outs:
            if name != n:
                continue
            curves.append(errs)
            horizon.append(hz)
            for sp in split_of.get(sid, []):
                per_split.setdefault(sp, []).append(m)
        results["closed_loop"][n] = {
            sp: {k: float(np.mean([m[k] for m in ms])) for k in ms[0]} for sp, ms in per_split.items()
        }
        length = max(len(c) for c in curves)
        mat = np.full((len(curves), length), np.nan)
        for i, c in enumerate(curves):
            mat[i, : len(c)] = c
        results["rollout_l2"][n] = np.nanmean(mat[:, :80], axis=0).tolist()
        h = np.mean(horizon, axis=0)
        results.setdefault("closed_loop_l2", {})[n] = {"1s": float(h[0]), "2s": float(h[1]), "3s": float(h[2])}
    (REPO / "bench" / "results_base_policies.json").write_text(json.dumps(results, indent=1))
    _figures(results)
    _report(results)
    print(json.dumps({k: results[k] for k in ("open_loop_l2", "latency_ms")}, indent=1))


COLORS = {"ad-mlp": "#c83c28", "ltf": "#2878c8", "vad": "#28a03c"}


def _plot(series: dict[str, list[float]], path: Path, title: str, xlabel: str, xs=None) -> None:
    """One line per series (``NAME closed``: dashed, the colour of NAME) on labelled axes (metres)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for name, values in series.items():
        v = np.asarray(values, float)
        x = np.arange(len(v)) if xs is None else np.asarray(xs)
        base = name.removesuffix(" closed")
        ax.plot(x, v, "--" if name.endswith(" closed") else "-", color=COLORS.get(base, "black"), lw=1.8, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("L2 [m]")
    ax.set_ylim(bottom=0)
    if xs is not None:
        ax.set_xticks(xs)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2, frameon=False)
    ax.set_title(title, fontsize=10)
    from mpa.storage.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")


def _figures(r: dict) -> None:
    fig = REPO / "docs" / "figures"
    _plot(
        {n: [v["1s"], v["2s"], v["3s"]] for n, v in r["open_loop_l2"].items()},
        fig / "base_policies_open_loop_l2.png",
        "open-loop L2 at 1/2/3 s (held-out frames)",
        "horizon [s]",
        xs=[1, 2, 3],
    )
    series = {}
    for n in r["open_loop_l2"]:
        series[n] = [r["open_loop_l2"][n][k] for k in ("1s", "2s", "3s")]
        series[f"{n} closed"] = [r["closed_loop_l2"][n][k] for k in ("1s", "2s", "3s")]
    _plot(
        series,
        fig / "base_policies_l2_by_horizon.png",
        "L2 by horizon: open loop (solid) vs along own rollouts (dashed)",
        "horizon [s]",
        xs=[1, 2, 3],
    )
    _plot(
        {n: v for n, v in r["rollout_l2"].items()},
        fig / "base_policies_closed_loop_l2.png",
        "L2 of the 3 s waypoint vs the expert, along the own rollout",
        "rollout step (0.25 s each)",
    )


DESIGN = """Three policies trained by imitation of the expert drives (open loop, L2 on the 6 waypoints,
no closed-loop data), behind one interface (`mpa.policies.models.BasePolicy`: `predict` for
batches, `encode` for the adapter, normalizers inside the policy):

- `ad-mlp`: ego status, 2 s of pose history, the route command and 5 route landmarks -> MLP.
- `ltf`: a small CNN per camera (six 48 x 84 views) -> image tokens; 8 x 8 learned BEV queries
  cross-attend them (a BEV latent) with an auxiliary BEV-semantics head (drivable, lanes, route,
  vehicles, pedestrians, ego; BCE against the ground-truth raster); pooled BEV + ego -> waypoints.
- `vad`: the same backbone; 8 agent and 8 map queries decode the tokens (auxiliary box and
  lane-piece losses with Hungarian matching); a planning query attends to them -> waypoints.

Data: `mpa dataset build --seed 0` renders the train split (town A; 54 scenes for training,
6 held out for open-loop validation), every second expert frame. Training: `mpa train base NAME
--seed 0` (AdamW, cosine schedule; ad-mlp 60 epochs in about 1 minute, ltf / vad 30 epochs in
about 7 minutes each on this CPU). Checkpoints: `assets/policies/NAME/{model.safetensors,
config.json, loss.png}`. Closed loop: every scene of the in-domain, unseen and safety-critical
splits, seed 0, the policy's plan executed through the iLQR tracker.
"""


def _report(r: dict) -> None:
    lines = [
        "# Base policies: the open-loop / closed-loop gap",
        "",
        DESIGN,
        "Command: `python -m bench.base_policies_report --seed 0` (after building the dataset and training the three).",
        "",
        "## Open loop (held-out frames of the train town)",
        "",
        "| policy | L2 1 s | L2 2 s | L2 3 s | inference, batch 1 |",
        "|---|---|---|---|---|",
    ]
    for n, v in r["open_loop_l2"].items():
        lines.append(f"| {n} | {v['1s']:.2f} m | {v['2s']:.2f} m | {v['3s']:.2f} m | {r['latency_ms'][n]:.1f} ms |")
    lines += [
        "",
        "![open-loop L2](figures/base_policies_open_loop_l2.png)",
        "",
        "## Closed loop (HUGSIM metrics x100, mean over the split's scenes)",
        "",
        "| policy | split | RC | NC | DAC | TTC | COM | HDScore |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for n, per in r["closed_loop"].items():
        for sp in SPLITS:
            if sp in per:
                m = per[sp]
                lines.append(
                    f"| {n} | {sp} | {m['rc']:.1f} | {m['nc']:.1f} | {m['dac']:.1f} | {m['ttc']:.1f} | {m['com']:.1f} | {m['hdscore']:.1f} |"
                )
    lines += [
        "",
        "## L2 by horizon: open loop vs along the policies' own rollouts (the paper's Figure 2)",
        "",
        "Closed loop, at every step the plan is compared with the expert drive from the expert state nearest to the "
        "ego (so that being late or early does not count), in the current ego frame. Open-loop frames start on the "
        "expert's own states; in closed loop the policy meets the states its own errors led to.",
        "",
        "| policy | open 1 s | open 2 s | open 3 s | closed 1 s | closed 2 s | closed 3 s |",
        "|---|---|---|---|---|---|---|",
    ]
    for n in r["open_loop_l2"]:
        o, c = r["open_loop_l2"][n], r["closed_loop_l2"][n]
        lines.append(
            f"| {n} | {o['1s']:.2f} | {o['2s']:.2f} | {o['3s']:.2f} | {c['1s']:.2f} | {c['2s']:.2f} | {c['3s']:.2f} |"
        )
    lines += [
        "",
        "![L2 by horizon](figures/base_policies_l2_by_horizon.png)",
        "",
        "![closed-loop L2 along the rollout](figures/base_policies_closed_loop_l2.png)",
        "",
        "## Training curves",
        "",
        "| ad-mlp | ltf | vad |",
        "|---|---|---|",
        "| ![](figures/base_policies_loss_ad-mlp.png) | ![](figures/base_policies_loss_ltf.png) | ![](figures/base_policies_loss_vad.png) |",
        "",
    ]
    (REPO / "docs" / "base_policies.md").write_text("\n".join(lines))


def render_only() -> None:
    """Rebuild the figures and the page from bench/results_base_policies.json."""
    from mpa.training import loss_curve_png as _loss_png

    r = json.loads((REPO / "bench" / "results_base_policies.json").read_text())
    for n in r["open_loop_l2"]:
        hist = json.loads((REPO / "assets" / "policies" / n / "history.json").read_text())
        _loss_png(hist, REPO / "docs" / "figures" / f"base_policies_loss_{n}.png", n)
    _figures(r)
    _report(r)


if __name__ == "__main__":
    typer.run(main)
