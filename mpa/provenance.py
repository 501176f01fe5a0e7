"""Where a trained model comes from: the code (commit, uncommitted changes), the command, the
data (each counterfactual dataset's manifest hash), the seeds, the library versions and when.
Every checkpoint records it under ``training.provenance`` (``mpa.weights.save_checkpoint``), so a
shipped model can be traced to, and rebuilt from, the code and data that made it."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MANIFEST = "manifest.json"  # a counterfactual dataset's index (mpa.counterfactual.generate)


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def code_version() -> dict:
    """{"package", "commit", "dirty"}: the commit of the checkout the code runs from and whether
    tracked files differ from it (None for both outside a git checkout, e.g. an installed wheel)."""
    from mpa import __version__

    commit = _git("rev-parse", "HEAD") if (REPO / ".git").exists() else None
    dirty = None if commit is None else bool(_git("status", "--porcelain", "--untracked-files=no"))
    return {"package": __version__, "commit": commit, "dirty": dirty}


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def data_fingerprint(folder: str | Path) -> dict:
    """{"path", "manifest_sha256"} of a dataset folder (the hash None when it has no manifest;
    an expert zarr dataset adds ``zarr_sha256``, the hash of its index)."""
    manifest = Path(folder) / MANIFEST
    out = {"path": str(folder), "manifest_sha256": sha256_file(manifest) if manifest.is_file() else None}
    index = Path(folder) / "zarr.json"  # an expert dataset: its attributes hold every array's checksum
    if out["manifest_sha256"] is None and index.is_file():
        out["zarr_sha256"] = sha256_file(index)
    return out


def command_of(argv: list[str], main_spec=None) -> list[str]:
    """The command line that runs, as a user would type it again: the script's name (``mpa``,
    ``bench_eval.py``) and its arguments, or ``python -m PACKAGE ...`` for a package run with ``-m``,
    whose script is an anonymous ``__main__.py``."""
    if not argv or not argv[0]:
        return []
    name = Path(argv[0]).name
    if name == "__main__.py" and main_spec is not None and main_spec.name:
        return ["python", "-m", main_spec.name.removesuffix(".__main__"), *argv[1:]]
    return [name, *argv[1:]]


def provenance(data: list | tuple = (), seed: int | None = None) -> dict:
    """The record a checkpoint keeps of how it was made."""
    import numpy
    import torch

    return {
        "code": code_version(),
        "command": command_of(sys.argv, getattr(sys.modules.get("__main__"), "__spec__", None)),
        "data": [data_fingerprint(d) for d in data],
        "seed": seed,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "versions": {"python": sys.version.split()[0], "torch": torch.__version__, "numpy": numpy.__version__},
    }
