"""view.py
---------
The 3D view: the board (one square per cell, block outlines and numbers, face titles), the rest shape's surface
and the camera framing of both. Only what changed is sent to the browser.

:class:`SceneView` is one part of :class:`snagstudio.app.server.SnagStudioApp`.
"""

from __future__ import annotations

import functools
import logging

import numpy as np

from . import scene as sc
from .state import Design
from snagstudio.design import weave_of_key
from .widgets import _assign, _assign_changed

log = logging.getLogger("snagstudio.app")


@functools.lru_cache(maxsize=8)
def _layout_for(weave_key: tuple, pitch: float) -> sc.Layout:
    """Board and surface layout of a weave (built once per weave and pitch)."""
    return sc.Layout.for_weave(weave_of_key(weave_key), pitch)


def layout_of(design: Design) -> sc.Layout:
    return _layout_for(design.weave_key, float(design.material.a))


#: height of a block number on the board, in cells
BLOCK_LABEL_HEIGHT = 0.45
#: the framed view looks along this direction (from the front, above: the start view's)
FRAME_DIRECTION = np.array([0.0, 1.0, -1.6])
#: part of the canvas's width the GUI panel covers (viser's "medium" panel on a 1280 px page)
FRAME_PANEL_FRACTION = 0.25
#: room around the scene's bounding sphere
FRAME_MARGIN = 1.08


class SceneView:
    """Board, surface and camera of the app's scene."""

    def _blocks_of(self, design: Design) -> tuple[np.ndarray, int]:
        """Snag blocks of a design's pattern ((P,) int, -1 for substrate; count), cached for the last few
        patterns: the board and the solve statistics both need them."""
        key = (design.weave_key, design.theta.tobytes())
        hit = self._blocks_cache.get(key)
        if hit is None:
            from solver.model.snags import snag_blocks

            block, n = snag_blocks(design.weave, design.theta)
            hit = (np.asarray(block).reshape(-1), int(n))
            self._blocks_cache[key] = hit
            while len(self._blocks_cache) > 8:
                self._blocks_cache.pop(next(iter(self._blocks_cache)))
        return hit

    def _rebuild_board(self, full: bool = False) -> None:
        """Board squares (re-added only when the weave changes), colours, outlines, block numbers and
        face titles. A 3D weave's faces lie side by side, each its own small grid, as on the fabrication sheet.

        Nothing is done when the weave and pattern are those already drawn (a material or target edit),
        and only changed outlines and labels are sent; ``full=True`` redraws everything (the reference).
        """
        srv = self.server
        design = self.state.design
        layout = layout_of(design)
        drawn = (design.weave_key, layout.h, design.theta.tobytes())
        if not full and drawn == self._board_drawn:
            return
        block, n_blocks = self._blocks_of(design)
        P = design.n_cells
        put = _assign if full else _assign_changed
        with self._scene_lock, srv.atomic():
            if full or self._board_key != (design.weave_key, layout.h):
                h = layout.h
                sq = np.array([[-0.46, -0.46, 0], [0.46, -0.46, 0], [0.46, 0.46, 0], [-0.46, 0.46, 0]]) * [h, h, 1]
                # instance k is cell k of the weave, so a click's instance_index is the cell id
                self.board = srv.scene.add_batched_meshes_simple(
                    "/board/cells",
                    vertices=sq.astype(np.float32),
                    faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32),
                    batched_wxyzs=np.tile([1.0, 0, 0, 0], (P, 1)),
                    batched_positions=layout.cell_centres().astype(np.float32),
                    batched_colors=sc.board_colors(block),
                    side="double",
                    cast_shadow=False,
                    receive_shadow=False,
                    lod="off",
                )
                self.board.on_click(self._guard(self._on_board_click))
                self.board.on_drag("left")(self._guard(self._on_board_drag))
                self._board_key = (design.weave_key, layout.h)
                self.layout = layout
                self._outline = None
                for lab in self._face_labels:
                    lab.remove()
                self._face_labels = []
                for f, x, y in layout.face_titles:
                    xy = np.array([x, y]) * layout.h + layout.board_origin[:2]
                    self._face_labels.append(
                        srv.scene.add_label(
                            f"/board/faces/{f}",
                            f"face {f}",
                            position=(float(xy[0]), float(xy[1]), 0.01),
                            anchor="center-center",
                            font_screen_scale=0.8,
                        )
                    )
            else:
                self.layout = layout
                self.board.batched_colors = sc.board_colors(block)
            grid_block = layout.on_board(block)
            seg = sc.block_outline_segments(grid_block)
            if full or self._outline is None or not np.array_equal(seg, self._outline):
                if len(seg):
                    pts = np.concatenate([seg * layout.h, np.full(seg.shape[:2] + (1,), 0.002)], axis=2)
                    pts[..., :2] += layout.board_origin[:2]
                    srv.scene.add_line_segments(
                        "/board/outline",
                        points=pts.astype(np.float32),
                        colors=(20, 20, 20),
                        thickness=0.006 * layout.h * max(layout.M, layout.N) / 9,
                    )
                else:
                    srv.scene.add_line_segments(
                        "/board/outline", points=np.zeros((1, 2, 3), np.float32), colors=(20, 20, 20), visible=False
                    )
                self._outline = seg
            pos = sc.block_label_positions(grid_block, n_blocks)
            # block numbers are the fabrication sheet's (first cell, row-major); sized in the scene, a fraction of
            # a cell, so on any board and at any zoom a number stays within its cell
            label_h = BLOCK_LABEL_HEIGHT * layout.h
            for k in range(len(self._labels), n_blocks):
                self._labels.append(
                    srv.scene.add_label(
                        f"/board/labels/{k}",
                        str(k + sc.BLOCK_LABEL_BASE),
                        anchor="center-center",
                        font_size_mode="scene",
                        font_scene_height=label_h,
                    )
                )
            for k, lab in enumerate(self._labels):
                if k < n_blocks:
                    xy = pos[k] * layout.h + layout.board_origin[:2]
                    put(lab, "position", (float(xy[0]), float(xy[1]), 0.01))
                    put(lab, "font_scene_height", label_h)
                    put(lab, "visible", True)
                else:
                    put(lab, "visible", False)
        self._board_drawn = drawn

    def _update_surface(self, shape, design: Design) -> None:
        layout = layout_of(design)
        nodes = np.asarray(shape.nodes)
        s, off = layout.surface_transform(nodes, np.asarray(shape.node_kind))
        self._surface_xf = (s, off)
        verts = (s * nodes + off).astype(np.float32)
        parts = sc.surface_parts(shape)
        colours = {"substrate": sc.SUBSTRATE_RGB, "top": sc.TOP_RGB, "wall": sc.WALL_RGB}
        with self._scene_lock, self.server.atomic():
            for name, faces in parts.items():
                h = self._surface.get(name)
                if len(faces) == 0:
                    if h is not None:
                        _assign_changed(h, "visible", False)
                    continue
                if h is None:
                    h = self.server.scene.add_mesh_simple(
                        f"/surface/{name}",
                        vertices=verts,
                        faces=faces,
                        color=colours[name],
                        side="double",
                        cast_shadow=self.shadows,
                        receive_shadow=self.shadows,
                    )
                    h.on_click(self._guard(self._on_surface_click))
                    self._surface[name] = h
                else:
                    # only what changed goes over the wire: faces only when the snag topology changed
                    h.vertices = verts
                    if not np.array_equal(self._surface_faces.get(name), faces):
                        h.faces = faces
                    _assign_changed(h, "visible", not self.cut_mode and not (name == "substrate" and self._substrate_covered()))
                self._surface_faces[name] = faces
                if self.cut_mode:
                    _assign_changed(h, "visible", False)

    def scene_points(self) -> np.ndarray:
        """(K, 3) float, scene units: the board's cell corners, the rest shape's nodes and, while shown, the GA's best
        shape (what a view frames)."""
        layout = self.layout
        c = layout.cell_centres()
        pts = [c + [sx * 0.5 * layout.h, sy * 0.5 * layout.h, 0] for sx in (-1, 1) for sy in (-1, 1)]
        shape = self.shape
        if shape is not None and hasattr(self, "_surface_xf"):
            s, off = self._surface_xf
            pts.append(s * np.asarray(shape.nodes) + off)
        if self._ga_best_handle is not None and self._ga_best_handle.visible:
            pts.append(np.asarray(self._ga_best_handle.vertices, dtype=np.float64))
        return np.concatenate(pts)

    def camera_pose(self, aspect: float, fov: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, look_at) that show :meth:`scene_points` whole, seen from the front above, left of the GUI
        panel, for a view of ``aspect`` (width / height) and vertical field of view ``fov`` (radians)."""
        pts = self.scene_points()
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = 0.5 * (lo + hi)
        d = FRAME_DIRECTION / np.linalg.norm(FRAME_DIRECTION)
        right = np.cross(d, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, d)
        rel = pts - centre
        cx, cy, cz = rel @ right, rel @ up, rel @ d
        tv = np.tan(0.5 * fov) / FRAME_MARGIN
        th = tv * max(aspect, 0.1)
        # the nearest camera distance at which every point is in view, left of the panel (which covers
        # the canvas's right part): |x| / (D + z) <= th (1 - f), |y| / (D + z) <= tv
        dist = float(max(np.max(np.abs(cx) / (th * (1.0 - FRAME_PANEL_FRACTION)) - cz), np.max(np.abs(cy) / tv - cz), 1e-3))
        # the scene's centre goes to the middle of the part left of the panel
        look = centre + FRAME_PANEL_FRACTION * dist * th * right
        return look - dist * d, look

    def frame_view(self, clients=None) -> None:
        """Point the camera of ``clients`` (default: every page, and the pose new pages open with) at the board
        and the shape."""
        if self.server is None:
            return
        if clients is None:
            pos, look = self.camera_pose(16 / 9, float(self.server.initial_camera.fov))
            self.server.initial_camera.position = tuple(pos)
            self.server.initial_camera.look_at = tuple(look)
            clients = list(self.server.get_clients().values())
        for client in clients:
            try:
                cam = client.camera
                aspect, fov = float(cam.aspect), float(cam.fov)
            except (AssertionError, AttributeError):  # the page has not reported its camera yet
                continue
            pos, look = self.camera_pose(aspect, fov)
            with client.atomic():
                cam.up_direction = (0.0, 0.0, 1.0)
                cam.position = tuple(pos)
                cam.look_at = tuple(look)  # after position: setting the position moves look_at along
        self.frames += 1
