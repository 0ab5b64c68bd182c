"""target.py
-----------
The Target tab and the comparison with the target: loading shipped and uploaded targets, the overlay worker's job
(registration and the deviation colormap, :mod:`snagstudio.app.overlay`), how the target is drawn, the fit
warning and the patch cutter.

:class:`TargetTab` is one part of :class:`snagstudio.app.server.SnagStudioApp`.
"""

from __future__ import annotations

import logging
import re
import threading
import time

import numpy as np

from .. import overlay as ov
from ..state import Design
from ..view import layout_of
from ..widgets import _assign_changed

log = logging.getLogger("snagstudio.app")

TARGET_UPLOAD_LIMIT = ov.TARGET_UPLOAD_LIMIT
TARGET_VIEWS = ("through the shape", "beside the shape", "hidden")
NO_TARGET = "(none)"
UPLOADED = "(uploaded or cut)"
TARGET_HINT = "shipped targets (assets/targets); scans are cut by clicking"
TARGET_CACHE = 4  # loaded targets kept (switching back and forth is instant)


class TargetTab:
    """Builder and controller of the Target tab and of the target comparison."""

    def _build_target_tab(self, gui) -> None:
        """The Target tab: the target surface, how it is shown, the deviation colormap and the patch cutter."""
        g = self._guard
        self.shipped = ov.shipped_targets()
        self.target_dd = gui.add_dropdown(
            "Target",
            options=(NO_TARGET, UPLOADED) + tuple(self.shipped),
            initial_value=self._target_choice(self.state.design.target),
            hint=self._target_hint(self.state.design.target),
        )
        self.target_up = gui.add_upload_button(
            "Upload target (STL/PLY/OBJ)", mime_type="*/*", hint=f"at most {TARGET_UPLOAD_LIMIT >> 20} MB, in mm"
        )
        self.target_view = gui.add_dropdown("Show target", options=TARGET_VIEWS, initial_value=TARGET_VIEWS[0])
        self.colour_cb = gui.add_checkbox("Colour the substrate by δ/L̄", True)
        self.vmax_in = gui.add_number("Colour scale max δ/L̄ (0 = auto)", 0.0, min=0.0, step=0.01)
        self.cut_btn = gui.add_button(
            "Cut a patch from the target…", hint="shows the whole target; click a point to cut a sheet-sized patch"
        )
        self.cut_cancel_btn = gui.add_button("Cancel cutting", visible=False)
        self.legend_html = gui.add_html(ov.legend_html(1.0), visible=False)
        self.target_md = gui.add_markdown("no target")

        @self.target_dd.on_update
        @g
        def _(ev) -> None:
            if self._syncing or self.target_dd.value == UPLOADED:
                return
            self.select_target(self.target_dd.value)

        @self.target_up.on_upload
        @g
        def _(ev) -> None:
            f = self.target_up.value
            client = ev.client

            def load() -> None:  # parsing a scan and building its search trees is heavy: not on a callback thread
                try:
                    self.load_target_bytes(f.name, f.content)
                    self.notify("Target loaded", f.name, client=client, color="green")
                except (Exception, SystemExit) as exc:
                    self._report(exc, ev)

            threading.Thread(target=load, name="snagstudio-target-upload", daemon=True).start()

        for handle in (self.target_view, self.colour_cb, self.vmax_in):
            handle.on_update(g(lambda _ev: self.overlay_worker.request()))

        @self.cut_btn.on_click
        @g
        def _(_) -> None:
            self.enter_cut_mode()

        @self.cut_cancel_btn.on_click
        @g
        def _(_) -> None:
            self.exit_cut_mode()

    def _sync_target_tab(self, design: Design, put) -> None:
        put(self.target_dd, "value", self._target_choice(design.target))
        put(self.target_dd, "hint", self._target_hint(design.target))

    @staticmethod
    def _target_label(target) -> str:
        """The target's name as the GUI panel shows it (ov.display_name: a long cut-patch name loses its middle)."""
        if target is None:
            return "target"
        # markdown: a name's "_" and "*" are text, not emphasis ("calf_-0_-0" must not lose its underscores)
        return re.sub(r"([\\`*_\[\]<>~|#])", r"\\\1", ov.display_name(target.name))

    def _target_summary(self, target) -> str:
        """One line on a loaded target for the Target tab, its name shortened for the panel."""
        ext = np.ptp(target.bounds, axis=0)
        return (
            f"**{self._target_label(target)}**: {target.n_faces} faces, area {target.area:.0f} mm², "
            f"extent {ext[0]:.1f} × {ext[1]:.1f} × {ext[2]:.1f} mm"
        )

    def _target_hint(self, ref: dict | None) -> str:
        """The Target dropdown's hover text: an uploaded or cut target's full file name (the panel shows it
        shortened), then what the list holds."""
        if ref is None or self._target_choice(ref) != UPLOADED:
            return TARGET_HINT
        return f"current target: {ref.path.name}. {TARGET_HINT}"

    def _target_choice(self, ref: dict | None) -> str:
        """Target dropdown entry of a target reference."""
        if ref is None:
            return NO_TARGET
        if self._shipped_keys is None:  # resolving the shipped paths costs file-system calls: once
            self._shipped_keys = {ov.ref_key(ov.target_ref(t.path)): name for name, t in self.shipped.items()}
        return self._shipped_keys.get(ov.ref_key(ref), UPLOADED)

    def select_target(self, name: str) -> bool:
        """Make a shipped target (or none) the design's target; a scan opens the patch cutter once loaded."""
        if name == NO_TARGET:
            return self.state.set_target(None)
        t = self.shipped.get(name) if hasattr(self, "shipped") else ov.shipped_targets().get(name)
        if t is None:
            raise ValueError(f"no shipped target called {name!r}")
        self._cut_after_load = t.kind == "scan"
        changed = self.state.set_target(ov.target_ref(t.path))
        if not changed and self._cut_after_load:
            self.overlay_worker.request()
        return changed

    def load_target_bytes(self, name: str, content: bytes) -> dict:
        """Check, store and load an uploaded target, then make it the design's target.

        Raises ValueError naming the file (too large, wrong type, unreadable, no triangles, absurd size);
        then nothing changes and no file is kept.
        """
        ov.check_target_upload(name, content, TARGET_UPLOAD_LIMIT)
        folder = self.work_dir / "targets"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / ov.safe_file_name(name, content)
        existed = path.exists()
        path.write_bytes(content)
        ref = ov.target_ref(path)
        try:
            target = ov.load_target_ref(ref)
        except Exception as exc:
            if not existed:
                path.unlink(missing_ok=True)
            raise ValueError(f"{name}: {exc}") from exc
        self._remember_target(ov.ref_key(ref), target)
        self.state.set_target(ref)
        return ref

    def _remember_target(self, key, target) -> None:
        self._targets.pop(key, None)
        self._targets[key] = target
        while len(self._targets) > TARGET_CACHE:
            self._targets.pop(next(iter(self._targets)))

    def _get_target(self, ref: dict):
        key = ov.ref_key(ref)
        t = self._targets.get(key)
        if t is None:
            t = ov.load_target_ref(ref)
            self._remember_target(key, t)
        return t

    def _overlay_job(self) -> None:
        """Overlay worker: load the design's target when it changed, then measure the shape shown.

        Nothing is computed without a target; a result whose shape was replaced meanwhile is dropped
        (the worker runs again for the new one).
        """
        ref = self.state.design.target
        key = ov.ref_key(ref)
        if key != self._target_key:
            self._target_key, self.target, self.target_error = key, None, None
            self.overlay, self._overlay_for = None, (None, None)
            if ref is not None:
                try:
                    self.target = self._get_target(ref)
                except Exception as exc:  # a missing or broken file: say so, keep the design
                    self.target_error = str(exc)
                    self.notify("Target not loaded", str(exc), color="red", seconds=None)
            self._publish_target_mesh()
            if self._cut_after_load and self.target is not None:
                self._cut_after_load = False
                self.enter_cut_mode()
        shape, target = self.shape, self.target
        version, preset, shape_design = self.shape_version, self._shape_preset, self._shape_design
        if target is None and shape is not None and not self.kernels_warm:
            self._warm_up(shape)
        measured, warm = None, None
        if target is not None and shape is not None and not (self._overlay_for[0] is shape and self._overlay_for[1] == key):
            t0 = time.perf_counter()
            warm = self._warm_pose(shape_design, key, preset)
            try:
                overlay = ov.compute_overlay(shape, target, lam=self._lam(), initial=warm)
                error = None
            except ValueError as exc:  # e.g. every cell snagged: no substrate left to compare
                overlay, error = None, str(exc)
            self.kernels_warm = True
            if self.shape is not shape or ov.ref_key(self.state.design.target) != key:
                return  # superseded while measuring; the worker runs again for the newer state
            self.overlay, self._overlay_for = overlay, (shape, key)
            self._overlay_error = error
            if overlay is not None and shape_design is not None:
                self._pose = (shape_design.weave_key, shape_design.material, key, overlay.rotation, overlay.translation)
            self.timings["deviation_s"] = overlay.seconds if overlay is not None else float("nan")
            measured = time.perf_counter() - t0
            if preset == self.worker.final and self._ga_unit_key != self._ga_unit_key_of(shape_design):
                self.alternatives_worker.request()  # time one GA evaluation there (for the estimate)
        t1 = time.perf_counter()
        self._publish_overlay()
        if measured is not None:
            self._emit(
                "overlay", version=version, preset=preset, compute_s=measured, scene_s=time.perf_counter() - t1, warm=warm is not None
            )

    def _warm_pose(self, design: Design | None, key, preset: str | None):
        """The previous registration pose as a warm start for a ``preview`` shape of the same weave,
        material and target, else None (global search).

        A settled (``final``) shape is always searched globally, so the numbers it shows do not depend
        on the path of edits that led to it; previews, which a newer shape soon replaces, take the
        cheaper refinement.
        """
        pose = self._pose
        if (
            not self.warm_registration
            or pose is None
            or design is None
            or preset == self.worker.final
            or pose[0] != design.weave_key
            or pose[1] != design.material
            or pose[2] != key
        ):
            return None
        return pose[3], pose[4]

    def _warm_up(self, shape) -> None:
        """Overlay worker, once, when the design opens without a target: run the deviation kernels once
        on the first shape, and load the shipped default target into the cache, so choosing a
        target later is not slow."""
        t0 = time.perf_counter()
        try:
            default = ov.default_target_ref()
            if default is not None:
                target = self._get_target(default)  # kept in the cache: choosing it later is instant
                ov.compute_overlay(shape, target, lam=self._lam())
            else:
                ov.warm_up_kernels(shape)
            log.info("deviation kernels ready in %.2f s", time.perf_counter() - t0)
        except Exception:  # warming is an optimisation; a failure here must not hide the design
            log.debug("warming up the deviation kernels failed", exc_info=True)
        self.kernels_warm = True

    def _lam(self) -> float:
        from solver.design.fitness import DEFAULT_LAMBDA

        h = getattr(self, "ga_inputs", {}).get("lam")
        try:
            v = float(h.value) if h is not None else DEFAULT_LAMBDA
        except (TypeError, ValueError):
            v = DEFAULT_LAMBDA
        return v if np.isfinite(v) and v >= 0 else DEFAULT_LAMBDA

    def _publish_target_mesh(self) -> None:
        """Re-add the target mesh (only when the target changed); its pose follows each registration."""
        if self.server is None:
            return
        with self._scene_lock, self.server.atomic():
            if self._target_handle is not None:
                for h in self._target_handle.values():
                    h.remove()
                self._target_handle = None
            if self._scan_handle is not None and not self.cut_mode:
                self._scan_handle.remove()
                self._scan_handle = None
            if self.target is not None:
                # one handle per view: "through" is a wireframe (the colormap stays readable), "beside" solid
                self._target_handle = {
                    view: self.server.scene.add_mesh_simple(
                        f"/target/{key}",
                        vertices=self.target.vertices.astype(np.float32),
                        faces=self.target.faces.astype(np.int32),
                        color=ov.TARGET_RGB,
                        wireframe=wire,
                        opacity=0.5 if wire else None,
                        side="double",
                        cast_shadow=False,
                        receive_shadow=False,
                        visible=False,
                    )
                    for view, key, wire in ((TARGET_VIEWS[0], "through", True), (TARGET_VIEWS[1], "beside", False))
                }

    def _publish_overlay(self) -> None:
        """Colormap mesh, target pose, legend and numbers from :attr:`overlay` and the Target tab's settings."""
        if self.server is None:
            return
        t0 = time.perf_counter()
        ovl, target = self.overlay, self.target
        show_colour = bool(self.colour_cb.value) and ovl is not None and not self.cut_mode and self._alt_view == 0
        with self._scene_lock, self.server.atomic():
            if ovl is not None and hasattr(self, "_surface_xf"):
                s, off = self._surface_xf
                vmax = ov.colour_scale_max(ovl.normalized, float(self.vmax_in.value or 0.0))
                if show_colour:
                    import trimesh

                    tm = trimesh.Trimesh((s * ovl.nodes + off).astype(np.float32), ovl.triangles, process=False)
                    tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=ov.srgb_to_linear(ov.colormap_rgba(ovl.normalized, vmax)))
                    # re-adding under the same name replaces the node; keep only the newest handle
                    self._overlay_handle = self.server.scene.add_mesh_trimesh(
                        "/target/deviation", tm, cast_shadow=False, receive_shadow=False
                    )
                    # drawn in place of the substrate, so it takes the substrate's clicks
                    self._overlay_handle.on_click(self._guard(self._on_surface_click))
                elif self._overlay_handle is not None:
                    self._overlay_handle.visible = False
                if self._target_handle is not None:
                    wxyz, pos = ov.registered_pose(ovl.rotation, ovl.translation, s, off)
                    for view, h in self._target_handle.items():
                        h.wxyz = tuple(wxyz)
                        h.position = tuple(pos + (ov.BESIDE_OFFSET if view == TARGET_VIEWS[1] else 0.0))
                        h.scale = s
                        h.visible = view == self.target_view.value and not self.cut_mode
                if vmax != self._legend_vmax:  # the auto scale follows the largest δ/L̄: often unchanged
                    self.legend_html.content = ov.legend_html(vmax)
                    self.design_legend_html.content = self.legend_html.content
                    self._legend_vmax = vmax
                _assign_changed(self.legend_html, "visible", show_colour)
                _assign_changed(self.design_legend_html, "visible", show_colour)
                warning = self._fit_warning()
                _assign_changed(self.fit_md, "content", warning)
                _assign_changed(self.fit_md, "visible", bool(warning))
                self.target_md.content = "\n\n".join([t for t in (warning, ov.overlay_markdown(ovl, self._target_label(target))) if t])
            else:
                if self._overlay_handle is not None:
                    self._overlay_handle.visible = False
                for h in (self._target_handle or {}).values():
                    h.visible = False
                self.legend_html.visible = False
                self.design_legend_html.visible = False
                self.fit_md.visible = False
                if self.target_error:
                    self.target_md.content = f"**Target not loaded**: {self.target_error}"
                elif self.state.design.target is None:
                    self.target_md.content = "no target: choose one above or upload a scan"
                elif target is not None and getattr(self, "_overlay_error", None):
                    self.target_md.content = f"{self._target_summary(target)}\n\nno deviation: {self._overlay_error}"
                elif target is not None:
                    self.target_md.content = f"{self._target_summary(target)}\n\nmeasuring…"
                else:
                    self.target_md.content = "loading the target…"
            sub = self._surface.get("substrate")
            if sub is not None:
                sub.visible = not show_colour and not self.cut_mode and len(self._surface_faces.get("substrate", ())) > 0
        self.timings["overlay_scene_s"] = time.perf_counter() - t0

    # -- patch cutting

    def enter_cut_mode(self) -> None:
        """Show the whole target in place of the shape; a click on it cuts a sheet-sized patch."""
        if self.target is None:
            raise ValueError("load a target first: there is nothing to cut a patch from")
        target = self.target
        s, pos = ov.scan_placement(target.vertices, layout_of(self.state.design).surface_centre)
        self._scan_xf = (s, pos)
        self.cut_mode = True
        with self._scene_lock, self.server.atomic():
            self._scan_handle = self.server.scene.add_mesh_simple(
                "/target/scan",
                vertices=target.vertices.astype(np.float32),
                faces=target.faces.astype(np.int32),
                color=ov.TARGET_RGB,
                side="double",
                scale=s,
                position=tuple(pos),
                cast_shadow=False,
                receive_shadow=False,
            )
            self._scan_handle.on_click(self._guard(self._on_scan_click))
            for h in self._surface.values():
                h.visible = False
            self.cut_btn.visible = False
            self.cut_cancel_btn.visible = True
        self._publish_overlay()
        self.notify(
            "Cut a patch", f"click a point on {target.name}: the patch is {self.patch_size():.1f} mm square (the sheet)", seconds=5.0
        )

    def exit_cut_mode(self) -> None:
        self.cut_mode = False
        with self._scene_lock, self.server.atomic():
            if self._scan_handle is not None:
                self._scan_handle.remove()
                self._scan_handle = None
            for name, h in self._surface.items():
                h.visible = len(self._surface_faces.get(name, ())) > 0
            self.cut_btn.visible = True
            self.cut_cancel_btn.visible = False
        self._publish_overlay()

    def patch_size(self) -> float:
        """Side of a patch for the current weave, mm: a sheet's longer side, a 3D weave's longest extent."""
        d = self.state.design
        pts = np.asarray(d.weave.points)
        return float((pts.max(axis=0) - pts.min(axis=0)).max() * d.material.a)

    def scan_point_from_ray(self, origin, direction) -> np.ndarray | None:
        """Point of the target (mm, its own frame) under a scene ray in cut mode, None on a miss."""
        if self.target is None:
            return None
        s, pos = self._scan_xf
        o = (np.asarray(origin, dtype=np.float64) - pos) / s  # uniform scale, no rotation: directions keep
        return ov.pick_mesh_point(self.target.vertices, self.target.faces, o, direction)

    def cut_patch_at(self, point) -> dict:
        """Cut a patch of the target around a point (mm), store it and make it the design's target."""
        from snagstudio.targets import cut_patch, save_mesh

        if self.target is None:
            raise ValueError("there is no target to cut a patch from")
        source = self.target
        patch = cut_patch(source, point, size=self.patch_size())
        folder = self.work_dir / "patches"
        folder.mkdir(parents=True, exist_ok=True)
        c = np.round(patch.center, 1)
        path = folder / f"{source.name}_patch_{c[0]:g}_{c[1]:g}_{c[2]:g}_{patch.size:g}mm.ply"
        save_mesh(path, patch.vertices, patch.faces)
        ref = ov.target_ref(path)
        self._remember_target(ov.ref_key(ref), ov.load_target_ref(ref))
        if self.cut_mode:
            self.exit_cut_mode()
        self.state.set_target(ref)
        return ref

    def _on_scan_click(self, ev) -> None:
        p = self.scan_point_from_ray(ev.ray_origin, ev.ray_direction)
        if p is None:
            return
        client = ev.client

        def cut() -> None:
            try:
                ref = self.cut_patch_at(p)
                self.notify("Patch cut", ref.path.name, client=client, color="green")
            except Exception as exc:
                self._report(exc, ev)

        threading.Thread(target=cut, name="snagstudio-cut", daemon=True).start()

    def _substrate_covered(self) -> bool:
        """True while the deviation colormap is drawn in place of the plain substrate (until it is replaced)."""
        return (
            self.server is not None
            and self.overlay is not None
            and self.target is not None
            and bool(self.colour_cb.value)
            and self._alt_view == 0
        )

    def _fit_warning(self) -> str:
        """ov.fit_warning for the target and the shape shown, kept per (target, weave, pitch)."""
        target, shape, design = self.target, self.shape, self._shape_design
        if target is None or shape is None or design is None:
            return ""
        key = (self._target_key, design.weave_key, float(design.material.a))
        if self._fit_for != key:
            name = self._target_label(target) if getattr(target, "name", None) else "the target"
            self._fit_text = ov.fit_warning(target, shape, design.n_cells * float(design.material.a) ** 2, name)
            self._fit_for = key
        return self._fit_text
