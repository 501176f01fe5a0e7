"""How well the Q model sees each town: the BEV raster its frozen encoder (LTF's camera backbone,
BEV lift and BEV-semantics head) predicts from the six cameras, against the true raster, on the
expert's states of scenes of each split. Per channel (drivable, lanes, route, vehicles,
pedestrians, ego), over all cells of all frames: the AUC of the predicted probabilities for the
true cells, and the mean probability on true and on false cells. The Q model reads this raster along every
candidate plan (its cost-map lookups), so a channel that fails in a town fails its values there.

    python -m bench.bench_bev_transfer --value out/r3/models/value-final --split in_domain \
        --split unseen --scenes 10 --stride 8 --seed 0
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]


def _bce(p: np.ndarray, t: np.ndarray) -> float:
    """Mean binary cross-entropy of probabilities ``p`` for 0/1 ``t`` (p kept in [1e-6, 1 - 1e-6])."""
    p = np.clip(np.asarray(p, float), 1e-6, 1 - 1e-6)
    t = np.asarray(t) > 0
    return float(-np.where(t, np.log(p), np.log(1 - p)).mean())


def raster_agreement(predicted: np.ndarray, true: np.ndarray, channels: tuple[str, ...]) -> dict:
    """Per channel, over all frames and cells of ``predicted`` (N, C, S, S) probabilities and
    ``true`` (N, C, S, S) 0/1: the AUC of the probabilities for the true cells against the
    others (the share of (true, false) cell pairs ordered right, ties half: the head is trained
    with BCE on rare cells, so its probabilities rank well before they pass 0.5), the mean
    probability on true and on false cells, the true cells' share (NaN where a channel has
    no true or no false cell), the BCE and the BCE of the per-cell prior of these frames."""
    from scipy.stats import rankdata

    out = {}
    for i, name in enumerate(channels):
        p, t = predicted[:, i].ravel().astype(float), true[:, i].ravel() > 0
        n_true, n_false = int(t.sum()), int((~t).sum())
        if n_true and n_false:  # Mann-Whitney U from the tie-averaged ranks
            auc = (rankdata(p)[t].sum() - n_true * (n_true + 1) / 2) / (n_true * n_false)
        else:
            auc = float("nan")
        out[name] = {
            "auc": float(auc),
            "probability_on_true": float(p[t].mean()) if n_true else float("nan"),
            "probability_on_false": float(p[~t].mean()) if n_false else float("nan"),
            "true_share": float(t.mean()),
            # how much the map changes from frame to frame: the mean over cells of the std over
            # frames, predicted and true (a head that outputs one prior map has ~0)
            "frame_std_predicted": float(predicted[:, i].std(0).mean()),
            "frame_std_true": float(true[:, i].astype(float).std(0).mean()),
            # the raster's BCE, and that of the best map that ignores the cameras: each cell's
            # true share over these frames (a head that learned only the prior scores about this)
            "bce": _bce(predicted[:, i], true[:, i]),
            "prior_bce": _bce(np.broadcast_to(true[:, i].mean(0), true[:, i].shape), true[:, i]),
        }
    return out


def load_value(value: Path):
    """(the Q model of ``value``, the suite's scene entries); a clear error (exit 2) for a
    checkpoint or scene manifest that cannot be read. ``value`` may be a perception checkpoint
    (``mpa train perception``): then a Q model holding it as its encoder (only the encoder is read)."""
    from mpa.errors import MPAError
    from mpa.method.checkpoint import load_model
    from mpa.method.qmodel import QConfig, QModel
    from mpa.policies.perception import KIND, load_perception
    from mpa.scene.catalog import list_scenes
    from mpa.storage.jsonfile import read_json

    try:
        if read_json(Path(value) / "config.json", "checkpoint configuration", kind=dict).get("kind") == KIND:
            perception = load_perception(value, device="cpu")
            q = QModel(QConfig.for_perception(perception.cfg)).eval()
            q.encoder.load_state_dict(perception.state_dict())
            return q, list_scenes()
        return load_model(value, "value", device="cpu"), list_scenes()
    except MPAError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def split_scenes(entries: list[dict], split: str, limit: int) -> list[dict]:
    """``limit`` built scenes of ``split``, spread over the layouts."""
    from mpa.scene.catalog import spread

    rows = [e for e in entries if e["split"] == split and e["built"]]
    if not rows:
        raise typer.BadParameter(f"split {split!r}: no built scenes (mpa scenes build)")
    return spread(rows, limit)


def expert_states(q, rows: list[dict], stride: int) -> dict[str, np.ndarray]:
    """At every ``stride``-th expert state of each scene of ``rows``: the Q model's frozen BEV
    latent ``latents`` (N, C, G, G), its raster probabilities ``probabilities`` (N, 6, S, S),
    the true raster ``true`` (N, 6, S, S) and each state's scene index ``scene`` (N,)."""
    import torch

    from mpa.policies.dataset import scene_samples
    from mpa.scene.io import load_scene

    grid = q.cfg.bev_grid
    latents, probabilities, true, scene = [], [], [], []
    for i, e in enumerate(rows):
        for s in scene_samples(load_scene(e["path"]), tuple(q.cfg.image_hw), stride):
            with torch.no_grad():  # one world at a time, as the agent encodes
                bev, logits = q.encoder(torch.as_tensor(s["images"][None]))
            latents.append(bev.transpose(1, 2).reshape(1, -1, grid, grid)[0].numpy())
            probabilities.append(torch.sigmoid(logits)[0].numpy())
            true.append(s["bev"])
            scene.append(i)
    return {
        "latents": np.stack(latents),
        "probabilities": np.stack(probabilities),
        "true": np.stack(true),
        "scene": np.array(scene),
    }


def main(
    value: Path = typer.Option(
        ..., help="a Q checkpoint folder (its frozen encoder is read) or a perception checkpoint"
    ),
    split: list[str] = typer.Option(["in_domain", "unseen"], "--split", help="scene splits to compare (repeat)"),
    scenes: int = typer.Option(10, min=1, help="scenes per split, spread over the layouts"),
    stride: int = typer.Option(8, min=1, help="an expert state every this many steps"),
    seed: int = typer.Option(0, help="unused: the check is deterministic (kept for the CLI rule)"),
    cores: int = typer.Option(1, min=1, max=256, help="cores this check may use (torch's threads)"),
    out: Path = typer.Option(REPO / "bench" / "results_bev_transfer.json", help="where the numbers go"),
) -> None:
    from mpa.threads import configure

    configure(cores)  # before torch loads
    from mpa.sim.observers import BEVRasterObserver
    from mpa.storage.atomic import write_text

    q, entries = load_value(value)
    channels = BEVRasterObserver.CHANNELS
    results: dict = {}
    for name in split:
        chosen = split_scenes(entries, name, scenes)
        states = expert_states(q, chosen, stride)
        predicted, true = states["probabilities"], states["true"]
        agreement = raster_agreement(predicted, true, channels)
        results[name] = {"scenes": [e["id"] for e in chosen], "frames": len(true), "channels": agreement}
        print(f"{name}: {len(chosen)} scenes, {len(true)} frames", flush=True)
        for ch, m in agreement.items():
            print(
                f"  {ch:12s} AUC {m['auc']:.3f}  p on true {m['probability_on_true']:.3f}  "
                f"on false {m['probability_on_false']:.3f}  (true share {m['true_share']:.3f}; std over "
                f"frames {m['frame_std_predicted']:.3f} predicted, {m['frame_std_true']:.3f} true)",
                flush=True,
            )
    command = "python -m bench.bench_bev_transfer " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    write_text(out, json.dumps({"command": command, "value": str(value), "results": results}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    typer.run(main)
