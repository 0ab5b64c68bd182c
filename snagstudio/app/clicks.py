"""clicks.py
-------------
Every click on the 3D view reaches the server, in order.

viser's client sends scene-node clicks through a throttled sender (``SceneTree.tsx``:
``useThrottledMessageSender(50)``, ``WebsocketUtils.makeThrottledMessageSender``): a click that comes
less than 50 ms of page time after the previous one only replaces the pending message, so only the
latest of a burst is sent. A page busy redrawing the scene (software WebGL: hundreds of ms per frame)
handles a burst of clicks in one go and loses all but the last.

So the page gets a small script (an inline handler in a ``gui.add_html`` element; React's
``innerHTML`` runs no ``<script>`` tags, but it keeps inline event handlers) that listens to the
canvas itself and sends each stationary left click, unthrottled, as its own ``GuiUpdateMessage`` to a
hidden text input: ``"<page id> <seq> <x> <y>"`` with the pointer's offset from the canvas centre in
units of half the canvas height. The same script refuses an upload larger than its button's limit in
the page, before any byte is sent (viser's client sends every part without waiting, and its server
only hands the file over once all of it has arrived). The server turns that into the camera ray (:func:`ray_from_offset`)
and picks the cell itself. A page that has announced the script (``"<page id> 0 hello"``) has its
viser node clicks ignored, so no click counts twice; a page without it keeps viser's clicks.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np

#: viser's click-versus-drag threshold (dragUtils.ts ``MOTION_THRESHOLD_PX``)
MOTION_THRESHOLD_PX = 3

_JS = r"""
(function () {
  if (window.__snagClicks) { window.__snagClicks.uuid = UUID; window.__snagClicks.limits = LIMITS; return; }
  var q = window.__snagClicks = {uuid: UUID, limits: LIMITS, page: Math.random().toString(36).slice(2, 10),
                                 seq: 0, sent: 0, refused: 0, hello: false};
  var down = null;
  function send(text) {
    var m = window.__viserMutable;
    if (!m || !m.sendMessage) return false;
    m.sendMessage({type: "GuiUpdateMessage", uuid: q.uuid, updates: {value: text}});
    return true;
  }
  function onCanvas(e) {
    var m = window.__viserMutable;
    return m && m.canvas && (e.target === m.canvas || e.target === m.canvas2d);
  }
  q.hello = send(q.page + " 0 hello");
  window.addEventListener("pointerdown", function (e) {
    down = null;
    if (e.button !== 0 || e.shiftKey || e.ctrlKey || e.altKey || e.metaKey || !onCanvas(e)) return;
    down = {x: e.clientX, y: e.clientY, id: e.pointerId};
  }, true);
  window.addEventListener("pointerup", function (e) {
    var d = down; down = null;
    if (!d || e.pointerId !== d.id || Math.abs(e.clientX - d.x) > LIMIT || Math.abs(e.clientY - d.y) > LIMIT) return;
    var r = window.__viserMutable.canvas.getBoundingClientRect(), h = 0.5 * r.height;
    if (!q.hello) q.hello = send(q.page + " 0 hello");
    q.seq += 1;
    if (send(q.page + " " + q.seq + " " + ((e.clientX - r.left - 0.5 * r.width) / h).toFixed(6) + " "
             + ((e.clientY - r.top - h) / h).toFixed(6))) q.sent = q.seq;
  }, true);
  window.addEventListener("change", function (e) {
    var t = e.target;
    if (!t || t.tagName !== "INPUT" || t.type !== "file" || !t.files || !t.files.length) return;
    var id = (t.id || "").replace(/^file_upload_/, ""), limit = q.limits[id], f = t.files[0];
    if (limit === undefined || f.size <= limit) return;
    e.stopImmediatePropagation();
    t.value = "";
    q.seq += 1; q.refused += 1;
    send(q.page + " " + q.seq + " big " + id + " " + f.size + " " + encodeURIComponent(f.name));
  }, true);
})();
"""

_LINE = re.compile(r"^([A-Za-z0-9]{1,16}) (\d+) (?:(hello)|(-?[0-9.]+) (-?[0-9.]+)|big (\S+) (\d+) (\S*))$")


def script_html(uuid: str, upload_limits: dict[str, int] | None = None) -> str:
    """The ``gui.add_html`` content that installs the click script, sending to the text input ``uuid``.

    ``upload_limits`` maps an upload button's uuid to its size limit in bytes: a larger file chosen
    there is stopped in the page, before viser starts sending it, and reported as ``big`` instead.
    A 1 x 1 transparent GIF's ``onload`` runs the script once per page (it is idempotent: a second
    run only updates the uuids and limits).
    """
    limits = json.dumps({str(k): int(v) for k, v in (upload_limits or {}).items()})
    js = _JS.replace("UUID", json.dumps(str(uuid))).replace("LIMITS", limits).replace("LIMIT", str(MOTION_THRESHOLD_PX))
    js = " ".join(line.strip() for line in js.strip().splitlines())
    attr = js.replace("&", "&amp;").replace('"', "&quot;")
    return (
        '<img alt="" width="1" height="1" style="display:block;height:0;width:0" '
        'src="data:image/gif;base64,R0lGODlhAQABAIAAAAAAAP///yH5BAEAAAAALAAAAAABAAEAAAIBRAA7" '
        f'onload="{attr}">'
    )


def parse(value: str) -> tuple[str, int, str, tuple] | None:
    """One message of the script as (page id, sequence number, kind, data), None for anything else (an
    input the script did not write is ignored).

    Kinds: ``"hello"`` (data ``()``), ``"click"`` (data: the (x, y) offset, see :func:`ray_from_offset`),
    ``"big"`` (a refused upload; data: (upload button uuid, size in bytes, file name)).
    """
    from urllib.parse import unquote

    m = _LINE.match(str(value).strip())
    if m is None:
        return None
    page, seq = m.group(1), int(m.group(2))
    if m.group(3):
        return page, seq, "hello", ()
    if m.group(6) is not None:
        return page, seq, "big", (m.group(6), int(m.group(7)), unquote(m.group(8)))
    x, y = float(m.group(4)), float(m.group(5))
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    return page, seq, "click", (x, y)


def ray_from_offset(position, wxyz, fov: float, offset) -> tuple[np.ndarray, np.ndarray]:
    """Scene ray through a canvas point.

    Parameters
    ----------
    position : (3,) float
        Camera position (viser's ``client.camera.position``, scene units).
    wxyz : (4,) float
        Camera orientation, camera to world, OpenCV axes (+z forward, +y down), viser's convention.
    fov : float
        Vertical field of view, radians.
    offset : (2,) float
        Pointer offset from the canvas centre in units of half the canvas height (+x right, +y down).

    Returns
    -------
    origin (3,) float, unit direction (3,) float.
    """
    from viser import transforms as tf

    R = tf.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    t = math.tan(0.5 * float(fov))
    d = R @ np.array([float(offset[0]) * t, float(offset[1]) * t, 1.0])
    return np.asarray(position, dtype=np.float64).copy(), d / np.linalg.norm(d)
