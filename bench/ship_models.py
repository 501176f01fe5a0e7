"""Ship the checkpoints an ``mpa reproduce`` run trained, or seed a run with the shipped ones.

    python -m bench.ship_models --from out/reproduce   # OUT/models -> assets/
    python -m bench.ship_models --to out/reproduce     # assets/ -> OUT/models: a later session
                                                       # goes on from the models, without the data

Adapters and Q models live in ``assets/mpa``, the baselines in ``assets/policies`` (beside the
base policies, which reproduce does not retrain). ``--from`` ships every model the run's
``reproduce.json`` names (each base's adapters, the Q models of every round and training seed,
the baselines); ``--prune`` also removes shipped ones the run did not train, so that assets/
holds one run's models only. The run's choice on validation ships too, as
``assets/mpa/selection.json`` (its validated and paper variants: the registry lists
``mpa:BASE`` + each, the benchmark's two MPA rows). Only checkpoints of a finished training (a
``config.json`` with a recorded provenance) are copied; each one is copied whole to a temporary
folder beside its destination and then renamed over it, so a reader never sees half a model."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from mpa.errors import FormatError, InputError
from mpa.evaluation.run_state import finished_checkpoint
from mpa.registry import BASELINES
from mpa.resources import assets_dir
from mpa.storage.outputs import claim_output


def run_names(run: Path) -> dict[str, str]:
    """checkpoint name -> assets kind of every model the run at ``run`` trains (its
    ``reproduce.json``: each base's adapters, every Q model of each round and of each training
    seed, the baselines); an InputError naming the file when it is not a run's."""
    from mpa.checks import config_from_dict
    from mpa.evaluation.reproduce import ReproduceConfig, run_models
    from mpa.storage.jsonfile import read_json

    path = run / "reproduce.json"
    try:
        raw = read_json(path, "reproduce configuration", kind=dict)
    except FormatError as exc:
        raise InputError(f"{exc}; expected an `mpa reproduce --out` folder") from None
    try:
        cfg = config_from_dict(ReproduceConfig, raw)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    return {n: "policies" if n in BASELINES else "mpa" for n in run_models(cfg)}


def shipped(kind: str) -> list[Path]:
    """The shipped checkpoints of assets/KIND that a run trains: every adapter and Q model
    (``mpa``), the baselines (``policies``, beside the base policies, which no run retrains)."""
    folders = sorted(p for p in assets_dir(kind).glob("*") if p.is_dir())
    return [p for p in folders if kind == "mpa" or p.name in BASELINES]


def stale(names: dict[str, str]) -> list[Path]:
    """Shipped checkpoints that are not among the run's ``names`` (an earlier run's models)."""
    return [p for kind in ("mpa", "policies") for p in shipped(kind) if p.name not in names]


SELECTION_FIELDS = ("chosen", "paper_chosen", "metric", "split", "scenes", "seeds", "rule", "frozen_utc")


def ship_selection(run: Path) -> bool:
    """OUT/selection.json's choice -> assets/mpa/selection.json (a run without one removes a
    shipped one: it belongs to another run's models). True when one was shipped."""
    from mpa.registry import SHIPPED_SELECTION, check_variant
    from mpa.resources import assets_root
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    dst = Path(assets_root()) / SHIPPED_SELECTION
    src = run / "selection.json"
    if not src.is_file():
        dst.unlink(missing_ok=True)
        return False
    raw = read_json(src, "selection", kind=dict)
    chosen = {k: raw[k] for k in SELECTION_FIELDS if k in raw}
    for k in ("chosen", "paper_chosen"):  # what the registry will read: checked before anything is written
        check_variant(chosen.get(k), src, k)
    write_text(dst, json.dumps(chosen, indent=1))
    return True


def _copy(src: Path, dst: Path) -> None:
    tmp = dst.with_name(f".{dst.name}.shipping")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(src, tmp)
    old = dst.with_name(f".{dst.name}.old")
    if dst.exists():
        dst.rename(old)
    tmp.rename(dst)
    if old.exists():
        shutil.rmtree(old)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    way = ap.add_mutually_exclusive_group(required=True)
    way.add_argument("--from", dest="src", type=Path, help="a reproduce run (--out) whose models go to assets/")
    way.add_argument("--to", dest="dst", type=Path, help="a reproduce run (--out) to seed with the shipped models")
    ap.add_argument(
        "--prune",
        action="store_true",
        help="with --from: also remove the shipped adapters, Q models and baselines the run did not train",
    )
    args = ap.parse_args(argv)
    try:
        if args.dst:  # a run folder of `mpa reproduce` (or a new one): never a foreign folder
            claim_output(args.dst, "mpa reproduce", legacy=("reproduce.json",))
            pairs = [(p, args.dst / "models" / p.name) for kind in ("mpa", "policies") for p in shipped(kind)]
        else:
            if not (args.src / "models").is_dir():
                raise InputError(f"{args.src / 'models'}: no models folder; expected an `mpa reproduce --out` folder")
            names = run_names(args.src)
            pairs = [(args.src / "models" / n, assets_dir(kind) / n) for n, kind in names.items()]
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    copied = []
    for src, dst in pairs:
        if not finished_checkpoint(src):
            print(f"skip {src.name}: {src} is not a finished checkpoint with provenance", file=sys.stderr)
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        _copy(src, dst)
        copied.append(src.name)
    selection = False
    if args.src and copied:
        try:
            selection = ship_selection(args.src)
        except (FormatError, InputError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    removed = []
    if args.src and copied:
        old = stale(names)
        if old and not args.prune:
            print(
                f"not trained by {args.src} (--prune removes them): {', '.join(p.name for p in old)}", file=sys.stderr
            )
        for p in old if args.prune else ():
            shutil.rmtree(p)
            removed.append(p.name)
    print(json.dumps({"copied": copied, "removed": removed, "selection": selection}))
    return 0 if copied else 2


if __name__ == "__main__":
    raise SystemExit(main())
