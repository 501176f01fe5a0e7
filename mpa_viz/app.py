"""The viser app: live stepping, replay scrubbing, principle ablation, cameras, metrics, export.

``ViewerApp`` builds the GUI and reacts to it; the play loop lives in ``main``.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import re
import threading
import time
from pathlib import Path

import numpy as np
import viser

from mpa.errors import MPAError
from mpa.records.episode import EpisodeRecord
from mpa.scene.catalog import list_scenes, resolve_scene
from mpa.scene.io import load_scene
from mpa.sim.rewards import PRINCIPLE_NAMES
from mpa_viz import layers
from mpa_viz.frames import Frame, ReplayIndex
from mpa_viz.live import LiveSession

log = logging.getLogger("mpa_viz")
CAMERA_HW = (90, 160)


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text)[:80] or "episode"


def available_agents() -> list[str]:
    """The agents whose checkpoints are installed: base policies, baselines, MPA per base."""
    from mpa.agents import BASELINES, LEARNED
    from mpa.method.agent import ASSETS as MPA_ASSETS
    from mpa.method.agent import BASES
    from mpa.policies.agent import ASSETS

    names = ["route-follower"] + [n for n in (*LEARNED, *BASELINES) if (ASSETS / n / "config.json").is_file()]
    if (MPA_ASSETS / "value" / "config.json").is_file():
        names += [f"mpa:{b}" for b in BASES if (MPA_ASSETS / f"adapter-{b}" / "config.json").is_file()]
    return names


class ViewerApp:
    def __init__(self, server: viser.ViserServer, out_dir: Path = Path("out/viz"), seed: int = 0):
        self.server = server
        self.out_dir = Path(out_dir).resolve()
        self.seed = seed
        self.lock = threading.RLock()
        self.live: LiveSession | None = None
        self._quiet = False  # set while the app itself changes a dropdown
        self.replay: ReplayIndex | None = None
        self.frame: Frame | None = None
        self.playing = False
        self.scene = None
        self.renderer = None
        self._build_gui()
        server.on_client_connect(self._place_camera)

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.status = gui.add_markdown("**MPA viewer** - choose a scene")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Live"):
            entries = [e for e in list_scenes() if (Path(e["path"]) / "scene.json").is_file()]
            splits = sorted({e["split"] for e in entries}) or ["demo"]
            self.split = gui.add_dropdown("Split", splits, initial_value="demo" if "demo" in splits else splits[0])
            self.scene_dd = gui.add_dropdown("Scene", self._scene_ids(self.split.value) or ["-"])
            self.agent_dd = gui.add_dropdown("Agent", available_agents())
            self.mode_dd = gui.add_dropdown(
                "Execute", ["base", "oracle"], hint="base: the agent's plan; oracle: the best weighted candidate"
            )
            self.play_btn = gui.add_button("Play / Pause", icon=viser.Icon.PLAYER_PLAY)
            self.step_btn = gui.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.reset_btn = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.cameras_cb = gui.add_checkbox("Cameras", True)
        with tabs.add_tab("Replay"):
            self.record_path = gui.add_text("Record folder", "")
            self.open_btn = gui.add_button("Open record")
            self.timeline = gui.add_slider("Frame", 0, 1, 1, 0, disabled=True)
            self.speed = gui.add_slider("Speed", 0.25, 4.0, 0.25, 1.0)
        with tabs.add_tab("Results"):
            self.results_path = gui.add_text("Results folder", "out/results")
            self.results_btn = gui.add_button("Open results")
            self.results_sort = gui.add_dropdown("Sort by", ["hdscore", "agent", "scene"])
            self.results_dd = gui.add_dropdown("Episode", ["-"], hint="HDScore | agent | scene | seed")
            self.results_rows: list[dict] = []
        with gui.add_folder("Principles"):
            self.enable_cb = [gui.add_checkbox(f"use {n}", True) for n in PRINCIPLE_NAMES]
            from mpa.sim.rewards import PrincipleWeights

            defaults = PrincipleWeights().as_array()
            self.weight_sl = [
                gui.add_slider(f"w {n}", 0.0, 50.0, 0.5, float(w)) for n, w in zip(PRINCIPLE_NAMES, defaults)
            ]
            gui.add_image(layers.colorbar_image(), label="candidate score: low -> high")
            self.inspect = gui.add_slider(
                "Inspect candidate", -1, 20, 1, -1, hint="-1: none; its breakdown joins the chart, drawn in yellow"
            )
        with gui.add_folder("Learned vs oracle"):
            self.disagree_md = gui.add_markdown("MPA agents: learned Q beside the simulator's")
            self.jump_dd = gui.add_dropdown(
                "Jump to step", ["-"], hint="steps where the learned choice differs from the oracle's choice"
            )
        with gui.add_folder("Scores"):
            self.metrics_md = gui.add_markdown("")
            self.chart = None
        with gui.add_folder("Cameras", expand_by_default=False):
            blank = np.zeros((*CAMERA_HW, 3), np.uint8)
            self.cam_images = {}
            from mpa.render.cameras import NUSCENES_RIG

            for spec in NUSCENES_RIG:
                self.cam_images[spec.name] = gui.add_image(blank, label=spec.name)
        with gui.add_folder("Export"):
            self.export_btn = gui.add_button("Export JSON / CSV / HUGSIM")
        self.split.on_update(lambda _: None if self._quiet else self._on_split())
        self.scene_dd.on_update(lambda _: None if self._quiet else self.guarded(self.load_live))
        self.mode_dd.on_update(lambda _: self.guarded(self.load_live))
        self.agent_dd.on_update(lambda _: self.guarded(self.load_live))
        self.play_btn.on_click(lambda _: self._toggle_play())
        self.step_btn.on_click(lambda _: self.guarded(self.step))
        self.reset_btn.on_click(lambda _: self.guarded(self.load_live))
        self.open_btn.on_click(lambda _: self.guarded(lambda: self.open_record(self.record_path.value)))
        self.timeline.on_update(lambda _: self.guarded(lambda: self.show_replay(int(self.timeline.value))))
        self.inspect.on_update(lambda _: self.guarded(self.draw))
        self.results_btn.on_click(lambda _: self.guarded(lambda: self.open_results(self.results_path.value)))
        self.results_sort.on_update(lambda _: self.guarded(self._list_results))
        self.results_dd.on_update(lambda _: None if self._quiet else self.guarded(self.open_result_episode))
        self.jump_dd.on_update(lambda _: None if self._quiet else self.guarded(self.jump_to_disagreement))
        for h in self.enable_cb + self.weight_sl:
            h.on_update(lambda _: self.guarded(self.on_weights))
        self.export_btn.on_click(lambda event: self.guarded(lambda: self.export(event.client)))

    def _scene_ids(self, split: str) -> list[str]:
        return [e["id"] for e in list_scenes() if e["split"] == split and (Path(e["path"]) / "scene.json").is_file()]

    def _on_split(self) -> None:
        ids = self._scene_ids(self.split.value)
        if ids:
            self.scene_dd.options = ids
            self.scene_dd.value = ids[0]

    def guarded(self, fn) -> None:
        """Run a GUI action; bad input shows a message and a log line, never kills the server."""
        try:
            with self.lock:
                fn()
        except (MPAError, KeyError, IndexError, ValueError, OSError) as exc:
            log.error("%s", exc)
            self.status.content = f"**Error:** {exc}"

    # -------------------------------------------------------------- sessions
    @property
    def weights(self) -> np.ndarray:
        return np.array([s.value for s in self.weight_sl], float)

    @property
    def enabled(self) -> np.ndarray:
        return np.array([c.value for c in self.enable_cb], bool)

    def set_scene(self, scene) -> None:
        self.scene = scene
        self.server.scene.reset()
        layers.add_static_scene(self.server, scene)
        self.renderer = None
        if scene.splats is not None:
            from mpa.render.observer import SceneRenderer

            self.renderer = SceneRenderer(scene)
        for client in self.server.get_clients().values():
            self._place_camera(client)

    def _place_camera(self, client) -> None:
        """Chase view: behind and above the ego's start, looking down the road."""
        if self.scene is None:
            return
        e = self.scene.ego_log[0]
        c, s = np.cos(e[2]), np.sin(e[2])
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position = (e[0] - 22 * c, e[1] - 22 * s, 16.0)
        client.camera.look_at = (e[0] + 12 * c, e[1] + 12 * s, 0.0)

    def load_live(self, scene_ref: str | None = None) -> None:
        scene = load_scene(resolve_scene(scene_ref or self.scene_dd.value))
        self._quiet = True
        try:  # show what is loaded in the dropdowns
            entry = next((e for e in list_scenes() if e["id"] == scene.id), None)
            if entry is not None and entry["split"] in self.split.options:
                self.split.value = entry["split"]
                self.scene_dd.options = self._scene_ids(entry["split"])
                self.scene_dd.value = scene.id
        finally:
            self._quiet = False
        self.replay = None
        self.playing = False
        self.set_scene(scene)
        self.live = LiveSession(scene, self.agent_dd.value, seed=self.seed, mode=self.mode_dd.value)
        self.live.set_weights(self.weights, self.enabled)
        self.frame = None
        note = self.live.weight_note
        self.status.content = f"**Live:** {scene.id} - {scene.description}" + (f" ({note})" if note else "")
        self.step()

    def step(self) -> Frame | None:
        if self.live is None:
            raise MPAError("no live episode: choose a scene")
        if self.live.done:
            self.playing = False
            self.status.content = f"**Episode over:** {self.live.driver.recorder.termination}"
            return self.frame
        self.frame = self.live.step()
        self.draw()
        if self.live.learned:
            self._update_disagreements()
        return self.frame

    def open_record(self, path: str) -> None:
        folder = Path(path).expanduser()
        record = EpisodeRecord.load(folder)
        scene_id = record.meta.get("scene", "")
        try:
            scene = load_scene(resolve_scene(scene_id))
        except MPAError:
            scene = None
        self.live = None
        self.playing = False
        if scene is not None:
            self.set_scene(scene)
        self.replay = ReplayIndex(record)
        self.timeline.max = max(len(self.replay) - 1, 1)
        self.timeline.disabled = False
        self.timeline.value = 0
        self.status.content = f"**Replay:** {folder.name} ({len(self.replay)} frames, {record.meta.get('termination')})"
        self.show_replay(0)
        self._update_disagreements()

    def show_replay(self, i: int) -> None:
        if self.replay is None:
            return
        self.frame = self.replay.frame(min(max(i, 0), len(self.replay) - 1), self.weights, self.enabled)
        self.draw()

    def on_weights(self) -> None:
        if self.live is not None:
            self.live.set_weights(self.weights, self.enabled)
            if self.live.frames:
                self.frame = self.live.frames[-1]
        elif self.replay is not None and self.frame is not None:
            self.frame = self.replay.frame(self.frame.step, self.weights, self.enabled)
        if self.frame is not None:
            self.draw()

    def open_results(self, path: str) -> None:
        from mpa_viz.results import load_results

        self.results_rows = load_results(path)
        self._list_results()
        self.status.content = f"**Results:** {len(self.results_rows)} episodes in {path}"

    def _list_results(self) -> None:
        from mpa_viz.results import label, sort_rows

        self.results_rows = sort_rows(self.results_rows, self.results_sort.value)
        self._quiet = True
        try:
            self.results_dd.options = ["-"] + [label(r) for r in self.results_rows]
            self.results_dd.value = "-"
        finally:
            self._quiet = False

    def open_result_episode(self) -> None:
        from mpa_viz.results import label

        chosen = self.results_dd.value
        for r in self.results_rows:
            if label(r) == chosen:
                self.open_record(r["record"])
                return

    def disagreements(self) -> list[int]:
        if self.live is not None:
            return self.live.disagreements()
        if self.replay is not None:
            return self.replay.disagreements(self.weights, self.enabled)
        return []

    def _update_disagreements(self) -> None:
        steps = self.disagreements()
        self._quiet = True
        try:
            self.jump_dd.options = ["-"] + [str(i) for i in steps]
            self.jump_dd.value = "-"
        finally:
            self._quiet = False
        f = self.frame
        learned = f is not None and f.q_true is not None
        self.disagree_md.content = (
            f"learned choice != oracle choice at **{len(steps)}** steps" if learned or steps else "no learned Q here"
        )

    def jump_to_disagreement(self) -> None:
        if self.jump_dd.value == "-":
            return
        i = int(self.jump_dd.value)
        if self.replay is not None:
            self.timeline.value = i  # moves the replay (its handler draws)
            self.show_replay(i)
        elif self.live is not None and i < len(self.live.frames):
            self.frame = self.live.frames[i]
            self.draw()

    def _toggle_play(self) -> None:
        self.playing = not self.playing

    # ------------------------------------------------------------------ draw
    def draw(self) -> None:
        f = self.frame
        if f is None:
            return
        layers.draw_frame(self.server, f, inspected=int(self.inspect.value))
        m = f.metrics
        line = " | ".join(f"{k.upper()} {m[k]:.1f}" for k in ("rc", "nc", "dac", "ttc", "com", "hdscore") if k in m)
        best = f.chosen if f.chosen >= 0 else f.best
        text = f"step {f.step} t={f.time:.2f} s  \n{line}  \nbest candidate: {best}"
        if f.q_true is not None:
            text += f" (oracle's choice: {f.oracle_best})"
        self.metrics_md.content = text
        self._draw_chart(f)
        if self.cameras_cb.value and self.renderer is not None and self.live is not None:
            st = self.live.driver.state
            outs = self.renderer.render(st.ego[0], st.agents[0], st.agent_valid[0], *CAMERA_HW)
            for name, o in outs.items():
                self.cam_images[name].image = o.rgb

    def _draw_chart(self, f: Frame) -> None:
        import plotly.graph_objects as go

        best = f.chosen if f.chosen >= 0 else f.best
        base_k = self._base_candidate(f)
        names = [*PRINCIPLE_NAMES, "total"]
        fig = go.Figure()
        picks = [("chosen" if f.chosen >= 0 else "best", best), ("base plan", base_k)]
        if 0 <= int(self.inspect.value) < len(f.q):
            picks.append((f"candidate {int(self.inspect.value)}", int(self.inspect.value)))
        learned = f.q_true is not None
        for label, k in picks:
            b = f.breakdown(k)
            if b:
                fig.add_bar(name=f"{label} (learned Q)" if learned else label, x=names, y=[b[n] for n in names])
            if learned and label != "base plan":  # the simulator's Q of the same candidate beside it
                o = f.oracle_breakdown(k)
                if o:
                    fig.add_bar(name=f"{label} (oracle Q)", x=names, y=[o[n] for n in names])
        fig.update_layout(
            barmode="group", height=220, margin=dict(l=10, r=10, t=10, b=10), legend=dict(orientation="h")
        )
        if self.chart is None:
            with self.server.gui.add_folder("Principle breakdown"):
                self.chart = self.server.gui.add_plotly(fig, aspect=1.6)
        else:
            self.chart.figure = fig

    @staticmethod
    def _base_candidate(f: Frame) -> int:
        """The unrotated, unscaled augmentation (the base plan itself)."""
        if not len(f.candidates_world):
            return -1
        d = np.abs(f.candidates_world - f.base_world[None]).sum((1, 2))
        return int(np.argmin(d))

    # ---------------------------------------------------------------- export
    def export(self, client=None) -> dict[str, Path]:
        if self.live is not None:
            record = self.live.partial_record()
        elif self.replay is not None:
            record = self.replay.record
        else:
            raise MPAError("nothing to export: start or open an episode")
        return self.export_record(record, client)

    def export_record(self, record: EpisodeRecord, client=None) -> dict[str, Path]:
        from mpa.records.atomic import write_text
        from mpa.records.hugsim_format import write_hugsim

        stem = _safe_name(f"{record.meta.get('scene', 'episode')}_seed{record.meta.get('seed', 0)}")
        folder = (self.out_dir / stem).resolve()
        if self.out_dir not in folder.parents:
            raise MPAError(f"export path {folder} leaves the output folder {self.out_dir}")
        folder.mkdir(parents=True, exist_ok=True)
        metrics = record.meta.get("metrics", {})
        write_text(
            folder / "metrics.json",
            json.dumps(
                {"meta": {k: v for k, v in record.meta.items() if k != "metrics"}, "metrics": metrics},
                indent=1,
                default=str,
            ),
        )
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(
            [
                "step",
                "time",
                "nc",
                "dac",
                "ttc",
                "com",
                "score",
                "rc",
                "collision",
                *[f"r_{n}" for n in PRINCIPLE_NAMES],
            ]
        )
        a = record.arrays
        for i in range(record.num_steps):
            w.writerow(
                [
                    i,
                    a["timestamps"][i],
                    *a["frame_metrics"][i].round(6),
                    a["rc"][i],
                    int(a["collision"][i]),
                    *a["rewards"][i].round(6),
                ]
            )
        write_text(folder / "frames.csv", buf.getvalue())
        write_hugsim(folder / "hugsim", record.hugsim_frames(), a["ground_points"], a["obstacle_points"])
        paths = {"json": folder / "metrics.json", "csv": folder / "frames.csv", "pkl": folder / "hugsim" / "data.pkl"}
        if client is not None:
            for key in ("json", "csv", "pkl"):
                client.send_file_download(paths[key].name, paths[key].read_bytes())
        self.status.content = f"**Exported** to {folder}"
        return paths


def main(
    scene: str | None = None,
    record: str | None = None,
    splats: str | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    out: str = "out/viz",
    seed: int = 0,
    serve_seconds: float | None = None,
) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    server = viser.ViserServer(host=host, port=port, verbose=False)
    app = ViewerApp(server, Path(out), seed=seed)
    if splats:
        from mpa.render.splats import read_ply

        app.guarded(lambda: layers.add_splats(server, read_ply(splats)))
    elif record:
        app.guarded(lambda: app.open_record(record))
    else:
        app.guarded(lambda: app.load_live(scene or "straight_lead"))
    log.info("viewer on http://%s:%d", host, port)
    start = time.time()
    last = 0.0
    while serve_seconds is None or time.time() - start < serve_seconds:  # the play loop
        time.sleep(0.02)
        if not app.playing:
            continue
        now = time.time()
        if app.live is not None:
            app.guarded(app.step)
        elif app.replay is not None and now - last >= 0.25 / max(app.speed.value, 1e-3):
            last = now
            nxt = int(app.timeline.value) + 1
            if nxt >= len(app.replay):
                app.playing = False
            else:
                app.timeline.value = nxt
    server.stop()
