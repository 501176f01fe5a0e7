"""Training of the adapter, the Q model and the baselines on counterfactual data, all through
the generic trainer (`mpa.training.fit`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from mpa.errors import InputError
from mpa.method.adapter import AdapterConfig, ResidualAdapter
from mpa.method.baselines import BASELINES, DiffusionPlanner, DiffusionPlannerConfig
from mpa.method.checkpoint import load_model, save_model
from mpa.method.data import batched, load_counterfactual, per_state, state_table, without_braking_check
from mpa.method.qmodel import QConfig, QModel
from mpa.sim.rewards import PrincipleWeights, check_weights
from mpa.training import TrainConfig, fit, is_main_process, loss_curve_png
from mpa.training.state import Resume


def _identity(kind: str, extra: dict, data_dirs) -> dict:
    """What a training state must match besides its configuration: the run's settings and its
    data by content (each dataset's manifest hash: the manifest lists every shard's content
    digest), so that data made again differently is never trained on from a state of the old.
    (Manifests written before the digests hold only counts: equal counts over other arrays passed.)"""
    from mpa.provenance import data_fingerprint

    return {"kind": kind, **extra, "data": [data_fingerprint(d) for d in data_dirs]}


def _done(info: dict, clock: Resume) -> dict:
    if is_main_process():
        clock.remove()  # the checkpoint is written: the state file has served
    return info


def _finish(model, out: Path, history: list[dict], title: str, extra: dict, clock: Resume) -> dict:
    info = {**extra, "epochs_run": len(history), "minutes": clock.minutes(), "history": history}
    if not is_main_process():
        return info
    save_model(model, out, info)
    loss_curve_png(history, out / "loss.png", title)
    (out / "history.json").write_text(json.dumps(history, indent=1))
    return info


BC_TARGETS = ("a-star", "base-if-safe")  # what the policy baselines imitate (train_baseline)


def _a_star_table(data: dict, weights) -> tuple[tuple[float, ...], dict]:
    """The checked a* weights (default 1 / 1 / 20 / 1) and the per-state table they choose a* by."""
    weights = check_weights(PrincipleWeights.default_tuple() if weights is None else weights, "a* weights")
    return weights, per_state(data, np.asarray(weights))


def _policy_folder(base: str | Path) -> Path:
    """The checkpoint folder of base policy ``base`` (a name under assets/policies or a folder)."""
    from mpa.policies.agent import policy_assets

    folder = Path(base) if Path(base).is_dir() else policy_assets() / str(base)
    if not (folder / "config.json").is_file():
        raise InputError(f"no base policy checkpoint {base!r} (looked in {folder})")
    return folder


def base_encoding(policy, images: np.ndarray, ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frozen base policy on stored states (images (S, 6, H, W, 3), ego features (S, D)):
    its scene latent (S, L) and base plan (S, horizon, 2), float32, exactly as at deployment."""

    def encode(i, e):
        out = policy.forward(i, e)
        return torch.cat([out["latent"], out["waypoints"].flatten(1)], -1)

    out = batched(encode, [images, ego])
    latent_dim = policy.cfg.latent_dim
    plan = out[:, latent_dim:].reshape(-1, policy.cfg.horizon, 2)
    return out[:, :latent_dim].astype(np.float32), plan.astype(np.float32)


def _base_policy(base: str | Path):
    from mpa.policies.models import load_policy

    folder = _policy_folder(base)
    return load_policy(folder, device="cpu"), folder


def train_adapter(
    base: str | Path,
    data_dirs: list[Path],
    out: Path,
    cfg: TrainConfig = TrainConfig(epochs=60, batch_size=64, lr=1e-3),
    adapter_cfg: AdapterConfig | None = None,
    progress=None,
    weights=None,
    device: str = "auto",
    braking_check: bool = True,
    resume: Path | None = None,
) -> dict:
    """The residual adapter of one base policy, on the states whose best candidate a* (largest
    weighted return among the non-colliding stored candidates) exists. ``weights``: the
    principle weights of that choice (default 1 / 1 / 20 / 1; recorded in the checkpoint), the
    same the agent is to select with. ``braking_check`` False: a* is chosen by the plain T-step
    returns of data generated with ``--tail`` (the same states and candidates, without the mark).
    The frozen base policy gives the scene encoding and the base plan (recomputed from the
    stored features, exactly as at deployment). ``resume``: the training state file (an
    interrupted run goes on from it; see `mpa.training.state`)."""
    clock = Resume(None if resume is None else Path(resume))
    torch.manual_seed(cfg.seed)
    data = load_counterfactual(data_dirs)
    if not braking_check:
        data = without_braking_check(data, [Path(d) for d in data_dirs])
    weights, table = _a_star_table(data, weights)
    keep = np.flatnonzero(table["best_safe"])
    if len(keep) < 2:
        raise InputError(f"{', '.join(map(str, data_dirs))}: fewer than 2 states with a safe best candidate")
    policy, folder = _base_policy(base)
    ego = data["state_features"][keep]
    latent, base_plan = base_encoding(policy, data["state_images"][keep], ego)
    best = table["best"][keep]
    acfg = adapter_cfg or AdapterConfig(base=policy.cfg.name, latent_dim=policy.cfg.latent_dim)
    model = ResidualAdapter(acfg)
    model.set_normalizer(ego, base_plan, best - base_plan)
    arrays = {"latent": latent, "ego": ego, "base_plan": base_plan, "best": best}
    extra = {
        "base": str(folder),
        "data": [str(d) for d in data_dirs],
        "states": int(len(keep)),
        "config": cfg.__dict__,
        "a_star_weights": list(weights),  # the principle weights that chose each state's a*
        "braking_check": braking_check,
    }
    clock.identity = _identity("adapter", extra, data_dirs)  # a state of other data or weights is refused
    history = fit(model, len(keep), _rows(arrays), cfg, progress=progress, device=device, resume=clock)
    return _done(_finish(model, out, history, f"adapter ({policy.cfg.name})", extra, clock), clock)


def _is_perception(encoder: str | Path) -> bool:
    """Whether ``encoder`` is a perception checkpoint folder (else: an ltf policy)."""
    from mpa.policies.perception import KIND
    from mpa.storage.jsonfile import read_json

    config = Path(encoder) / "config.json"
    return config.is_file() and read_json(config, "checkpoint configuration", kind=dict).get("kind") == KIND


def _value_with_encoder(encoder: str | Path, q_cfg: QConfig | None) -> tuple[QModel, Path]:
    """A fresh Q model holding the frozen scene encoder ``encoder``: an ltf policy (a name under
    assets/policies or a folder) or a perception checkpoint folder (``mpa train perception``)."""
    from mpa.policies.perception import load_perception

    if _is_perception(encoder):
        perception = load_perception(encoder, device="cpu")
        qc = q_cfg or QConfig.for_perception(perception.cfg)
        if qc.encoder != "perception" or qc.perception() != perception.cfg:
            raise InputError(f"{encoder}: the perception's settings are not those of the Q model's encoder")
        model = QModel(qc)
        model.encoder.load_state_dict(perception.state_dict())
        return model, Path(encoder)
    policy, folder = _base_policy(encoder)
    if policy.cfg.name != "ltf":
        raise InputError(f"the Q model's frozen encoder comes from an ltf checkpoint, {folder} is {policy.cfg.name}")
    qc = q_cfg or QConfig(image_hw=tuple(policy.cfg.image_hw), token_dim=policy.cfg.width, bev_grid=policy.cfg.bev_grid)
    model = QModel(qc)
    model.encoder.load_from_policy(policy)
    return model, folder


def train_value(
    data_dirs: list[Path],
    out: Path,
    cfg: TrainConfig = TrainConfig(epochs=12, batch_size=256, lr=1e-3),
    encoder: str | Path = "ltf",
    q_cfg: QConfig | None = None,
    progress=None,
    collision_weight: float = 0.0,
    device: str = "auto",
    braking_check: bool = True,
    resume: Path | None = None,
    init: Path | None = None,
    within_state_weight: float = 0.0,
) -> dict:
    """The Q model on every stored transition (colliding ones included: they teach the
    collision head). The frozen encoder's tokens are computed once per state. ``braking_check``
    False: it learns the plain T-step returns of data generated with ``--tail``. ``resume``: as
    for `train_adapter`. ``init``: a Q checkpoint folder whose weights the training starts from
    (a fine-tune, recorded in the config); its model settings are kept. ``within_state_weight``
    > 0: batches of whole states (about ``batch_size`` transitions each) and the loss on each
    candidate's difference from its state's mean added with this weight (``QModel.grouped_losses``)."""
    clock = Resume(None if resume is None else Path(resume))
    torch.manual_seed(cfg.seed)
    data = load_counterfactual(data_dirs)
    if not braking_check:
        data = without_braking_check(data, [Path(d) for d in data_dirs])
    if init is not None:
        model = load_model(init, "value", device="cpu")  # a fine-tune keeps its own encoder's weights
        folder = Path(encoder) if _is_perception(encoder) else _policy_folder(encoder)  # recorded, not loaded
    else:
        model, folder = _value_with_encoder(encoder, q_cfg)
    model.eval()
    tokens, bev = [], []
    for i in range(0, len(data["state_images"]), 64):  # the frozen encoder, once per state
        t, b = model.scene(torch.as_tensor(data["state_images"][i : i + 64]))
        tokens.append(t.numpy())
        bev.append(b.numpy().astype(np.float16))
    tokens, bev = np.concatenate(tokens), np.concatenate(bev)
    if init is None:  # a fine-tune keeps the normalizer its weights were trained with
        model.set_normalizer(data["state_features"], data["plan"], data["returns"])
    st = data["state"]
    feats, plans, returns = data["state_features"], data["plan"], data["returns"]

    def batch_of(s, rows, **more):  # states s (their tokens, raster, ego) with the candidates rows
        return {
            "tokens": torch.as_tensor(tokens[s]),
            "bev": torch.as_tensor(bev[s].astype(np.float32)),
            "ego": torch.as_tensor(feats[s]),
            "plan": torch.as_tensor(plans[rows]),
            "returns": torch.as_tensor(returns[rows]),
            **more,
            **({"collision_weight": torch.tensor(collision_weight)} if collision_weight else {}),
        }

    def make_batch(idx):
        return batch_of(st[idx], idx)

    extra = {
        "encoder": str(folder),
        "collision_weight": collision_weight,
        "braking_check": braking_check,
        "data": [str(d) for d in data_dirs],
        "transitions": int(len(st)),
        "config": cfg.__dict__,
        **({"init": str(init)} if init is not None else {}),
    }
    n, fit_cfg, batch_fn = len(st), cfg, make_batch
    if within_state_weight > 0:
        table = state_table(st)  # (S, K) each state's transitions, -1 padding

        def state_batch(idx):
            rows = table[idx]
            mask = rows >= 0
            r = np.where(mask, rows, rows.max(1, keepdims=True))  # padding repeats a real row (masked out)
            weight = torch.tensor(within_state_weight)
            return batch_of(st[r[:, 0]], r, mask=torch.as_tensor(mask), within_state_weight=weight)

        per_batch = max(1, round(cfg.batch_size * len(table) / len(st)))  # states for ~batch_size transitions
        n, fit_cfg, batch_fn = len(table), replace(cfg, batch_size=per_batch), state_batch
        extra.update(within_state_weight=within_state_weight, states_per_batch=per_batch)
    clock.identity = _identity("value", extra, data_dirs)
    history = fit(model, n, batch_fn, fit_cfg, progress=progress, device=device, resume=clock)
    return _done(_finish(model, out, history, "Q model", extra, clock), clock)


@dataclass(frozen=True)
class PolicyBaselineSpec:
    """A baseline made by fine-tuning a base policy on counterfactual data."""

    fine_tuned_from: str  # the base policy whose weights and normalizer it starts from
    states: str  # "safe": the states with a safe target; "all": every state with transitions
    target: str = "a-star"  # its default imitation target (BC_TARGETS)


# the -anchored rows imitate their base plan where that is safe, a* only where it is not: the
# paper's a* pulls a policy off plans that were safe (docs/results.md, "what bc-safe imitates")
POLICY_BASELINE_SPECS = {
    "ad-mlp-cf": PolicyBaselineSpec("ad-mlp", "all"),
    "ad-mlp-cf-anchored": PolicyBaselineSpec("ad-mlp", "all", "base-if-safe"),
    "bc-safe": PolicyBaselineSpec("ltf", "safe"),
    "bc-safe-anchored": PolicyBaselineSpec("ltf", "safe", "base-if-safe"),
}


def train_baseline(
    name: str,
    data_dirs: list[Path],
    out: Path,
    cfg: TrainConfig = TrainConfig(epochs=20, batch_size=32, lr=1e-3),
    progress=None,
    weights=None,
    device: str = "auto",
    snapshots: dict[int, Path] | None = None,
    resume: Path | None = None,
    target: str | None = None,
) -> dict:
    """A policy baseline of ``POLICY_BASELINE_SPECS`` (ad-mlp-cf / bc-safe: the base policy
    ad-mlp / ltf fine-tuned on the best safe candidate a* of every state; ad-mlp-cf on every
    state's a*; their -anchored rows on the base-if-safe target) or diffusion (a DDIM
    planner, trained from scratch). ``snapshots`` {epoch: folder}: the model as it is after that
    epoch of this run, saved there too (what a validation chooses the epochs from). ``resume``:
    as for `train_adapter` (a resumed run does not write its earlier snapshots again).
    ``target``: ``a-star`` (the paper's) or ``base-if-safe``: the state's own base plan where
    it is safe, a* only where it is not (the smallest change that makes the targets safe);
    default: the baseline's own (``POLICY_BASELINE_SPECS``)."""
    from mpa.policies.agent import policy_assets
    from mpa.policies.models import load_policy, save_policy

    if name not in BASELINES:
        raise InputError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}")
    clock = Resume(None if resume is None else Path(resume))
    torch.manual_seed(cfg.seed)
    data = load_counterfactual(data_dirs)
    spec = POLICY_BASELINE_SPECS.get(name)
    target = target or (spec.target if spec else "a-star")
    if target not in BC_TARGETS:
        raise InputError(f"unknown imitation target {target!r}; known: {', '.join(BC_TARGETS)}")
    weights, table = _a_star_table(data, weights)
    if target == "base-if-safe":
        table["best"] = np.where(table["base_safe"][:, None, None], table["base_plan"], table["best"])
        table["best_safe"] = table["best_safe"] | table["base_safe"]
    keep = np.flatnonzero(table["has_transitions"] if spec and spec.states == "all" else table["best_safe"])
    images, ego, best = data["state_images"][keep], data["state_features"][keep], table["best"][keep]
    hw = tuple(images.shape[2:4])
    extra = {
        "data": [str(d) for d in data_dirs],
        "states": int(len(keep)),
        "config": cfg.__dict__,
        "baseline": name,
        "a_star_weights": list(weights),
        "target": target,
    }
    if name == "diffusion":
        model = DiffusionPlanner(DiffusionPlannerConfig(image_hw=hw, seed=cfg.seed))
        model.set_normalizer(ego, best)
        arrays = {"images": images, "ego": ego, "best": best}
        clock.identity = _identity(name, extra, data_dirs)
        save = _snapshot_saver(snapshots, cfg, lambda m, hist, folder: _finish(m, folder, hist, name, extra, clock))
        history = fit(
            model, len(keep), _rows(arrays), cfg, progress=progress, device=device, after_epoch=save, resume=clock
        )
        return _done(_finish(model, out, history, name, extra, clock), clock)
    # the paper's BC baselines fine-tune the base policy: start from its weights and normalizer
    base = policy_assets() / spec.fine_tuned_from
    policy = load_policy(base)
    if tuple(policy.cfg.image_hw) != hw:
        raise InputError(f"{name}: the data's images are {hw}, the base policy {base} sees {policy.cfg.image_hw}")
    extra["fine_tuned_from"] = str(base)
    arrays = {"images": images, "ego": ego, "target": best}
    clock.identity = _identity(name, extra, data_dirs)

    def finish(model, history: list[dict], folder: Path) -> dict:
        if not is_main_process():
            return extra
        history = [{k: v for k, v in r.items() if k != "loss"} for r in history]
        info = {**extra, "epochs_run": len(history), "history": history, "minutes": clock.minutes()}
        save_policy(model, folder, info)
        loss_curve_png(history, folder / "loss.png", name)
        (folder / "history.json").write_text(json.dumps(history, indent=1))
        return info

    save = _snapshot_saver(snapshots, cfg, finish)
    history = fit(
        policy,
        len(keep),
        _rows(arrays),
        cfg,
        loss_fn=_l2_only,  # imitation of a*; counterfactual data has no auxiliary targets
        progress=progress,
        device=device,
        after_epoch=save,
        resume=clock,
    )
    return _done(finish(policy, history, out), clock)


def _snapshot_saver(snapshots: dict[int, Path] | None, cfg: TrainConfig, finish):
    """The ``after_epoch`` hook that saves the model after each epoch of ``snapshots``
    through ``finish(model, history, folder)`` (None without snapshots)."""
    if not snapshots:
        return None
    wrong = [e for e in snapshots if not 1 <= e < cfg.epochs]
    if wrong:
        raise InputError(
            f"snapshot epochs {sorted(wrong)}: each must be 1..{cfg.epochs - 1} (the run has {cfg.epochs})"
        )

    def save(model, history: list[dict]) -> None:
        folder = snapshots.get(len(history))
        if folder is not None:
            finish(model, list(history), Path(folder))

    return save


def _rows(arrays: dict[str, np.ndarray]):
    """A batch maker over aligned arrays."""
    return lambda idx: {k: torch.as_tensor(v[idx]) for k, v in arrays.items()}


def _l2_only(policy, batch: dict) -> dict:
    out = policy.forward(batch["images"], batch["ego"])
    l2 = ((out["waypoints"] - batch["target"]) ** 2).sum(-1).mean()
    return {"loss": l2, "l2": l2.detach()}
