"""Viewer benchmark (issue 4): live step, scrubbing, start-up; and (issue 16) what a user waits
for in a browser: headless Chromium (software WebGL) clicks Step, the time until the page shows
the new step counter, and the bytes the server sends per step and for the scene.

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
    browser = _browser_steps(app, server, 10)
    server.stop()
    results = {
        "startup_to_first_frame_s": startup,
        "live_step_ms_median": 1e3 * float(np.median(steps)),
        "live_step_ms_p90": 1e3 * float(np.percentile(steps, 90)),
        "scrub_ms_median": 1e3 * float(np.median(scrub)),
        "scrub_ms_p90": 1e3 * float(np.percentile(scrub, 90)),
        **browser,
    }
    out.write_text(json.dumps(results, indent=1))
    for k, v in results.items():
        print(f"{k:<28} {v:9.2f}")


def _browser_steps(app, server, clicks: int) -> dict:
    """Click Step ``clicks`` times in headless Chromium: per click, the wall time until the page
    text shows the next step counter, and the websocket bytes received meanwhile."""
    import shutil

    from playwright.sync_api import sync_playwright

    app.load_live("straight_lead")
    port = server.get_port()
    received = [0]
    with sync_playwright() as p:
        chromium = shutil.which("chromium") or "/usr/bin/chromium"
        browser = p.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 800})

        def on_socket(ws) -> None:
            ws.on("framereceived", lambda payload: received.__setitem__(0, received[0] + len(payload)))

        page.on("websocket", on_socket)
        page.goto(f"http://127.0.0.1:{port}")
        page.wait_for_selector("canvas", timeout=180_000)
        page.wait_for_function("document.body.innerText.includes('step 0 t=')", timeout=180_000)
        page.wait_for_timeout(2000)  # the scene and splats arrive
        scene_bytes = received[0]
        latency, sent = [], []
        for _ in range(clicks):
            n = app.frame.step + 1
            before = received[0]
            t = time.perf_counter()
            page.get_by_role("button", name="Step").click()
            page.wait_for_function(f"document.body.innerText.includes('step {n} t=')", timeout=180_000)
            latency.append(time.perf_counter() - t)
            page.wait_for_timeout(300)  # the rest of the step's updates
            sent.append(received[0] - before)
        browser.close()
    return {
        "browser_step_s_median": float(np.median(latency)),
        "browser_step_s_max": float(np.max(latency)),
        "bytes_per_step_median": float(np.median(sent)),
        "bytes_scene_load": float(scene_bytes),
    }


if __name__ == "__main__":
    typer.run(main)
