"""A screenshot of the viewer driving an agent live (headless Debian chromium + playwright).

    python -m bench.viewer_screenshot --agent mpa:ltf --scene A_straight_sc_cut_in_200001 --steps 12 \
        --out docs/figures/viewer_mpa.png --seed 0
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

import typer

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
        app.agent_dd.value = agent
        app.load_live(scene)
        for _ in range(steps - 1):
            app.step()
        app.inspect.value = inspect
        app.draw()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(f"http://127.0.0.1:{port}")
            page.wait_for_selector("canvas", timeout=60_000)
            page.wait_for_timeout(20000)  # splats sort and upload on SwiftShader
            close = page.locator("button.mantine-Notification-closeButton")
            if close.count():  # the SwiftShader notice
                try:
                    close.first.click(timeout=3000, no_wait_after=True)
                except Exception:  # a notice that will not close is only cosmetic
                    pass
                page.wait_for_timeout(500)
            page.screenshot(path=str(out))
            browser.close()
        time.sleep(0.2)
    finally:
        server.stop()
    print(f"wrote {out}")


if __name__ == "__main__":
    typer.run(main)
