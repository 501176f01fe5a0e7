"""A screenshot of the viewer driving an agent live (headless Debian chromium + playwright).

    python -m bench.viewer_screenshot --agent mpa:ltf --scene A_straight_sc_cut_in_200001 --steps 12 \
        --out docs/figures/viewer_mpa.png --seed 0
    python -m bench.viewer_screenshot --agent route-follower --scene intersection_left --steps 14 \
        --weight dist=50 --out docs/figures/viewer_live.png --seed 0
    python -m bench.viewer_screenshot --record out/screenshot_record --frame 30 --inspect 3 \
        --out docs/figures/viewer_replay.png --seed 0

``--weight NAME=VALUE`` moves one slider after the steps (the choice moving shows as the cyan
previous best); ``--record`` replays a record folder at ``--frame`` instead of driving live
(made first, when missing, by ``mpa sim run`` of ``--agent`` on ``--scene``).
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

import typer

DROP_WEBGL_NOTICE = """() => {
  let n = 0;
  for (const el of document.querySelectorAll(".mantine-Notification-root")) {
    if (el.textContent.includes("WebGL")) { el.remove(); n += 1; }
  }
  return n;
}"""
ARGS = [
    "--no-sandbox",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def main(
    agent: str = typer.Option("mpa:ltf", help="agent name"),
    scene: str = typer.Option("straight_lead", help="scene id or folder"),
    steps: int = typer.Option(12, help="live steps before the shot"),
    out: Path = typer.Option(Path("docs/figures/viewer_mpa.png"), help="PNG path"),
    inspect: int = typer.Option(-1, help="candidate to inspect (-1: none)"),
    weight: list[str] = typer.Option([], help="NAME=VALUE: a principle weight set after the steps"),
    record: Path = typer.Option(None, help="replay this record folder instead of driving live"),
    frame: int = typer.Option(0, help="with --record: the frame shown"),
    seed: int = typer.Option(0, help="seed"),
) -> None:
    import viser
    from playwright.sync_api import sync_playwright

    from mpa_viz.app import ViewerApp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        app = ViewerApp(server, Path("out/viz"), seed=seed)
        if record is not None:
            if not (record / "record.json").is_file():
                import subprocess
                import sys

                mpa = [sys.executable, "-m", "mpa.cli"]  # this interpreter's mpa, on PATH or not
                run = ["sim", "run", "--scene", scene, "--agent", agent, "--seed", str(seed), "--candidates"]
                subprocess.run([*mpa, *run, "--out", str(record)], check=True)
            app.open_record(record)
            app.timeline.value = frame
            app.show_replay(frame)
        else:
            app.agent_dd.value = agent
            app.load_live(scene)
            for _ in range(steps - 1):
                app.step()
        from mpa.sim.rewards import PRINCIPLE_NAMES

        for item in weight:  # one slider at a time, as a user moves them
            name, value = item.split("=")
            app.weight_sl[PRINCIPLE_NAMES.index(name)].value = float(value)
            app.on_weights()
        app.inspect.value = inspect
        app.draw()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": 1600, "height": 1500})
            page.goto(f"http://127.0.0.1:{port}")
            page.wait_for_selector("canvas", timeout=60_000)
            page.wait_for_timeout(3000)  # the client reports its camera: the view can follow the ego now
            app.draw()
            page.wait_for_timeout(20000)  # splats sort and upload on SwiftShader
            # the browser's notice that WebGL runs in software (SwiftShader) is about this headless
            # machine, not the viewer: removed (it may appear late, so until it has been gone a while);
            # any other notice stays in the shot
            for _ in range(20):
                removed = page.evaluate(DROP_WEBGL_NOTICE)
                page.wait_for_timeout(250 if removed else 500)
            if record is not None:  # show the Replay tab's controls (timeline with its end mark)
                page.get_by_role("tab", name="Replay").click()
                page.wait_for_timeout(1000)
            page.screenshot(path=str(out))
            browser.close()
        time.sleep(0.2)
    finally:
        server.stop()
    print(f"wrote {out}")


if __name__ == "__main__":
    typer.run(main)
