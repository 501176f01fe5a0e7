"""Thread sizing (issue 15, ``mpa.threads``): the cores a process may use, divided among pool
workers; the user's environment wins; thread counts and the threading layer do not change an
episode's record."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mpa.parallel import run_tasks
from mpa.threads import WAIT_ENV, probe, worker_share

REPO = Path(__file__).resolve().parents[1]
#: what configure() reads: cleared so that each subprocess starts from the user's (empty) settings
THREAD_ENV = ("MPA_THREADS", "MPA_THREADS_SET", "OMP_NUM_THREADS", "NUMBA_NUM_THREADS", *WAIT_ENV)


def _env(**extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV}
    env.update(extra)
    return env


def _configured(prelude: str = "", **extra: str) -> tuple[dict, dict]:
    """configure() in a fresh process with ``extra`` in its environment: (its answer, threads_now())."""
    code = (
        f"import json\n{prelude}\nfrom mpa.threads import configure, threads_now\n"
        "print(json.dumps([configure(), threads_now()]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=_env(**extra), capture_output=True, text=True, check=True)
    decided, now = json.loads(out.stdout.strip().splitlines()[-1])
    return decided, now


def test_worker_share():
    assert worker_share(1, cores=2) == 2
    assert worker_share(2, cores=2) == 1
    assert worker_share(3, cores=2) == 1  # never 0
    assert worker_share(2, cores=5) == 2
    assert worker_share(1) == len(os.sched_getaffinity(0))


def test_import_and_configure_load_neither_torch_nor_numba():
    code = (
        "import sys\nfrom mpa.threads import configure\nconfigure()\n"
        "print('torch' in sys.modules, 'numba' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_defaults_use_the_affinity_and_do_not_spin():
    decided, now = _configured()
    cores = len(os.sched_getaffinity(0))
    assert decided["threads"] == cores and decided["late"] == []
    assert (now["torch"], now["numba"], now["numba_pool"]) == (cores, cores, cores)
    assert (now["GOMP_SPINCOUNT"], now["KMP_BLOCKTIME"], now["NUMBA_THREADING_LAYER"]) == ("10000", "1", "omp")
    assert now["OMP_WAIT_POLICY"] is None  # a short spin, not a policy (see mpa.threads)
    assert now["numba_layer"] == "omp"


def test_affinity_is_respected():
    one = sorted(os.sched_getaffinity(0))[:1]
    decided, now = _configured(f"import os\nos.sched_setaffinity(0, {set(one)!r})")
    assert decided["threads"] == 1 and (now["torch"], now["numba"]) == (1, 1)


def test_user_environment_wins():
    decided, now = _configured(MPA_THREADS="1")
    assert decided["threads"] == 1 and (now["torch"], now["numba"]) == (1, 1)
    decided, now = _configured(OMP_NUM_THREADS="1")  # the user's bound
    assert (now["torch"], now["numba"]) == (1, 1)
    decided, now = _configured(NUMBA_NUM_THREADS="1")
    assert now["numba_pool"] == 1 and now["torch"] == len(os.sched_getaffinity(0))
    decided, now = _configured(OMP_WAIT_POLICY="ACTIVE", KMP_BLOCKTIME="200", NUMBA_THREADING_LAYER="workqueue")
    assert (now["OMP_WAIT_POLICY"], now["KMP_BLOCKTIME"], now["numba_layer"]) == ("ACTIVE", "200", "workqueue")
    assert now["GOMP_SPINCOUNT"] is None  # the user's policy decides the spin


def test_late_configure_sets_loaded_libraries_and_says_what_came_late():
    decided, now = _configured("import torch, numba", MPA_THREADS="1")
    assert (now["torch"], now["numba"], now["numba_layer"]) == (1, 1, "omp")
    assert "GOMP_SPINCOUNT" in decided["late"]  # torch's OpenMP runtime had read its environment


def test_pool_worker_gets_its_share():
    share = worker_share(2)
    rows = run_tasks(probe, [0, 1], workers=2)
    for r in rows:
        assert (r["torch"], r["numba"], r["numba_pool"]) == (share, share, share)
        assert r["torch"] * 2 <= max(2, len(os.sched_getaffinity(0)))  # workers x threads <= cores
    assert run_tasks(probe, [0], workers=2)[0]["torch"] == worker_share(1)  # one job: one worker, every core


def test_ray_worker_gets_its_share():
    pytest.importorskip("ray")
    share = worker_share(2)
    for r in run_tasks(probe, [0, 1], workers=2, ray_address="local"):
        assert (r["torch"], r["numba"]) == (share, share) and r["GOMP_SPINCOUNT"] == "10000"


def _episode(tmp: Path, agent: str, **extra: str) -> tuple[bytes, dict]:
    out = tmp / f"{agent.replace(':', '_')}-{'-'.join(f'{k}{v}' for k, v in extra.items())}"
    cmd = [sys.executable, "-m", "mpa.cli", "sim", "run", "--scene", "straight_lead", "--agent", agent]
    cmd += ["--max-steps", "12", "--seed", "0", "--out", str(out)]
    subprocess.run(cmd, env=_env(**extra), cwd=REPO, capture_output=True, text=True, check=True, timeout=600)
    metrics = json.loads((out / "metrics.json").read_text())
    metrics.pop("wall_seconds")  # the episode's wall time: the one field that is not reproducible
    return (out / "record.safetensors").read_bytes(), metrics


@pytest.mark.parametrize("agent", ["mpa:ltf", "route-follower"])
def test_threads_do_not_change_the_record(tmp_path, agent):
    one = _episode(tmp_path, agent, MPA_THREADS="1")
    two = _episode(tmp_path, agent, MPA_THREADS="2", NUMBA_THREADING_LAYER="workqueue")
    assert one[0] == two[0]
    assert one[1] == two[1]
