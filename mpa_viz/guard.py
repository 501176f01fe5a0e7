"""The one gate for the values clients send to the viewer's GUI.

viser applies a client's ``GuiUpdateMessage`` to the server-side handle as it arrives: it casts
the value to the handle's type (``str(...)``, ``float(...)``) without checking a dropdown's
options or a slider's bounds, accepts any property name (``options``, ``max``, ``disabled``, even
its own ``update_cb`` list), broadcasts the change to the other clients and only then calls the
callbacks. So one client could set ``Scene = '../../etc'`` or a weight to ``inf`` and every later
Reset, for every client, would use it.

:class:`ClientGuard` takes viser's handler of that message and checks each update before viser
sees it: only ``value`` may be set; a dropdown's value must be one of its (server-side) options, a
slider's or number's a finite number inside [min, max] on its step grid, a checkbox's a bool, a
text's a short string without control characters, a disabled control takes nothing. A rejected
update never lands: the sender's widget is set back to the server's value, the log gets a line
and ``report(client, text)`` tells the user. :meth:`ClientGuard.on_update` wraps a handle's
callback with the same check (a second line of defence if the gate could not be installed, or a
value was set some other way): an invalid value is put back to the last good one and the callback
is not run.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any

from viser import _messages
from viser._gui_handles import (
    GuiButtonHandle,
    GuiCheckboxHandle,
    GuiDropdownHandle,
    GuiNumberHandle,
    GuiSliderHandle,
    GuiTextHandle,
)

from mpa.errors import InputError

log = logging.getLogger("mpa_viz")
MAX_TEXT = 4096


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _g(x, unbounded: str) -> str:
    return unbounded if x is None else f"{x:g}"


def _label(handle) -> str:
    return str(getattr(handle, "label", None) or "control")


def _number(handle, value: Any) -> int | float:
    label = _label(handle)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{label}: {_short(value)} is not a number")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{label}: {_short(value)} is not a finite number")
    lo, hi, step = handle.min, handle.max, handle.step
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise InputError(f"{label}: {v:g} is outside [{_g(lo, '-inf')}, {_g(hi, 'inf')}]")
    if step and lo is not None:  # on the step grid (within rounding), snapped onto it
        k = round((v - lo) / step)
        snapped = lo + k * step
        if abs(snapped - v) > 1e-6 * step:
            raise InputError(f"{label}: {v:g} is not on the step grid {lo:g} + k * {step:g}")
        v = min(max(snapped, lo), hi if hi is not None else snapped)
    return int(round(v)) if isinstance(handle.value, int) and not isinstance(handle.value, bool) else v


def check_value(handle, value: Any, disabled_ok: bool = False) -> Any:
    """The value ``handle`` may take from a client (normalised), or an InputError saying why not."""
    label = _label(handle)
    if getattr(handle, "disabled", False) and not disabled_ok:
        raise InputError(f"{label}: the control is disabled")
    if isinstance(handle, GuiButtonHandle):
        if value is not True:
            raise InputError(f"{label}: a button click carries True, not {_short(value)}")
        return value
    if isinstance(handle, GuiDropdownHandle):
        if not isinstance(value, str) or value not in handle.options:
            raise InputError(f"{label}: {_short(value)} is not one of its options")
        return value
    if isinstance(handle, GuiCheckboxHandle):
        if not isinstance(value, bool):
            raise InputError(f"{label}: {_short(value)} is not true or false")
        return value
    if isinstance(handle, (GuiSliderHandle, GuiNumberHandle)):
        return _number(handle, value)
    if isinstance(handle, GuiTextHandle):
        if not isinstance(value, str):
            raise InputError(f"{label}: {_short(value)} is not text")
        if len(value) > MAX_TEXT:
            raise InputError(f"{label}: text of {len(value)} characters (at most {MAX_TEXT})")
        if any(ord(c) < 32 or ord(c) == 127 for c in value):
            raise InputError(f"{label}: text with control characters")
        return value
    raise InputError(f"{label}: this control takes no input from clients")


def _fallback(handle, good: Any) -> Any:
    """A valid value to put back: the last good one if still valid, else the nearest valid one."""
    try:
        return check_value(handle, good, disabled_ok=True)
    except Exception:
        pass
    if isinstance(handle, GuiDropdownHandle):
        return handle.options[0]
    if isinstance(handle, (GuiSliderHandle, GuiNumberHandle)):
        lo = handle.min if handle.min is not None else 0.0
        return type(handle.value)(lo)
    if isinstance(handle, GuiTextHandle):
        return ""
    return good if isinstance(good, bool) else False


class ClientGuard:
    """Checks every GUI update a client sends before viser applies it (see the module doc)."""

    def __init__(self, server, report: Callable[[Any, str], None] | None = None):
        self.server = server
        self.report = report or (lambda client, text: None)
        self.good: dict[str, Any] = {}
        self._restoring: set[str] = set()
        self._lock = threading.Lock()
        self.rejected: list[str] = []  # the messages of rejected updates (the last 100)
        self.rejected_count = 0
        self.installed = self._install(server.gui)

    # ------------------------------------------------------------ the gate
    def _install(self, gui) -> bool:
        """Put the gate in front of viser's GuiUpdateMessage handler; False where viser's
        internals differ (then only the on_update check protects the callbacks)."""
        try:
            iface = gui._websock_interface
            original = gui._handle_gui_updates
            handles = gui._gui_input_handle_from_uuid
            iface.unregister_handler(_messages.GuiUpdateMessage, original)
        except Exception as exc:  # pragma: no cover - depends on the viser version
            log.warning("could not install the GUI input gate (%s): only callbacks check values", exc)
            return False

        async def gate(client_id, message) -> None:
            handle = handles.get(getattr(message, "uuid", None))
            if handle is None or handle._impl.removed:
                return  # viser ignores these too
            try:
                updates = message.updates
                if not isinstance(updates, dict) or set(updates) != {"value"}:
                    keys = sorted(map(str, updates)) if isinstance(updates, dict) else _short(updates)
                    raise InputError(f"{_label(handle)}: a client may set only its value, not {keys}")
                value = check_value(handle, updates["value"])
            except Exception as exc:  # InputError, or anything odd in a hostile message
                self._reject(client_id, handle, exc, correct=True)
                return
            message.updates = {"value": value}
            await original(client_id, message)

        iface.register_handler(_messages.GuiUpdateMessage, gate)
        self._installed_gate = (iface, original, gate)
        return True

    def uninstall(self) -> None:
        """Give viser its own handler back (tests use it to exercise the callback check alone)."""
        if self.installed:
            iface, original, gate = self._installed_gate
            iface.unregister_handler(_messages.GuiUpdateMessage, gate)
            iface.register_handler(_messages.GuiUpdateMessage, original)
            self.installed = False

    def install(self) -> None:
        if not self.installed:
            self.installed = self._install(self.server.gui)

    def _client(self, client_id):
        if client_id is None:
            return None
        return self.server.get_clients().get(client_id)

    def _reject(self, client_id, handle, exc: Exception, correct: bool) -> None:
        text = str(exc)
        if not isinstance(exc, InputError):
            text = f"{_label(handle)}: bad update ({type(exc).__name__}: {exc})"
        log.warning("client %s: rejected update: %s", client_id, text)
        client = self._client(client_id)
        if correct and client is not None and not isinstance(handle, GuiButtonHandle):
            try:  # the sender's widget shows the bad value it set locally: put the server's back
                client._websock_connection.queue_message(
                    _messages.GuiUpdateMessage(handle._impl.uuid, {"value": handle.value})
                )
            except Exception:  # pragma: no cover - a client gone meanwhile
                log.exception("could not correct client %s", client_id)
        try:
            self.report(client, text)
        except Exception:  # pragma: no cover - reporting must never raise into viser
            log.exception("could not report a rejected update")
        with self._lock:  # last: once counted, the rejection has been corrected and reported
            self.rejected = [*self.rejected[-99:], text]
            self.rejected_count += 1

    # ------------------------------------------------------ the callbacks
    def on_update(self, handle, fn: Callable[[Any], None]) -> None:
        """``handle.on_update(fn)``, with ``fn`` run only for a valid value (and buttons: on_click)."""
        uuid = handle._impl.uuid
        self.good[uuid] = handle.value

        def callback(event) -> None:
            if uuid in self._restoring:
                return
            if not isinstance(handle, GuiButtonHandle):
                try:
                    self.good[uuid] = check_value(handle, handle.value) if event.client_id is not None else handle.value
                except Exception as exc:
                    self._reject(event.client_id, handle, exc, correct=False)
                    self.restore(handle)
                    return
            fn(event)

        if isinstance(handle, GuiButtonHandle):
            handle.on_click(callback)
        else:
            handle.on_update(callback)

    def restore(self, handle) -> None:
        """Put the handle back to its last good value (without running its callback)."""
        uuid = handle._impl.uuid
        value = _fallback(handle, self.good.get(uuid, handle.value))
        self._restoring.add(uuid)
        try:
            handle.value = value
        finally:
            self._restoring.discard(uuid)
        self.good[uuid] = value
