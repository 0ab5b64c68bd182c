"""file.py
---------
The File tab: downloads of the design (JSON), its target file, the pattern (text), the rest shape and the
fabrication sheet; upload of a design; the upload size limits.

:class:`FileTab` is one part of :class:`snagstudio.app.server.SnagStudioApp`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from snagstudio.patterns import format_pattern_text

from .. import overlay as ov
from ..state import Design, TargetRef, design_from_json, design_to_json
from .target import TARGET_UPLOAD_LIMIT

log = logging.getLogger("snagstudio.app")

DESIGN_UPLOAD_LIMIT = 1 << 20  # 1 MB: a 60 x 60 design is ~10 KB
EXPORT_FORMATS = ("stl", "obj", "ply", "vtu", "glb")


class _UploadAcksToUploader:
    """The GUI API's message interface (viser's server-wide one), except that an upload's progress acks
    (``FileTransferPartAck``) go to the page that sends the file rather than to every page."""

    def __init__(self, gui, server) -> None:
        self._inner, self._gui, self._server = gui._websock_interface, gui, server

    def queue_message(self, message) -> None:
        import viser._messages as vm

        if isinstance(message, vm.FileTransferPartAck):
            state = self._gui._current_file_upload_states.get(message.transfer_uuid)
            client = self._server.get_clients().get(state["client_id"]) if state is not None else None
            if client is not None:
                client._websock_connection.queue_message(message)
            return
        self._inner.queue_message(message)

    def __getattr__(self, name):
        return getattr(self._inner, name)


class FileTab:
    """Builder and controller of the File tab."""

    def _build_file_tab(self, gui) -> None:
        """The File tab: design, target, pattern, rest shape and fabrication sheet downloads; design upload."""
        g = self._guard
        self.save_btn = gui.add_button("Download design (JSON)", hint="the design names its target by file name: keep that file beside it")
        self.target_file_btn = gui.add_button(
            "Download target file",
            hint="the design's target, to keep beside the design file (it opens in the CLI and in the app from there)",
        )
        self.load_up = gui.add_upload_button("Load design (JSON)", mime_type="application/json")
        self.pattern_btn = gui.add_button("Download pattern (text)")
        self.export_fmt = gui.add_dropdown("Rest shape format", options=EXPORT_FORMATS, initial_value="stl")
        self.export_btn = gui.add_button("Download rest shape")
        self.fab_btn = gui.add_button("Download fabrication sheet (PDF)")
        where = self.autosaver.path if self.autosaver is not None else "off"
        self.autosave_md = gui.add_markdown(f"Autosave: `{where}`")

        @self.save_btn.on_click
        @g
        def _(ev) -> None:
            ev.client.send_file_download("snag-design.json", self.export_design_json(), save_immediately=True)

        @self.target_file_btn.on_click
        @g
        def _(ev) -> None:
            name, content = self.export_target_file()
            ev.client.send_file_download(name, content, save_immediately=True)

        @self.pattern_btn.on_click
        @g
        def _(ev) -> None:
            ev.client.send_file_download("snag-pattern.txt", self.export_pattern_text().encode(), save_immediately=True)

        @self.export_btn.on_click
        @g
        def _(ev) -> None:
            fmt = self.export_fmt.value
            ev.client.send_file_download(f"rest-shape.{fmt}", self.export_rest_shape(fmt), save_immediately=True)

        @self.fab_btn.on_click
        @g
        def _(ev) -> None:
            ev.client.send_file_download("fabrication-sheet.pdf", self.export_fabrication(), save_immediately=True)

        @self.load_up.on_upload
        @g
        def _(ev) -> None:
            f = self.load_up.value
            self.load_design_bytes(f.name, f.content)
            self.notify("Design loaded", f.name, client=ev.client, color="green")

    def _guard_uploads(self, gui) -> None:
        """Upload size limits, kept by the click script (before any byte is sent) and by the server (a page
        without the script: refused when its transfer starts, as viser would otherwise buffer all of it)."""
        import viser._messages as vm

        self._upload_limits = {
            self.target_up._impl.uuid: (TARGET_UPLOAD_LIMIT, "target files"),
            self.load_up._impl.uuid: (DESIGN_UPLOAD_LIMIT, "design files"),
        }
        self.server._websock_server.register_handler(vm.FileTransferStartUpload, self._on_upload_start)
        # viser broadcasts each upload's progress acks to every page; a page that did not start the
        # upload then shows "Uploading undefined": send them to the uploading page only
        gui._websock_interface = _UploadAcksToUploader(gui, self.server)

    def load_design_bytes(self, name: str, content: bytes) -> None:
        """Load an uploaded design file; a bad or oversized file raises ValueError and changes nothing."""
        if len(content) > DESIGN_UPLOAD_LIMIT:
            raise ValueError(f"{name}: {len(content)} bytes is larger than the {DESIGN_UPLOAD_LIMIT} byte limit for design files")
        design = design_from_json(content, source=name)
        ref = design.target
        if ref is not None and not ref.path.is_absolute():
            design = design.replace(target=TargetRef(self._resolve_target_name(str(ref.path)), ref.scale))
        self.state.load(design)

    def _resolve_target_name(self, rel: str) -> Path:
        """Where a design's target named relative to the design file is, for a design uploaded without its folder:
        an uploaded target in the work folder, else a shipped one; the work folder's path when neither exists (the
        Target tab then says the file is missing)."""
        candidates = [
            self.work_dir / "targets" / rel,
            ov.TARGETS_DIR / rel,
            self.work_dir / "targets" / Path(rel).name,
            ov.TARGETS_DIR / Path(rel).name,
        ]
        for c in candidates:
            if c.is_file():
                return c
        return candidates[0]

    def export_design_json(self) -> bytes:
        """The design file of the current design, its target named by file name only: the file is portable when the
        target file (:meth:`export_target_file`) is kept beside it."""
        design = self.state.design
        if design.target is not None:
            design = design.replace(target=TargetRef(Path(design.target.path.name), design.target.scale))
        return design_to_json(design).encode()

    def export_target_file(self) -> tuple[str, bytes]:
        """(file name, content) of the design's target file (ValueError without one)."""
        ref = self.state.design.target
        if ref is None:
            raise ValueError("this design has no target to download")
        path = ref.path
        try:
            return path.name, path.read_bytes()
        except OSError as exc:
            raise ValueError(f"cannot read the target file {path}: {exc.strerror or exc}") from exc

    def export_rest_shape(self, fmt: str) -> bytes:
        """The last good rest shape as file bytes (mm), written by :func:`snagstudio.export.write_shape`
        (VTU carries per-node kind and displacement fields)."""
        import tempfile

        from snagstudio.export import write_shape

        if fmt not in EXPORT_FORMATS:
            raise ValueError(f"export format {fmt!r} is not one of {', '.join(EXPORT_FORMATS)}")
        if self.shape is None:
            raise ValueError("there is no rest shape yet (the first solve is still running)")
        with tempfile.TemporaryDirectory(prefix="snagstudio-export-") as tmp:
            path = write_shape(self.shape, Path(tmp) / f"rest-shape.{fmt}")
            return path.read_bytes()

    def export_pattern_text(self) -> str:
        """The pattern as text: a sheet's ``#``/``.`` grid, a 3D weave's per-face form (``[face k]`` blocks)."""
        d = self.state.design
        comment = f"Snag Studio pattern ('#' snag), {d.describe()}"
        if d.is_sheet:
            return format_pattern_text(d.pattern, comment=comment)
        from snagstudio.patterns3d import format_face_pattern

        # a "[weave cone:7]" line: `snagstudio solve` reads the file without --weave
        return format_face_pattern(d.weave, d.theta, comment=comment, spec=d.weave_spec)

    def export_fabrication(self) -> bytes:
        """The fabrication sheet PDF of the current design (:mod:`snagstudio.fabrication`)."""
        import tempfile

        from snagstudio.fabrication import write_fabrication

        design = self.state.design
        shape = self.shape if self._shape_matches(design) else None
        with tempfile.TemporaryDirectory(prefix="snagstudio-fab-") as tmp:
            paths = write_fabrication(design, tmp, shape=shape)
            return Path(paths[0]).read_bytes()

    def _shape_matches(self, design: Design) -> bool:
        """True when the shape shown is the rest shape of exactly this design's weave and pattern."""
        sd = self._shape_design
        return self.shape is not None and sd is not None and sd.weave_key == design.weave_key and np.array_equal(sd.theta, design.theta)

    def _refuse_upload(self, name: str, size: int, limit: int, what: str, client) -> None:
        self.upload_refusals += 1
        self.notify(
            "Upload refused",
            f"{name}: {size} bytes is larger than the {limit} byte ({limit / 2**20:.0f} MB) limit for {what}; nothing was uploaded",
            client=client,
            color="red",
            seconds=None,
        )

    def _on_upload_start(self, client_id: int, message) -> None:
        """viser's upload start message: an oversized file is dropped now (its parts are then ignored)."""
        entry = self._upload_limits.get(message.source_component_uuid)
        if entry is None or message.size_bytes <= entry[0]:
            return
        self.server.gui._current_file_upload_states.pop(message.transfer_uuid, None)
        client = self.server.get_clients().get(client_id)
        self._refuse_upload(message.filename, int(message.size_bytes), entry[0], entry[1], client)
