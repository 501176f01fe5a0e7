"""The viser app: live stepping, replay scrubbing, principle ablation, cameras, metrics, export.

``ViewerApp`` builds the GUI and reacts to it; the play loop lives in ``main``.

The GUI is viser's server-level GUI: every connected browser sees and drives the same episode
(one shared viewer), while the camera, notices of rejected input and export downloads are per
client. Nothing a client sends or a file holds may stop the server or leave the shared state half
updated:

- every value a client sends goes through :class:`mpa_viz.guard.ClientGuard` first (options,
  bounds, finiteness, types; only ``value`` may be set); a rejected one never lands, the sender's
  widget is put back and the status line says why;
- every action runs in :meth:`ViewerApp.guarded`: an MPAError (a bad file or value) is logged as
  one line, any other exception with its traceback, both shown in the status line; the action
  builds what it needs (scene, session, record index, first frame) before it replaces the current
  state, so a failure leaves the last good episode in place and Reset / Step keep working;
- folders typed into the panel (record, results) must lie inside the allowed roots (the working
  folder, the export folder and what was given on the command line); scenes come from the
  catalog by id, never from a client-typed path.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from pathlib import Path

import numpy as np
import viser

from mpa.errors import InputError, MPAError
from mpa.geometry import Box
from mpa.records.episode import EpisodeRecord
from mpa.scene.catalog import list_scenes, resolve_scene, unbuilt
from mpa.scene.io import load_scene
from mpa.sim.rewards import PRINCIPLE_NAMES
from mpa.storage.names import check_name, is_safe_name
from mpa_viz import chart, layers
from mpa_viz.frames import Frame, ReplayIndex
from mpa_viz.guard import ClientGuard
from mpa_viz.live import LiveSession

log = logging.getLogger("mpa_viz")
CAMERA_HW = (90, 160)
EXPORT_KIND = "mpa viz export"
VIEW_MODES = ("chase", "top-down", "free")
MAX_MESSAGE = 400


def _zip_folder(folder: Path) -> bytes:
    """The files of ``folder`` (paths relative to its parent) as a zip archive, in name order."""
    import io
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            z.write(path, path.relative_to(folder.parent).as_posix())
    return buf.getvalue()


def _safe_name(text: str) -> str:
    """A path component made of ``text``: other characters become ``_``, no leading dot or ``..``."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", str(text))
    name = re.sub(r"\.{2,}", "_", name).lstrip("._-")[:80]
    return name or "episode"


def _md(text: object) -> str:
    """Text shown in a markdown panel: escaped (a file's content is not markup) and short."""
    text = str(text)
    if len(text) > MAX_MESSAGE:
        text = text[: MAX_MESSAGE - 3] + "..."
    return re.sub(r"([\\`*_{}\[\]()<>#+!|~])", r"\\\1", text).replace("\n", " ")


def available_agents() -> list[str]:
    """The agents whose checkpoints are installed (the registry's list)."""
    from mpa.registry import installed_agents

    return installed_agents()


def _candidate_names(agent: str, k: int) -> list[str] | None:
    """``mpa.method.options.candidate_names`` (imported here: the module loads torch)."""
    from mpa.method.options import candidate_names

    return candidate_names(agent, k)


class ViewerApp:
    def __init__(
        self,
        server: viser.ViserServer,
        out_dir: Path = Path("out/viz"),
        seed: int = 0,
        roots: list[str | Path] | None = None,
    ):
        self.server = server
        self.out_dir = Path(out_dir).resolve()
        self.seed = seed
        # folders a client may open through the panel: these and everything inside them
        self.roots = [Path(r).resolve() for r in (roots if roots is not None else [Path.cwd()])] + [self.out_dir]
        self.lock = threading.RLock()
        self.live: LiveSession | None = None
        self._quiet = False  # set while the app itself changes a dropdown
        self.replay: ReplayIndex | None = None
        self.frame: Frame | None = None
        self.candidate_names: list[str] | None = None  # what each candidate is (MPA agents), for the chart
        self._playing = False
        self.previous_choice: tuple[int, int] | None = None  # (step, best before the last weight change)
        self.ended: tuple[np.ndarray, str] | None = None  # (ego box, why) where the episode ended
        self.scene = None
        self.renderer = None
        self.unbuilt_note: str | None = None  # set by _entries: how many catalog scenes are not built
        self.guard = ClientGuard(server, self._report_rejection)
        self._build_gui()
        server.on_client_connect(self._place_camera)

    # ------------------------------------------------------------------ GUI
    def _entries(self) -> list[dict]:
        """The catalog's scenes that exist on disk ([] with a message when the catalog is bad)."""
        try:
            entries = list_scenes()
            self.unbuilt_note = unbuilt(entries)  # the suite of a fresh clone: listed, not built
            return [e for e in entries if e["built"]]
        except Exception as exc:
            self._error(exc)
            return []

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large")  # room for the breakdown chart and its table
        self.status = gui.add_markdown("**MPA viewer** - choose a scene")
        self.busy_md = gui.add_markdown("")  # names a long action while it runs
        tabs = gui.add_tab_group()
        entries = self._entries()
        startup_error = self.status.content if entries == [] else None
        try:
            agents = available_agents()
        except Exception as exc:
            self._error(exc)
            agents = ["route-follower"]
        with tabs.add_tab("Live"):
            splits = sorted({e["split"] for e in entries}) or ["demo"]
            self.split = gui.add_dropdown("Split", splits, initial_value="demo" if "demo" in splits else splits[0])
            if self.unbuilt_note:
                gui.add_markdown(f"Only built scenes are listed. {self.unbuilt_note}.")
            self.scene_dd = gui.add_dropdown("Scene", self._scene_ids(self.split.value, entries) or ["-"])
            self.agent_dd = gui.add_dropdown("Agent", agents)
            self.mode_dd = gui.add_dropdown(
                "Execute", ["base", "oracle"], hint="base: the agent's plan; oracle: the best weighted candidate"
            )
            self.play_btn = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY, hint="space: play / pause")
            self.step_btn = gui.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.reset_btn = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.cameras_cb = gui.add_checkbox("Cameras", True)
        self.splats_dd = gui.add_dropdown(
            "Splats",
            list(layers.SPLAT_LEVELS),
            initial_value="preview",
            hint="the browser draws every splat each frame: preview keeps software WebGL interactive",
        )
        self.view_dd = gui.add_dropdown(
            "View",
            list(VIEW_MODES),
            initial_value="chase",
            hint="chase / top-down follow the ego at your zoom; free: yours",
        )
        with tabs.add_tab("Replay"):
            self.record_path = gui.add_text("Record folder", "")
            self.open_btn = gui.add_button("Open record")
            self.timeline = gui.add_slider("Frame", 0, 1, 1, 0, disabled=True)
            self.replay_play_btn = gui.add_button("Play replay", icon=viser.Icon.PLAYER_PLAY)
            self.speed = gui.add_slider("Speed", 0.25, 4.0, 0.25, 1.0, hint="frames per 0.25 s")
        with tabs.add_tab("Results"):
            self.results_path = gui.add_text("Results folder", "out/results")
            self.results_btn = gui.add_button("Open results")
            self.results_sort = gui.add_dropdown("Sort by", ["hdscore", "agent", "scene"])
            self.results_dd = gui.add_dropdown("Episode", ["-"], hint="HDScore | agent | scene | seed")
            self.results_rows: list[dict] = []
        with gui.add_folder("Principles"):
            self.principles_md = gui.add_markdown("")
            self.enable_cb = [gui.add_checkbox(f"use {n}", True) for n in PRINCIPLE_NAMES]
            from mpa.sim.rewards import PrincipleWeights

            defaults = PrincipleWeights().as_array()
            self.weight_sl = [
                gui.add_slider(f"w {n}", 0.0, 50.0, 0.5, float(w)) for n, w in zip(PRINCIPLE_NAMES, defaults)
            ]
            gui.add_image(layers.colorbar_image(), label="candidates by rank: worst -> best")
            gui.add_markdown(
                "green: best under these weights; cyan: best before the last change; "
                "orange: what the agent executed (where different); white: base plan; yellow: inspected"
            )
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
        with gui.add_folder("Principle breakdown"):
            w, h = chart.SIZE
            self.chart_image = gui.add_image(
                np.full((h, w, 3), 255, np.uint8), label="w * Q of the marked candidates", format="png"
            )
            self.chart_md = gui.add_markdown("")
        with gui.add_folder("Cameras", expand_by_default=False):
            blank = np.zeros((*CAMERA_HW, 3), np.uint8)
            self.cam_images = {}
            from mpa.render.cameras import NUSCENES_RIG

            for spec in NUSCENES_RIG:
                self.cam_images[spec.name] = gui.add_image(blank, label=spec.name)
        with gui.add_folder("Export"):
            self.export_btn = gui.add_button("Export JSON / CSV / HUGSIM")
        on = self._on
        on(self.split, self._on_split, quiet=True)
        on(self.scene_dd, self.load_live, quiet=True, busy="loading the episode")
        on(self.mode_dd, self.load_live, busy="loading the episode")
        on(self.agent_dd, self.load_live, busy="loading the agent")
        on(self.play_btn, self._toggle_play)
        on(self.replay_play_btn, self._toggle_play)
        on(self.splats_dd, self._redraw_scene)
        on(self.step_btn, self.step)
        on(self.reset_btn, self.load_live, busy="restarting the episode")
        on(self.cameras_cb, lambda: None)
        on(self.record_path, lambda: None)
        on(
            self.open_btn,
            lambda: self.open_record(self.user_folder(self.record_path.value, "record folder")),
            busy="opening the record",
        )
        on(self.timeline, lambda: self.show_replay(int(self.timeline.value)), quiet=True)
        on(self.speed, lambda: None)
        on(self.inspect, self.draw)
        on(self.results_path, lambda: None)
        on(self.results_btn, lambda: self.open_results(self.user_folder(self.results_path.value, "results folder")))
        on(self.results_sort, self._list_results)
        on(self.results_dd, self.open_result_episode, quiet=True)
        on(self.jump_dd, self.jump_to_disagreement, quiet=True)
        for h in self.enable_cb + self.weight_sl:
            on(h, self.on_weights)
        self.guard.on_update(
            self.export_btn, lambda event: self.guarded(lambda: self.export(event.client), busy="exporting")
        )
        if startup_error is not None:
            self.status.content = startup_error

    def _on(self, handle, action, quiet: bool = False, busy: str | None = None) -> None:
        """Run ``action`` when a client changes ``handle`` (its value checked by the guard);
        with ``quiet``, not when the app itself changes it inside a quiet section; with ``busy``,
        the status line says so while it runs."""

        def run(event) -> None:
            if quiet and self._quiet and event.client_id is None:
                return
            self.guarded(action, busy=busy)

        self.guard.on_update(handle, run)

    def _scene_ids(self, split: str, entries: list[dict] | None = None) -> list[str]:
        return [e["id"] for e in (self._entries() if entries is None else entries) if e["split"] == split]

    def _on_split(self) -> None:
        ids = self._scene_ids(self.split.value)
        if ids:
            self.scene_dd.options = ids
            self.scene_dd.value = ids[0]

    def _error(self, exc: BaseException) -> None:
        """Log an error and show it in the status line: an MPAError (bad input) as its message,
        anything else with its traceback in the log."""
        if isinstance(exc, MPAError):
            log.error("%s", exc)
            self.status.content = f"**Error:** {_md(exc)}"
        else:
            log.error("unexpected error", exc_info=exc)
            self.status.content = f"**Error:** {_md(f'{type(exc).__name__}: {exc}')} (details in the log)"

    def guarded(self, fn, busy: str | None = None) -> bool:
        """Run a GUI action; bad input shows a message and a log line, never kills the server.
        True when the action succeeded. With ``busy`` (a long action: loading, opening,
        exporting) the busy line names it and the action buttons are disabled while it runs."""
        with self.lock:  # one action at a time: the buttons' disabled states are restored in order
            buttons = [self.step_btn, self.play_btn, self.reset_btn, self.open_btn, self.export_btn] if busy else []
            was = [b.disabled for b in buttons]
            try:
                if busy:
                    self.busy_md.content = f"**Working:** {_md(busy)} ..."
                    for b in buttons:
                        b.disabled = True
                fn()
                return True
            except Exception as exc:
                self._error(exc)
                return False
            finally:
                for b, d in zip(buttons, was):
                    b.disabled = d
                if busy:
                    self.busy_md.content = ""

    def _report_rejection(self, client, text: str) -> None:
        """A client's update was rejected: tell that client and show it in the status line."""
        self.status.content = f"**Rejected:** {_md(text)}"
        if client is not None:
            client.add_notification("Input rejected", text[:MAX_MESSAGE], auto_close_seconds=8.0, color="red")

    def user_folder(self, text: str, what: str) -> Path:
        """A folder typed into the panel: it must exist and lie inside one of the allowed roots."""
        if not isinstance(text, str) or not text.strip():
            raise InputError(f"{what}: enter a folder")
        if len(text) > 4096 or any(ord(c) < 32 for c in text):
            raise InputError(f"{what}: not a usable path")
        path = Path(text.strip()).expanduser()
        try:
            resolved = path.resolve()
        except (OSError, RuntimeError) as exc:
            raise InputError(f"{what} {text!r:.80}: cannot resolve ({exc})") from None
        if not any(resolved == r or r in resolved.parents for r in self.roots):
            allowed = ", ".join(str(r) for r in self.roots)
            raise InputError(f"{what} {resolved} is outside the folders this viewer may open ({allowed})")
        if not resolved.is_dir():
            raise InputError(f"{what} {resolved}: no such folder")
        return resolved

    def _choice(self, handle) -> str:
        """The dropdown's value, which must be one of its options (and not the '-' placeholder)."""
        value = handle.value
        if value not in handle.options or value == "-":
            raise InputError(f"{handle.label}: {value!r:.60} is not one of its options")
        return value

    def _scene_path(self, scene_id: str) -> Path:
        """A catalog scene by id (never a path a client typed)."""
        check_name(scene_id, "scene id")
        for e in self._entries():
            if e["id"] == scene_id:
                return Path(e["path"])
        raise InputError(f"scene {scene_id!r} is not in the scene catalog")

    # -------------------------------------------------------------- sessions
    @property
    def weights(self) -> np.ndarray:
        return np.array([s.value for s in self.weight_sl], float)

    @property
    def enabled(self) -> np.ndarray:
        return np.array([c.value for c in self.enable_cb], bool)

    def set_scene(self, scene) -> None:
        """Draw ``scene`` (or clear the world for None); on failure the previous scene is drawn
        again and the error raised."""
        renderer = None
        if scene is not None and scene.splats is not None:
            from mpa.render.observer import SceneRenderer

            renderer = SceneRenderer(scene)  # before the view changes: a failure leaves it as it was
        previous = self.scene
        try:
            self.server.scene.reset()
            if scene is not None:
                layers.add_static_scene(self.server, scene, splats=self._splat_level())
        except Exception:
            try:
                self.server.scene.reset()
                if previous is not None:
                    layers.add_static_scene(self.server, previous, splats=self._splat_level())
            except Exception:  # pragma: no cover - the previous scene drew before
                log.exception("could not redraw the previous scene")
            raise
        self.scene, self.renderer = scene, renderer
        for client in self.server.get_clients().values():
            self._place_camera(client)

    def _splat_level(self) -> str:
        return self._choice(self.splats_dd)

    def _redraw_scene(self) -> None:
        """The static layers again (another splat level), then the current frame."""
        if self.scene is not None:
            self.server.scene.reset()
            layers.add_static_scene(self.server, self.scene, splats=self._splat_level())
            self._set_ended(self.ended)  # the reset removed the end marker too
            self.draw()

    def _set_ended(self, ended: tuple[np.ndarray, str] | None) -> None:
        """Where and why the episode ended (None: not ended), drawn once when it changes."""
        self.ended = ended
        layers.mark_termination(self.server, *(ended or (None,)))

    def _place_camera(self, client) -> None:
        """Chase view: behind and above the ego's start, looking down the road."""
        if self.scene is None:
            return
        try:
            e = np.asarray(self.scene.ego_log[0], float)
            if not np.isfinite(e[:3]).all():
                return
            c, s = np.cos(e[2]), np.sin(e[2])
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = (e[0] - 22 * c, e[1] - 22 * s, 16.0)
            client.camera.look_at = (e[0] + 12 * c, e[1] + 12 * s, 0.0)
        except Exception:  # a camera is a nicety: never fail a connection or a load for it
            log.exception("could not place the camera")

    def load_live(self, scene_ref: str | None = None) -> None:
        """Start (or restart) a live episode: of ``scene_ref`` (a catalog id or a scene folder,
        from code or the command line) or of the Scene dropdown's choice. Everything is built
        first; the running episode is replaced only when all of it worked."""
        path = resolve_scene(scene_ref) if scene_ref else self._scene_path(self._choice(self.scene_dd))
        agent, mode = self._choice(self.agent_dd), self._choice(self.mode_dd)
        scene = load_scene(path)
        live = LiveSession(scene, agent, seed=self.seed, mode=mode)
        live.set_weights(self.weights, self.enabled)
        frame = live.step()
        names = _candidate_names(agent, len(frame.q))
        self.set_scene(scene)
        self.live, self.replay, self.frame, self.playing = live, None, frame, False
        self.candidate_names = names
        self._quiet = True
        try:  # show what is loaded in the dropdowns
            entry = next((e for e in self._entries() if e["id"] == scene.id), None)
            if entry is not None and entry["split"] in self.split.options:
                self.split.value = entry["split"]
                self.scene_dd.options = self._scene_ids(entry["split"]) or ["-"]
                self.scene_dd.value = scene.id
            self.timeline.disabled = True
        finally:
            self._quiet = False
        self._sync_principles(live.principles_off)
        self.previous_choice = None
        self._set_ended(None)
        self._mark_timeline({})
        note = live.weight_note
        self.status.content = f"**Live:** {_md(scene.id)} - {_md(scene.description)}" + (
            f" ({_md(note)})" if note else ""
        )
        self.draw()
        if live.learned:
            self._update_disagreements()

    def step(self) -> Frame | None:
        if self.live is None:
            raise InputError("no live episode: choose a scene")
        if self.live.done:
            self.playing = False
            self.status.content = f"**Episode over:** {_md(self.live.driver.recorder.termination)}"
            return self.frame
        self.frame = self.live.step()
        self.draw()
        if self.live.done:  # say where and why it ended, in the status and in the scene
            self.playing = False
            ended = f"{self.live.driver.recorder.termination} at step {self.frame.step}"
            self.status.content = f"**Episode over:** {_md(ended)}"
            self._set_ended((self.frame.ego_box, ended))
        if self.live.learned:
            self._update_disagreements()
        return self.frame

    def _record_scene(self, record: EpisodeRecord) -> tuple[object, str]:
        """The catalog scene a record names (None and why not, when there is none)."""
        scene_id = record.meta.get("scene", "")
        if not is_safe_name(scene_id):
            return None, f"its scene {scene_id!r:.60} is not a scene id"
        try:
            return load_scene(self._scene_path(scene_id)), ""
        except MPAError as exc:
            log.warning("record's scene: %s", exc)
            return None, f"scene {scene_id} not shown: {exc}"
        except Exception as exc:
            log.error("record's scene %s", scene_id, exc_info=exc)
            return None, f"scene {scene_id} not shown: {type(exc).__name__}: {exc}"

    def open_record(self, path: str | Path) -> None:
        """Replay a record folder. Read, checked and indexed first; the current episode is
        replaced only when that worked."""
        folder = Path(path).expanduser()
        record = EpisodeRecord.load(folder)
        replay = ReplayIndex(record, folder)
        first = replay.frame(0, self.weights, self.enabled)
        names = _candidate_names(str(record.meta.get("agent", "")), len(first.q))  # before the swap: it may load torch
        scene, note = self._record_scene(record)
        self.set_scene(scene)
        self.live, self.playing, self.replay, self.frame = None, False, replay, first
        self.candidate_names = names
        self._quiet = True
        try:
            self.timeline.value = 0
            self.timeline.max = max(len(replay) - 1, 1)
            self.timeline.disabled = False
            self.record_path.value = str(folder)  # the box names what is open (--record, a result, typed)
        finally:
            self._quiet = False
        self._sync_principles(
            {
                n: f"{record.meta.get('agent', 'the agent')} multiplied the {n} weight by 0"
                for n, v in zip(PRINCIPLE_NAMES, replay.weight_scale)
                if v == 0
            }
        )
        self.previous_choice = None
        termination = record.meta.get("termination")
        meta = record.meta
        name = f"{meta.get('agent', '?')} / {meta.get('scene', '?')} / seed {meta.get('seed', '?')}"
        last = len(replay) - 1
        ended = f"{termination} at frame {last}" if termination not in (None, "running") else termination
        ended_here = termination not in (None, "running")
        self._mark_timeline({0: "0", last: f"{termination} {last}" if ended_here else str(last)})
        self._set_ended((replay.frame(last).ego_box, f"{termination} (frame {last})") if ended_here else None)
        self.status.content = f"**Replay:** {_md(name)} ({len(replay)} frames, {_md(ended)})" + (
            f"  \n{_md(note)}" if note else ""
        )
        self.draw()
        self._update_disagreements()

    def show_replay(self, i: int) -> None:
        if self.replay is None:
            return
        self.frame = self.replay.frame(min(max(int(i), 0), len(self.replay) - 1), self.weights, self.enabled)
        self.draw()

    def advance_replay(self) -> None:
        """The play loop's replay step: the next frame, or stop at the end."""
        if self.replay is None:
            self.playing = False
            return
        nxt = int(self.timeline.value) + 1
        if nxt >= len(self.replay):
            self.playing = False
            return
        self._quiet = True
        try:
            self.timeline.value = nxt
        finally:
            self._quiet = False
        self.show_replay(nxt)  # here, so that a failure reaches the play loop (which stops)

    def on_weights(self) -> None:
        """Re-rank the shown candidates; where the best one moves, the old one is kept as the
        previous choice (drawn cyan) until the frame changes."""
        before = (self.frame.step, self.frame.best) if self.frame is not None else None
        if self.live is not None:
            self.live.set_weights(self.weights, self.enabled)
            if self.live.frames:
                self.frame = self.live.frames[-1]
        elif self.replay is not None and self.frame is not None:
            self.frame = self.replay.frame(self.frame.step, self.weights, self.enabled)
        if self.frame is not None:
            if before is not None and before[0] == self.frame.step and before[1] != self.frame.best:
                self.previous_choice = before
            self.draw()

    def open_results(self, path: str | Path) -> None:
        from mpa_viz.results import load_results

        rows = load_results(path)
        self.results_rows = rows
        self._list_results()
        self.status.content = f"**Results:** {len(rows)} episodes in {_md(path)}"

    def _list_results(self) -> None:
        from mpa_viz.results import label, sort_rows

        self.results_rows = sort_rows(self.results_rows, self._choice(self.results_sort))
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
        value = self._choice(self.jump_dd) if self.jump_dd.value != "-" else "-"
        if value == "-":
            return
        i = int(value)
        if self.replay is not None:
            self.timeline.value = min(i, len(self.replay) - 1)  # moves the replay (its handler draws)
            self.show_replay(i)
        elif self.live is not None and 0 <= i < len(self.live.frames):
            self.frame = self.live.frames[i]
            self.draw()
        self._quiet = True
        try:  # back to "-": choosing the same step again is a change the dropdown reports
            self.jump_dd.value = "-"
        finally:
            self._quiet = False

    def _mark_timeline(self, marks: dict[int, str]) -> None:
        """Labelled ticks on the replay's Frame slider (start, end and how the episode ended).
        viser takes marks at creation only; its slider keeps them as the ``_marks`` prop."""
        from viser._messages import GuiSliderMark

        try:
            self.timeline._marks = tuple(GuiSliderMark(value=float(k), label=v) for k, v in sorted(marks.items()))
        except Exception:  # a tick label is a nicety: never fail an open for it
            log.exception("could not mark the timeline")

    def _toggle_play(self) -> None:
        self.playing = not self.playing

    @property
    def playing(self) -> bool:
        return self._playing

    @playing.setter
    def playing(self, value: bool) -> None:
        """Play or pause; the play buttons say what a click will do."""
        self._playing = bool(value)
        icon = viser.Icon.PLAYER_PAUSE if self._playing else viser.Icon.PLAYER_PLAY
        for button, label in ((self.play_btn, "Play"), (self.replay_play_btn, "Play replay")):
            button.label = label.replace("Play", "Pause") if self._playing else label
            button.icon = icon

    def _sync_principles(self, off: dict[str, str]) -> None:
        """Disable the slider and switch of each principle the agent ignores (name -> why), say
        why, and enable the others."""
        for name, slider, box in zip(PRINCIPLE_NAMES, self.weight_sl, self.enable_cb):
            slider.disabled = box.disabled = name in off
        self.principles_md.content = "  \n".join(f"**{_md(n)} off:** {_md(why)}" for n, why in off.items())

    # ------------------------------------------------------------------ draw
    def draw(self) -> None:
        f = self.frame
        if f is None:
            return
        previous = self._previous(f)
        layers.draw_frame(self.server, f, inspected=int(self.inspect.value), previous=previous)
        m = f.metrics
        line = " | ".join(f"{k.upper()} {m[k]:.1f}" for k in ("rc", "nc", "dac", "ttc", "com", "hdscore") if k in m)
        text = f"step {f.step} t={f.time:.2f} s  \n{line}  \nbest under these weights: #{f.best}"
        if previous >= 0:
            text += f" (was #{previous} before the last change)"
        if f.chosen >= 0 and f.chosen != f.best:
            text += f"; executed: #{f.chosen}"
        if f.q_true is not None:
            text += f"; the oracle's choice: #{f.oracle_best}"
        self.metrics_md.content = text
        self._draw_chart(f)
        self._follow(f)
        if self.cameras_cb.value and self.renderer is not None:
            # live and replay alike: the six views rendered from the splats at the frame's poses
            ego = np.asarray(f.ego_box, float)[[Box.X, Box.Y, Box.YAW]]
            agents = np.asarray(f.agent_boxes, float).reshape(-1, 7)[:, [Box.X, Box.Y, Box.YAW]]
            valid = np.asarray(f.agent_valid, bool).reshape(-1)
            if len(agents) == len(self.renderer.assets) and np.isfinite(ego).all():
                outs = self.renderer.render(ego, np.nan_to_num(agents), valid, *CAMERA_HW)
                for name, o in outs.items():
                    self.cam_images[name].image = o.rgb

    def _previous(self, f: Frame) -> int:
        """The best candidate of this frame before the last weight change moved it (-1: none)."""
        p = self.previous_choice
        return p[1] if p is not None and p[0] == f.step and p[1] != f.best else -1

    def _follow(self, f: Frame) -> None:
        """Move every client's camera with the ego (``View``: chase behind it, top-down above it;
        free: left alone), keeping the distance the user zoomed to."""
        mode = self._choice(self.view_dd) if self.view_dd.value in VIEW_MODES else "free"
        if mode == "free":
            return
        x, y, yaw = (float(v) for v in np.asarray(f.ego_box, float)[[Box.X, Box.Y, Box.YAW]])
        if not np.isfinite([x, y, yaw]).all():
            return
        for client in self.server.get_clients().values():
            cam = client.camera
            try:
                here = np.asarray(cam.position) - np.asarray(cam.look_at)
            except AssertionError:  # viser: this client has not reported its camera yet
                continue
            try:
                dist = float(np.linalg.norm(here))
                dist = float(np.clip(dist if np.isfinite(dist) else 30.0, 5.0, 400.0))
                c, s = np.cos(yaw), np.sin(yaw)
                with client.atomic():
                    # position first: viser moves look_at with the position, so look_at is set after
                    if mode == "chase":  # behind and above, looking ahead along the heading
                        cam.up_direction = (0.0, 0.0, 1.0)
                        cam.position = (x + 8 * c - 0.8 * dist * c, y + 8 * s - 0.8 * dist * s, 0.6 * dist)
                        cam.look_at = (x + 8 * c, y + 8 * s, 0.0)
                    else:  # top-down, the heading pointing up the screen
                        cam.up_direction = (c, s, 0.0)
                        cam.position = (x, y, dist)
                        cam.look_at = (x, y, 0.0)
            except Exception:  # a camera is a nicety: never fail a frame for it
                log.exception("could not move the camera")

    def chart_bars(self, f: Frame) -> list[chart.Bar]:
        """The candidates that matter at this step (best, previous best, executed, base plan,
        inspected; for MPA also the simulator's Q of the best), with their weighted terms."""
        picks = [("best", f.best), ("previous", self._previous(f))]
        if f.chosen >= 0:
            picks.append(("executed", f.chosen))
        picks.append(("base plan", self._base_candidate(f)))
        if 0 <= int(self.inspect.value) < len(f.q):
            picks.append(("inspected", int(self.inspect.value)))
        # one bar per candidate: the base plan is often what the agent executed ("executed = base plan #0")
        labels: dict[int, list[str]] = {}
        for label, k in picks:
            if 0 <= k < len(f.q):
                labels.setdefault(k, []).append(label)
        columns = [(f"{' = '.join(names)} #{k}{self._origin(k)}", k, False) for k, names in labels.items()]
        if f.q_true is not None and 0 <= f.best < len(f.q_true):
            columns.append((f"best #{f.best} (oracle Q)", f.best, True))
        bars = []
        for label, k, oracle in columns:
            terms = f.contributions(k, oracle)
            if terms:
                q = (f.q_true if oracle else f.q)[k]
                total = (f.oracle_totals if oracle else f.totals)[k]
                ok = None if f.comfortable is None or not k < len(f.comfortable) else bool(f.comfortable[k])
                bars.append(chart.Bar(label, np.asarray(q, float), np.array(list(terms.values())), float(total), ok))
        return bars

    def _draw_chart(self, f: Frame) -> None:
        """Stacked w * Q terms with each total marked (an image: see mpa_viz.chart) and the
        numbers below it: a weight change shows as bars growing and the best one changing."""
        bars = self.chart_bars(f)
        self.chart_image.image = chart.breakdown_image(bars)
        self.chart_md.content = chart.breakdown_table(bars)

    def _origin(self, k: int) -> str:
        """ " (augmentation x0.1 +0 deg)" where candidate k is an augmentation of the base plan
        that an MPA agent ranked beside its samples; "" otherwise (the label says the rest)."""
        names = self.candidate_names
        if names is None or not 0 <= k < len(names) or not names[k].startswith("augmentation"):
            return ""
        return f" ({names[k]})"

    @staticmethod
    def _base_candidate(f: Frame) -> int:
        """The unrotated, unscaled augmentation (the base plan itself)."""
        if not len(f.candidates_world) or f.candidates_world.shape[1:] != f.base_world.shape:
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
        """The episode folder (``mpa.episodes.writer``: record, metrics.json, frames.csv, hugsim/)
        in a new folder ``out_dir/AGENT_SCENE_seedN_KKK`` (KKK: the first counter whose folder does
        not exist: an export never replaces anything); the client gets all its files as one zip."""
        from mpa.episodes.writer import write_episode
        from mpa.storage.outputs import staged_folder, write_marker

        meta = record.meta if isinstance(record.meta, dict) else {}
        stem = f"{meta.get('agent', 'agent')}_{meta.get('scene', 'episode')}_seed{meta.get('seed', 0)}"
        stem = check_name(_safe_name(stem), "export name")
        with self.lock:  # one export picks a counter at a time
            self.out_dir.mkdir(parents=True, exist_ok=True)
            n = 1
            while (self.out_dir / f"{stem}_{n:03d}").exists() or (self.out_dir / f"{stem}_{n:03d}.zip").exists():
                n += 1
            folder = (self.out_dir / f"{stem}_{n:03d}").resolve()
            if self.out_dir not in folder.parents:
                raise InputError(f"export path {folder} leaves the output folder {self.out_dir}")
            with staged_folder(folder, lambda f: False, lambda rel: False, "a new viewer export") as tmp:
                write_marker(tmp, EXPORT_KIND)
                write_episode(tmp, record)  # the same episode folder as `mpa sim run` and `mpa eval`
        paths = {"json": folder / "metrics.json", "csv": folder / "frames.csv", "pkl": folder / "hugsim" / "data.pkl"}
        paths["zip"] = folder.parent / f"{folder.name}.zip"
        data = _zip_folder(folder)
        from mpa.storage.atomic import write_bytes

        write_bytes(paths["zip"], data)
        if client is not None:
            client.send_file_download(paths["zip"].name, data)
        self.status.content = f"**Exported** to {_md(folder)} (and {_md(paths['zip'].name)})"
        return paths

    def open_splats(self, path: str | Path) -> None:
        """Show a splat PLY (the ``--splats`` mode)."""
        from mpa.render.splats import read_ply

        cloud = read_ply(path)
        layers.add_splats(self.server, cloud, source=str(path))
        self.status.content = f"**Splats:** {_md(Path(path).name)} ({len(cloud)} gaussians)"


def main(
    scene: str | None = None,
    record: str | None = None,
    splats: str | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    out: str = "out/viz",
    seed: int = 0,
    serve_seconds: float | None = None,
    allow: list[str] | None = None,
) -> None:
    """Serve the viewer. Folders typed into the panel may lie under the working folder, the
    export folder, the folder of ``record`` / ``splats`` and the folders in ``allow``."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from mpa.threads import configure

    configure()  # thread counts and short OpenMP spins (issue 15)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    roots = [Path.cwd(), *(Path(p).expanduser() for p in allow or [])]
    roots += [Path(p).expanduser().resolve().parent for p in (record, splats) if p]
    app = ViewerApp(server, Path(out), seed=seed, roots=roots)
    if splats:
        app.guarded(lambda: app.open_splats(splats))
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
        try:
            if app.live is not None:
                ok = app.guarded(app.step)
            elif app.replay is not None and now - last >= 0.25 / max(float(app.speed.value), 1e-3):
                last = now
                ok = app.guarded(app.advance_replay)
            else:
                ok = True
        except Exception:  # pragma: no cover - guarded catches; the loop must never end on an error
            log.exception("play loop")
            ok = False
        if not ok:
            app.playing = False  # one error, not one per tick
    server.stop()
