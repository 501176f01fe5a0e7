"""Viewer benchmark (issue 4): live step, scrubbing, start-up.

python -m bench.bench_viz --seed 0
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import numpy as np
import typer


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(
    seed: int = typer.Option(0, help="seed of the live episode"), out: Path = Path("bench/results_viz.json")
) -> None:
    t0 = time.perf_counter()
    import viser

    from mpa_viz.app import ViewerApp

    server = viser.ViserServer(host="127.0.0.1", port=_port(), verbose=False)
    app = ViewerApp(server, Path("out/bench_viz"), seed=seed)
    app.load_live("straight_lead")  # builds the scene layers and shows the first frame
    startup = time.perf_counter() - t0
    steps = []
    for _ in range(30):  # live steps: sim + 21 candidates x 5-step oracle rollouts + scene update + cameras
        t = time.perf_counter()
        app.step()
        steps.append(time.perf_counter() - t)
    rec = app.live.partial_record()
    rec_dir = Path("out/bench_viz/record")
    rec.save(rec_dir)
    app.open_record(str(rec_dir))
    scrub = []
    rng = np.random.default_rng(seed)
    for i in rng.integers(0, len(app.replay), 40):
        t = time.perf_counter()
        app.show_replay(int(i))
        scrub.append(time.perf_counter() - t)
    server.stop()
    results = {
        "startup_to_first_frame_s": startup,
        "live_step_ms_median": 1e3 * float(np.median(steps)),
        "live_step_ms_p90": 1e3 * float(np.percentile(steps, 90)),
        "scrub_ms_median": 1e3 * float(np.median(scrub)),
        "scrub_ms_p90": 1e3 * float(np.percentile(scrub, 90)),
    }
    out.write_text(json.dumps(results, indent=1))
    for k, v in results.items():
        print(f"{k:<28} {v:9.2f}")


if __name__ == "__main__":
    typer.run(main)
