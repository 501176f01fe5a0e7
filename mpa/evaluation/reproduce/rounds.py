"""The on-policy (DAgger) rounds and the Q models trained after them: each round's data and Q
models, the final Q models on every round's data, and the optional perception and fallback
families that follow them."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from mpa.evaluation.reproduce.config import (
    FALLBACK_DRIVER,
    FALLBACK_VALUE,
    FINAL_VALUE,
    PERCEPTION,
    PERCEPTION_FAMILIES,
    ReproduceConfig,
    dagger_value,
    fallback_folder,
    has_final_values,
    onpolicy_folder,
    untrained,
    value_names,
)
from mpa.evaluation.reproduce.data import compare_committed, drive_round, scene_counter, scene_dirs
from mpa.evaluation.reproduce.training import fine_tune_jobs, train_pending, value_jobs


def onpolicy_rounds(
    out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None]
) -> None:
    """Every DAgger round in turn (finished ones skipped). A round's data is made again where a
    later round's Q models, which train on it, are still missing (as in a session that goes on
    from committed checkpoints without the data)."""
    missing = [r for r in range(1, cfg.onpolicy_rounds + 1) if _missing_values(models, cfg, r)]
    if (
        _missing_final(models, cfg) or _missing_bev(models, cfg) or _missing_fallback(models, cfg)
    ):  # on every round's data
        missing.append(cfg.onpolicy_rounds)
    for r in range(1, max(missing, default=0) + 1):
        onpolicy_round(out, cfg, data, models, say, r)


def _missing_values(models: Path, cfg: ReproduceConfig, round_: int) -> list[str]:
    return untrained(models, value_names(cfg, dagger_value(round_)))


def _missing_final(models: Path, cfg: ReproduceConfig) -> list[str]:
    return untrained(models, value_names(cfg, FINAL_VALUE)) if has_final_values(cfg) else []


def _missing_fallback(models: Path, cfg: ReproduceConfig) -> list[str]:
    return untrained(models, value_names(cfg, FALLBACK_VALUE)) if cfg.fallback_round else []


def _missing_bev(models: Path, cfg: ReproduceConfig) -> list[str]:
    finals = [n for _, final, _ in PERCEPTION_FAMILIES for n in value_names(cfg, final)]
    return untrained(models, finals) if cfg.perception else []


def final_data(out: Path, cfg: ReproduceConfig, data: dict[str, Path]) -> tuple[str, ...]:
    """The data the final Q models learn from: the expert data, then every round's, by base."""
    dirs = tuple(str(data[b]) for b in cfg.bases)
    rounds = range(1, cfg.onpolicy_rounds + 1)
    return dirs + tuple(str(out / "data" / onpolicy_folder(r, b)) for r in rounds for b in cfg.bases)


def final_values(out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None]):
    """OUT/models/value-final, -e1, ...: the Q models the selection's ``+value=value-final``
    candidates rank with: each of the last round's Q models trained on, on the expert data and
    every on-policy round's (that round's Q data, in its order), on whole states with the
    within-state loss. Why: a pointwise loss leaves the collision head unable to order a state's
    own candidates, and the same loss from scratch for the rounds' epochs underfits the rest
    (docs/method.md); the rounds' Q models keep the loss they drove their rounds with."""
    if not _missing_final(models, cfg):
        return
    dirs = final_data(out, cfg, data)
    last = value_names(cfg, dagger_value(cfg.onpolicy_rounds))  # each seed's member starts from its own
    jobs = fine_tune_jobs(cfg, FINAL_VALUE, dirs, last, cfg.final_value_epochs)
    train_pending(jobs, models, cfg, say, " on every round's data, on whole states")


def perception_values(out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None]):
    """With ``cfg.perception``: OUT/data/expert/train.zarr (the expert states of the run's
    training scenes, every second step: cameras and true BEV rasters), OUT/models/perception
    trained on it, then OUT/models/value-bev, -e1, ... (from scratch, pointwise, for
    ``value_epochs``, as the last round's Q models) and value-bev-final, -e1, ... (each from its
    seed's value-bev, on whole states, as the final Q models), all on the final Q models' data
    and with that perception frozen as their scene encoder; then value-twin and
    value-twin-final the same way with LTF's encoder. Finished parts are skipped."""
    if not cfg.perception or not (untrained(models, [PERCEPTION]) or _missing_bev(models, cfg)):
        return
    from mpa.policies.dataset import build_dataset
    from mpa.policies.train import TrainConfig, train_perception

    expert = out / "data" / "expert" / "train.zarr"
    if untrained(models, [PERCEPTION]):
        if not (expert / "zarr.json").is_file():
            dirs = scene_dirs(cfg)
            say(f"expert data of {len(dirs)} training scenes (cameras, BEV rasters)")
            build_dataset(dirs, expert, stride=2, seed=cfg.seed, progress=scene_counter(say, "the expert", dirs))
        say(f"training the BEV perception ({cfg.perception_epochs} epochs)")
        tcfg = TrainConfig(epochs=cfg.perception_epochs, batch_size=16, lr=2e-3, seed=cfg.seed, max_minutes=None)

        def epoch(row: dict) -> None:
            say(f"the BEV perception: epoch {row['epoch']}/{cfg.perception_epochs}, loss {row['loss']:.4f}")

        train_perception(expert, models / PERCEPTION, tcfg, progress=epoch)
    dirs = final_data(out, cfg, data)
    for first, final, encoder in PERCEPTION_FAMILIES:
        what = " on the BEV perception" if encoder else " on LTF's encoder, this run's data"
        train_pending(value_jobs(cfg, first, dirs, encoder=encoder), models, cfg, say, what)
        jobs = fine_tune_jobs(cfg, final, dirs, value_names(cfg, first), cfg.final_value_epochs, encoder)
        train_pending(jobs, models, cfg, say, what + ", on whole states")


def fallback_values(
    out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None]
) -> None:
    """With ``cfg.fallback_round``: OUT/data/onpolicy-fallback-BASE (each base's MPA agent in the
    paper's configuration with value-final and the braking check's stop among its candidates
    drives the training scenes), then value-final-fb, -e1, ..., each from its seed's value-final,
    on the final Q models' data and those rounds for ``fallback_value_epochs`` at
    ``final_value_lr`` on whole states. Not on the rounds alone: fine-tuned on them only, the Q
    models learn to stop everywhere (docs/method.md, "The fallback in the Q model's data").
    Finished parts are skipped; a round's data is made again only while its Q models are missing."""
    if not _missing_fallback(models, cfg):
        return
    from mpa.method.options import paper_weights

    folders = []
    for base in cfg.bases:
        folder = out / "data" / fallback_folder(base)
        folders.append(str(folder))
        if (folder / "manifest.json").is_file():
            continue
        drive_round(cfg, paper_weights(f"mpa:{base}{FALLBACK_DRIVER}", cfg.weights), folder, models, say)
    dirs = final_data(out, cfg, data) + tuple(folders)
    jobs = fine_tune_jobs(cfg, FALLBACK_VALUE, dirs, value_names(cfg, FINAL_VALUE), cfg.fallback_value_epochs)
    train_pending(jobs, models, cfg, say, " on every round's data and the fallback rounds, on whole states")


def onpolicy_driver(cfg: ReproduceConfig, base: str, round_: int = 1) -> str:
    """The agent that drives round ``round_``: that round's configured MPA variant of ``base``,
    from round 2 on with the previous round's Q model."""
    from mpa.method.options import paper_weights

    q = f"+value={dagger_value(round_ - 1)}" if round_ > 1 else ""
    return paper_weights(f"mpa:{base}{cfg.round_driver(round_)}{q}", cfg.weights)


def onpolicy_round(
    out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None], round_: int = 1
) -> None:
    """OUT/data/onpolicy-BASE (round 1: the MPA agent of each base drives the training scenes
    with the models just trained; round R: ``onpolicy_driver``'s, data/onpolicyR-BASE), then
    that round's Q models on the expert data and the on-policy data of rounds 1..R of every base
    (finished parts skipped: the data where it has a manifest, the models where they exist)."""
    onpolicy = [out / "data" / onpolicy_folder(r, b) for r in range(1, round_) for b in cfg.bases]
    for base in cfg.bases:
        folder = out / "data" / onpolicy_folder(round_, base)
        onpolicy.append(folder)
        if not (folder / "manifest.json").is_file():
            drive_round(cfg, onpolicy_driver(cfg, base, round_), folder, models, say)
            compare_committed(out, cfg, folder, say)
    if not _missing_values(models, cfg, round_):
        return  # its data was needed by a later round only
    both = tuple(str(data[b]) for b in cfg.bases) + tuple(map(str, onpolicy))
    what = " on expert and on-policy data" + (f" (round {round_})" if round_ > 1 else "")
    train_pending(value_jobs(cfg, dagger_value(round_), both), models, cfg, say, what)
