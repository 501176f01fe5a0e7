"""Ship the checkpoints an ``mpa reproduce`` run trained, or seed a run with the shipped ones.

    python -m bench.ship_models --from out/reproduce   # OUT/models -> assets/
    python -m bench.ship_models --to out/reproduce     # assets/ -> OUT/models: a later session
                                                       # goes on from the models, without the data

Adapters and Q models live in ``assets/mpa``, the baselines in ``assets/policies`` (beside the
base policies, which reproduce does not retrain). Only checkpoints of a finished training (a
``config.json`` with a recorded provenance) are copied; each one is copied whole to a temporary
folder beside its destination and then renamed over it, so a reader never sees half a model."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from mpa.errors import InputError
from mpa.evaluation.run_state import finished_checkpoint
from mpa.method.agent import member_name
from mpa.registry import BASE_POLICIES, BASELINES
from mpa.resources import assets_dir
from mpa.storage.outputs import claim_output


def shipped_names(members: int = 3) -> dict[str, str]:
    """checkpoint name -> assets kind: every training seed's adapters and Q models (NAME, NAME-e1, ...)."""
    firsts = [f"adapter-{b}" for b in BASE_POLICIES]
    firsts += ["value", "value-dagger"]  # the Q models on expert data, and on expert + on-policy data
    names = {member_name(first, i): "mpa" for first in firsts for i in range(members)}
    names |= {n: "policies" for n in BASELINES}
    return names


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
        "--members",
        type=int,
        default=3,
        help="training seeds of every MPA model (value, value-e1, ..., adapter-BASE-e1, ...)",
    )
    args = ap.parse_args(argv)
    names = shipped_names(args.members)
    try:
        if args.dst:  # a run folder of `mpa reproduce` (or a new one): never a foreign folder
            claim_output(args.dst, "mpa reproduce", legacy=("reproduce.json",))
        elif not (args.src / "models").is_dir():
            raise InputError(f"{args.src / 'models'}: no models folder; expected an `mpa reproduce --out` folder")
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    copied = []
    for name, kind in names.items():
        shipped = assets_dir(kind) / name
        src, dst = (args.src / "models" / name, shipped) if args.src else (shipped, args.dst / "models" / name)
        if not finished_checkpoint(src):
            print(f"skip {name}: {src} is not a finished checkpoint with provenance", file=sys.stderr)
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        _copy(src, dst)
        copied.append(name)
    print(json.dumps({"copied": copied}))
    return 0 if copied else 2


if __name__ == "__main__":
    raise SystemExit(main())
