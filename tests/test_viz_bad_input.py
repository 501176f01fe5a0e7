"""The viewer against bad input: values a client sends through the websocket outside a widget's
options or bounds (two real websocket clients, no browser), and damaged records, scenes,
results folders and splat files. The server must reject or report each one, keep the last
good state and keep serving every client."""

import json
import logging
import math
import shutil
import socket
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import viser
import zstandard
from websockets.sync.client import connect

from mpa.config import SimConfig
from mpa.episodes.runner import SelectionConfig, run_episode
from mpa.records.episode import EpisodeRecord
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene
from mpa_viz import layers
from mpa_viz.app import ViewerApp, main


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout: float = 120.0) -> bool:  # a deadline far above the normal time (busy machines)
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


class WsClient:
    """A viser client as the browser is one: a websocket with viser's subprotocol, a camera
    message to count as connected, GuiUpdateMessages sent as msgpack; what the server sends is
    decoded (zstd + msgpack) and kept."""

    def __init__(self, port: int):
        self.ws = connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            compression=None,
        )
        self.messages: list[dict] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()
        self._send(
            {
                "type": "ViewerCameraMessage",
                "wxyz": [1.0, 0.0, 0.0, 0.0],
                "position": [0.0, 0.0, 10.0],
                "fov": 1.0,
                "near": 0.01,
                "far": 1000.0,
                "image_height": 600,
                "image_width": 800,
                "look_at": [0.0, 0.0, 0.0],
                "up_direction": [0.0, 0.0, 1.0],
            }
        )

    def _read(self) -> None:
        dctx = zstandard.ZstdDecompressor()
        try:
            for raw in self.ws:
                n, c = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
                batch = msgspec.msgpack.decode(dctx.decompress(raw[16 : 16 + c], max_output_size=n))["messages"]
                with self._lock:
                    self.messages.extend(batch)
        except Exception:
            pass

    def _send(self, payload: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(payload))

    def update(self, handle, updates: dict) -> None:
        self._send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": updates})

    def set(self, handle, value) -> None:
        self.update(handle, {"value": value})

    def click(self, button) -> None:
        self.set(button, True)

    def values_sent(self, handle) -> list:
        with self._lock:
            return [
                m["updates"]["value"]
                for m in self.messages
                if m.get("type") == "GuiUpdateMessage"
                and m.get("uuid") == handle._impl.uuid
                and "value" in m["updates"]
            ]

    def close(self) -> None:
        self.ws.close()


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    root = tmp_path_factory.mktemp("viewer")
    port = _free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    app = ViewerApp(server, root / "exports", roots=[root])
    assert app.guarded(lambda: app.load_live("straight_lead"))
    a, b = WsClient(port), WsClient(port)
    assert _wait(lambda: len(server.get_clients()) == 2)
    yield app, a, b, root
    a.close()
    b.close()
    time.sleep(0.2)
    with app.lock:  # let a running action finish before the server stops
        server.stop()


@pytest.fixture(scope="module")
def good_record(tmp_path_factory):
    demo = load_scene(resolve_scene("straight_lead"))
    rec = run_episode(
        demo,
        make_agent("route-follower"),
        seed=0,
        config=SimConfig(max_steps=6),
        selection=SelectionConfig(candidates=True),
    )
    return rec.save(tmp_path_factory.mktemp("records") / "good")


def _status(app) -> str:
    return app.status.content.replace("\\", "")  # the status line escapes markdown


def _steps_work(app, client) -> None:
    """A click on Step from ``client`` advances the live episode."""
    before = app.frame.step
    client.click(app.step_btn)
    assert _wait(lambda: app.frame is not None and app.frame.step == before + 1), _status(app)


def _reset_works(app, client) -> None:
    live = app.live
    client.click(app.reset_btn)
    assert _wait(lambda: app.live is not live and app.frame is not None and app.frame.step == 0), _status(app)
    assert _wait(lambda: not app.step_btn.disabled)  # the busy state of the reload has ended


# (widget attribute, value a client sends): each must be rejected
BAD_VALUES = [
    ("scene_dd", "../../etc"),
    ("scene_dd", "/etc"),
    ("scene_dd", 5),
    ("scene_dd", None),
    ("scene_dd", ["straight_lead"]),
    ("agent_dd", "no-such-agent"),
    ("agent_dd", "../assets/x"),
    ("mode_dd", "rm -rf"),
    ("split", "../.."),
    ("results_sort", "__class__"),
    ("jump_dd", "7"),
    ("results_dd", "../record"),
    ("weight_sl.0", math.inf),
    ("weight_sl.0", -math.inf),
    ("weight_sl.0", math.nan),
    ("weight_sl.0", -500),
    ("weight_sl.1", 50.5),
    ("weight_sl.2", 1e308),
    ("weight_sl.2", "3"),
    ("weight_sl.3", True),
    ("weight_sl.3", [1.0]),
    ("weight_sl.3", 0.3),  # off the 0.5 step grid
    ("inspect", 21),
    ("inspect", -2),
    ("inspect", 0.5),
    ("inspect", math.nan),
    ("speed", 0.0),
    ("speed", math.inf),
    ("timeline", 3),  # disabled in live mode
    ("enable_cb.0", "yes"),
    ("enable_cb.1", 1),
    ("enable_cb.2", None),
    ("cameras_cb", 0),
    ("record_path", "a\x00b"),
    ("record_path", "x" * 5000),
    ("record_path", 12),
    ("results_path", {"path": "/"}),
    ("step_btn", False),
    ("reset_btn", "x"),
]
# (widget, updates with properties other than the value): a client may set only values
BAD_PROPS = [
    ("agent_dd", {"options": ["x", "../../y"]}),
    ("weight_sl.0", {"max": 1e9}),
    ("weight_sl.0", {"value": 5.0, "min": -1e9}),
    ("scene_dd", {"disabled": True}),
    ("step_btn", {"update_cb": []}),
    ("reset_btn", {"removed": True}),
    ("inspect", {}),
]


def _handle(app, name: str):
    attr, _, index = name.partition(".")
    h = getattr(app, attr)
    return h[int(index)] if index else h


def _snapshot(h) -> tuple:
    props = tuple(getattr(h, p, None) for p in ("options", "min", "max", "step", "disabled"))
    return h.value, props, len(h._impl.update_cb), h._impl.removed


def _rejected(app, a, b, name: str, updates: dict) -> None:
    """Client ``a`` sends ``updates`` to widget ``name``: rejected, nothing changed on the server,
    ``a``'s widget put back, ``b`` never sees it."""
    h = _handle(app, name)
    before, n_rejected = _snapshot(h), app.guard.rejected_count
    n_sent_a, n_sent_b = len(a.values_sent(h)), len(b.values_sent(h))
    a.update(h, updates)
    assert _wait(lambda: app.guard.rejected_count > n_rejected), f"{name} {updates!r} not rejected"
    assert _snapshot(h) == before, f"{name} {updates!r} landed"
    assert "Rejected" in _status(app) and h.label in _status(app)
    if not name.endswith("_btn"):  # the sender's widget is put back to the server's value
        assert _wait(lambda: len(a.values_sent(h)) > n_sent_a), name
        assert a.values_sent(h)[-1] == h.value
    assert len(b.values_sent(h)) == n_sent_b  # the other client never saw it


def test_out_of_range_values_from_a_client_are_rejected_and_the_others_keep_working(viewer):
    app, a, b, _ = viewer
    assert app.guard.installed
    for table, make in ((BAD_VALUES, lambda v: {"value": v}), (BAD_PROPS, lambda u: u)):
        for name, bad in table:
            _rejected(app, a, b, name, make(bad))
    # valid values from the same client still land and act (a re-ranking of the shown candidates)
    a.set(app.weight_sl[0], 2.5)
    assert _wait(lambda: app.weights[0] == 2.5)
    f = app.frame
    assert _wait(lambda: np.allclose(f.totals, f.q @ (app.weights * app.enabled)))
    a.set(app.weight_sl[0], 1.0)
    assert _wait(lambda: app.weights[0] == 1.0)
    # Reset and Step work for both clients afterwards
    _reset_works(app, b)
    _steps_work(app, b)
    _steps_work(app, a)
    _reset_works(app, a)
    assert app.scene.id == "straight_lead" and "Error" not in _status(app)


def test_the_callback_check_alone_puts_a_bad_value_back(viewer):
    """Without the gate (viser applies the value and broadcasts it), the callback check rejects
    the value, restores the last good one for everybody and does not run the action."""
    app, a, b, _ = viewer
    app.guard.uninstall()
    try:
        live, n, scene_id = app.live, app.guard.rejected_count, app.scene_dd.value
        a.set(app.scene_dd, "../../etc")
        assert _wait(lambda: app.guard.rejected_count > n), app.guard.rejected[-3:]
        assert _wait(lambda: app.scene_dd.value == scene_id), app.scene_dd.value
        assert app.live is live  # the action (load_live) did not run
        good = app.weight_sl[2].value
        a.set(app.weight_sl[2], math.inf)
        assert _wait(lambda: app.guard.rejected_count > n + 1), app.guard.rejected[-3:]
        assert _wait(lambda: app.weight_sl[2].value == good), app.weight_sl[2].value
        sent = b.values_sent  # the other client gets the good value back
        assert _wait(lambda: sent(app.weight_sl[2])[-1:] == [good]), sent(app.weight_sl[2])[-3:]
    finally:
        app.guard.install()
    _reset_works(app, b)
    _steps_work(app, a)


def _typed(app, client, box, button, text: str, fragments: list[str]) -> None:
    """``client`` types ``text`` into ``box`` and clicks ``button``; the status shows ``fragments``."""
    client.set(box, text)
    assert _wait(lambda: box.value == text)
    app.status.content = "-"
    assert _wait(lambda: not button.disabled)  # not inside the busy state of the last click
    client.click(button)
    assert _wait(lambda: all(f in _status(app) for f in fragments)), (text, _status(app))


def test_folders_typed_into_the_panel_stay_inside_the_allowed_roots(viewer, good_record):
    app, a, b, root = viewer
    for text, fragment in (
        ("/etc", "outside the folders"),
        (str(root / ".." / ".."), "outside the folders"),
        (str(root / "missing"), "no such folder"),
        ("", "enter a folder"),
    ):
        _typed(app, a, app.record_path, app.open_btn, text, [fragment, "record folder"])
        _typed(app, a, app.results_path, app.results_btn, text, [fragment, "results folder"])
    assert app.live is not None and app.replay is None  # the live episode is still there
    _steps_work(app, b)
    # a record inside the roots opens through the panel (and Reset goes back to live)
    inside = shutil.copytree(good_record, root / "rec")
    a.set(app.record_path, str(inside))
    assert _wait(lambda: app.record_path.value == str(inside))
    a.click(app.open_btn)
    # the click is handled on the server's thread: the replay is set before the timeline opens
    assert _wait(lambda: app.replay is not None and not app.timeline.disabled), _status(app)
    assert app.live is None
    b.set(app.timeline, 3)
    assert _wait(lambda: app.frame.step == 3)
    _reset_works(app, a)


def _damaged_record(src: Path, dst: Path, meta=None, arrays=None, raw_json: str | bytes | None = None) -> Path:
    """A copy of ``src`` with record.json replaced (``raw_json``) or edited (``meta(dict)``) and
    arrays edited (``arrays(dict)``)."""
    from safetensors.numpy import load_file, save_file

    shutil.copytree(src, dst)
    if raw_json is not None:
        (dst / "record.json").write_bytes(raw_json if isinstance(raw_json, bytes) else raw_json.encode())
    if meta is not None:
        m = json.loads((dst / "record.json").read_text())
        meta(m)
        (dst / "record.json").write_text(json.dumps(m))
    if arrays is not None:
        a = load_file(str(dst / "record.safetensors"))
        arrays(a)
        save_file(a, str(dst / "record.safetensors"))
    return dst


def _set(key, value):
    def edit(d):
        d[key] = value

    return edit


def _drop(key):
    return lambda d: d.pop(key)


# (name, record damage, a fragment the error must show; "ok:FIELD" where the viewer replays it
# (with a note) unless the reader refuses the field)
BAD_RECORDS = [
    ("json-string", dict(raw_json='"a record"'), "record.json"),
    ("json-list", dict(raw_json="[1, 2, 3]"), "record.json"),
    ("json-number", dict(raw_json="7"), "record.json"),
    ("json-broken", dict(raw_json='{"scene": '), "record.json"),
    ("json-binary", dict(raw_json=b"\xff\xfe\x00{"), "record.json"),
    ("agent-names-int", dict(meta=_set("agent_names", 5)), "agent_names"),
    ("agent-names-numbers", dict(meta=_set("agent_names", [1])), "agent_names"),
    ("selection-string", dict(meta=_set("selection", "oracle")), "selection"),
    ("weight-scale-text", dict(meta=_set("selection", {"agent_weight_scale": ["a", 1, 1, 1]})), "agent_weight_scale"),
    ("weight-scale-short", dict(meta=_set("selection", {"agent_weight_scale": [1, 1]})), "agent_weight_scale"),
    ("weight-scale-nan", dict(meta=_set("selection", {"agent_weight_scale": [1, 1, 1, float("nan")]})), "agent_weight"),
    ("scene-list", dict(meta=_set("scene", ["../../etc"])), "ok:scene"),
    ("scene-traversal", dict(meta=_set("scene", "../../etc")), "ok:scene"),
    ("termination-dict", dict(meta=_set("termination", {"x": [1]})), "ok:termination"),
    ("frame-metrics-missing", dict(arrays=_drop("frame_metrics")), "frame_metrics"),
    ("timestamps-nan", dict(arrays=lambda a: a["timestamps"].__setitem__(0, np.nan)), "timestamps"),
    ("ego-box-shape", dict(arrays=lambda a: a.__setitem__("ego_box", a["ego_box"][:, :3].copy())), "ego_box"),
    ("chosen-out-of-range", dict(arrays=lambda a: a["chosen"].__setitem__(1, 99)), "chosen"),
    ("steps-disagree", dict(arrays=lambda a: a.__setitem__("rc", a["rc"][:-1].copy())), "rc"),
    (
        "candidates-rank",
        dict(arrays=lambda a: a.__setitem__("candidates", a["candidates"][:, :, 0].copy())),
        "candidates",
    ),
]


@pytest.mark.parametrize("name,damage,fragment", BAD_RECORDS, ids=[r[0] for r in BAD_RECORDS])
def test_a_damaged_record_shows_an_error_and_keeps_the_episode(viewer, good_record, tmp_path, name, damage, fragment):
    app, a, b, _ = viewer
    folder = _damaged_record(good_record, tmp_path / name, **damage)
    if app.live is None:
        assert app.guarded(lambda: app.load_live("straight_lead"))
    live = app.live
    ok = app.guarded(lambda: app.open_record(folder))
    if fragment.startswith("ok:") and ok:  # the viewer copes (the reader may refuse it instead: below)
        assert app.replay is not None and "Error" not in _status(app), _status(app)
        assert app.guarded(lambda: app.show_replay(3)) and app.frame.step == 3
        assert app.guarded(lambda: app.load_live("straight_lead"))
        return
    fragment = fragment.removeprefix("ok:")
    assert not ok and "Error" in _status(app)
    assert fragment in _status(app), _status(app)
    assert app.live is live and app.replay is None  # the live episode is untouched
    _steps_work(app, a)


def test_an_unexpected_exception_from_a_reader_is_logged_with_its_traceback(viewer, good_record, monkeypatch, caplog):
    """Whatever a reader raises (not only MPAError) is caught at the callback boundary."""
    app, a, b, _ = viewer
    live = app.live

    def boom(folder):
        raise AttributeError("'str' object has no attribute 'pop'")

    monkeypatch.setattr(EpisodeRecord, "load", staticmethod(boom))
    with caplog.at_level(logging.ERROR, logger="mpa_viz"):
        assert not app.guarded(lambda: app.open_record(good_record))
    assert "AttributeError" in _status(app) and "details in the log" in _status(app)
    assert any(r.exc_info and r.exc_info[0] is AttributeError for r in caplog.records)
    import mpa_viz.app as viz_app

    monkeypatch.setattr(viz_app, "load_scene", lambda path: 1 / 0)
    assert not app.guarded(lambda: app.load_live("straight_lead"))
    assert "ZeroDivisionError" in _status(app)
    monkeypatch.undo()
    assert app.live is live
    _steps_work(app, b)


def _bad_scene(dst: Path, edit) -> Path:
    shutil.copytree(resolve_scene("straight_lead"), dst)
    d = json.loads((dst / "scene.json").read_text())
    edit(d)
    (dst / "scene.json").write_text(json.dumps(d))
    return dst


BAD_SCENES = [
    ("successors-int", lambda d: d["lanes"][0].__setitem__("successors", 5)),
    ("successors-string", lambda d: d["lanes"][0].__setitem__("successors", "east")),
    ("successors-dict", lambda d: d["lanes"][0].__setitem__("successors", {"a": 1})),
    ("successors-unknown", lambda d: d["lanes"][0].__setitem__("successors", ["nowhere"])),
    ("successors-numbers", lambda d: d["lanes"][0].__setitem__("successors", [5])),
    ("lanes-string", lambda d: d.__setitem__("lanes", "east")),
    ("agents-list-of-ints", lambda d: d.__setitem__("agents", [1, 2])),
]


@pytest.mark.parametrize("name,edit", BAD_SCENES, ids=[s[0] for s in BAD_SCENES])
def test_a_damaged_scene_shows_an_error_and_keeps_serving(viewer, tmp_path, name, edit):
    app, a, b, _ = viewer
    if app.live is None:
        assert app.guarded(lambda: app.load_live("straight_lead"))
    live, scene = app.live, app.scene
    folder = _bad_scene(tmp_path / name, edit)
    assert not app.guarded(lambda: app.load_live(str(folder)))
    assert "Error" in _status(app)
    assert app.live is live and app.scene is scene
    _steps_work(app, b)
    _reset_works(app, a)


def test_damaged_results_folders_show_an_error(viewer, tmp_path):
    app, a, b, _ = viewer
    rows = list(app.results_rows)
    cases = [
        ("not-a-list", "[1, 2]", "metrics.json"),
        ("string", '"x"', "metrics.json"),
        ("hdscore-text", '{"hdscore": "high", "agent": "a", "scene": "s", "seed": 0}', "hdscore"),
        ("hdscore-nan", '{"hdscore": NaN, "agent": "a", "scene": "s", "seed": 0}', "hdscore"),
        ("agent-list", '{"hdscore": 1.0, "agent": ["a"], "scene": "s", "seed": 0}', "agent"),
        ("seed-text", '{"hdscore": 1.0, "agent": "a", "scene": "s", "seed": "0"}', "seed"),
        ("broken", '{"hdscore": ', "not JSON"),
    ]
    for name, text, fragment in cases:
        folder = tmp_path / name
        m = folder / "episodes" / "a" / "s" / "seed0" / "metrics.json"
        m.parent.mkdir(parents=True)
        (folder / "eval.json").write_text("{}")
        m.write_text(text)
        assert not app.guarded(lambda folder=folder: app.open_results(folder)), name
        assert "Error" in _status(app) and fragment in _status(app), (name, _status(app))
        assert app.results_rows == rows
    assert not app.guarded(lambda: app.open_results(tmp_path / "nothing"))
    _steps_work(app, a)


def test_bad_splats_show_an_error(viewer, tmp_path):
    app, a, b, _ = viewer
    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01")
    assert not app.guarded(lambda: app.open_splats(tmp_path / "garbage.ply"))
    assert "Error" in _status(app)
    assert not app.guarded(lambda: app.open_splats(tmp_path / "missing.ply"))
    cloud = load_scene(resolve_scene("straight_lead")).splats
    from dataclasses import replace

    huge = replace(cloud, scales=np.where(np.arange(len(cloud))[:, None] < 3, np.inf, cloud.scales))
    with pytest.raises(Exception, match="3 of .* splats have NaN or infinite covariances"):
        layers.splat_arrays(huge, "huge.ply")
    bad_shape = replace(cloud, colors=cloud.colors[:, :2])
    with pytest.raises(Exception, match="colors"):
        layers.splat_arrays(bad_shape)
    _steps_work(app, b)


def test_exports_never_replace_anything(viewer):
    """Each export is a new folder AGENT_SCENE_seedN_KKK (and its zip): a second export, a
    folder or zip someone else made under the next name, all survive."""
    import zipfile

    app, a, b, root = viewer
    exports = root / "exports"
    assert app.guarded(lambda: app.load_live("straight_lead"))
    assert app.guarded(app.export)
    first = exports / "route-follower_straight_lead_seed0_001"
    (first / "notes.txt").write_text("mine")
    (exports / "route-follower_straight_lead_seed0_002.zip").write_text("someone's zip")
    (exports / "route-follower_straight_lead_seed0_003").mkdir()
    assert app.guarded(app.export)
    made = exports / "route-follower_straight_lead_seed0_004"
    assert (made / "record.json").is_file() and (first / "record.json").is_file()
    assert (first / "notes.txt").read_text() == "mine"
    assert (exports / "route-follower_straight_lead_seed0_002.zip").read_text() == "someone's zip"
    assert not any((exports / "route-follower_straight_lead_seed0_003").iterdir())
    with zipfile.ZipFile(exports / f"{made.name}.zip") as z:  # the one download: every file of the folder
        names = set(z.namelist())
        assert names == {p.relative_to(exports).as_posix() for p in made.rglob("*") if p.is_file()}
        assert z.read(f"{made.name}/metrics.json") == (made / "metrics.json").read_bytes()
    _steps_work(app, a)


@pytest.mark.parametrize("kind", ["record-string", "record-list", "scene-successors", "splats-garbage"])
def test_the_viewer_starts_on_bad_input_and_serves(tmp_path, good_record, kind, caplog):
    """``mpa viz --record/--scene/--splats`` on a damaged file: main() starts, reports the error
    and serves until told to stop (it does not raise)."""
    if kind == "record-string":
        args = {"record": str(_damaged_record(good_record, tmp_path / "r", raw_json='"x"'))}
    elif kind == "record-list":
        args = {"record": str(_damaged_record(good_record, tmp_path / "r", raw_json="[]"))}
    elif kind == "scene-successors":
        args = {"scene": str(_bad_scene(tmp_path / "s", lambda d: d["lanes"][0].__setitem__("successors", 5)))}
    else:
        (tmp_path / "g.ply").write_bytes(b"\x00garbage")
        args = {"splats": str(tmp_path / "g.ply")}
    t0 = time.time()
    with caplog.at_level(logging.ERROR, logger="mpa_viz"):
        main(**args, port=_free_port(), out=str(tmp_path / "out"), serve_seconds=0.5)
    assert time.time() - t0 >= 0.5  # it served
    assert any(r.levelno >= logging.ERROR for r in caplog.records)


def test_a_broken_scene_catalog_leaves_a_working_viewer(tmp_path, monkeypatch):
    """A damaged scenes/manifest.json: the app still builds, says what is wrong, and a Reset
    gives a message rather than an exception."""
    import mpa_viz.app as viz_app
    from mpa.errors import FormatError

    def broken(root=None):
        raise FormatError("scenes/manifest.json", "scenes", "must be a list, not int")

    monkeypatch.setattr(viz_app, "list_scenes", broken)
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        app = ViewerApp(server, tmp_path / "exports", roots=[tmp_path])
        assert "manifest.json" in _status(app) and app.scene_dd.options == ("-",)
        assert not app.guarded(app.load_live)
        assert "Scene" in _status(app) and "not one of its options" in _status(app)
        assert not app.guarded(app.step) and "no live episode" in _status(app)
    finally:
        server.stop()


def test_the_replay_tab_plays_and_pauses(viewer, good_record):
    """The Replay tab has its own Play / Pause (a client's click toggles the play loop)."""
    app, a, b, _ = viewer
    assert app.guarded(lambda: app.open_record(good_record))
    assert not app.playing
    a.click(app.replay_play_btn)
    assert _wait(lambda: app.playing)
    b.click(app.replay_play_btn)
    assert _wait(lambda: not app.playing)
