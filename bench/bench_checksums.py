"""Cost of verified reads (issue 14): reading a zarr array of counterfactual-image size with and
without the chunk-presence and SHA-256 check that every reader now runs.

    python -m bench.bench_checksums --seed 0
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import typer

from mpa.storage.checksums import read_zarr_array, write_zarr_array


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(
    seed: int = typer.Option(0, min=0, help="seed of the random array"),
    megabytes: int = typer.Option(256, min=1, max=4096, help="array size"),
    repeats: int = typer.Option(3, min=1, max=20, help="timed repeats (best is kept)"),
    out: Path = Path("bench/results_checksums.json"),
) -> None:
    import zarr

    rng = np.random.default_rng(seed)
    rows = megabytes * 2**20 // (6 * 48 * 84 * 3)  # uint8 six-camera states, as in a shard
    data = rng.integers(0, 255, size=(rows, 6, 48, 84, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory(prefix="bench_checksums_") as tmp:
        group = zarr.open_group(str(Path(tmp) / "store"), mode="w")
        record = write_zarr_array(group, "images", data, chunk_rows=64)
        plain = _best(lambda: np.asarray(group["images"][:]), repeats)
        verified = _best(lambda: read_zarr_array(group, "images", record, tmp), repeats)
    nbytes = data.nbytes
    result = {
        "megabytes": nbytes / 2**20,
        "plain_read_s": plain,
        "verified_read_s": verified,
        "plain_mb_per_s": nbytes / 2**20 / plain,
        "verified_mb_per_s": nbytes / 2**20 / verified,
        "verified_over_plain": verified / plain,
    }
    out.write_text(json.dumps(result, indent=1))
    typer.echo(json.dumps(result))


if __name__ == "__main__":
    typer.run(main)
