"""overlay.py
-------------
Target comparison for the app, with no viser in sight: shipped targets, checked uploads, the
per-node deviation δ/L̄ of a rest shape's smoothed surface (paper eq. (4) and Fig. S1), its colormap and
legend, and where the registered target is drawn in the scene.

The numbers come from the core: :func:`solver.smooth.smoothed_surface` (snag tops and walls removed),
:func:`solver.deviation.shape_deviation` (rigid registration + exact point-to-surface distance),
:func:`solver.model.ribbons.mean_ribbon_length` (L̄) and the fitness of :mod:`solver.design.fitness`
(L = (1/Q) Σ d_q² + λ Σ θ_p).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snagstudio.design import TargetRef

TARGETS_DIR = Path(__file__).resolve().parents[2] / "assets" / "targets"
DEFAULT_TARGET = "calf_9x9"  # the issue: the app opens with a 9 x 9 sheet and the shipped calf patch
TARGET_SUFFIXES = (".stl", ".ply", ".obj")
TARGET_UPLOAD_LIMIT = 50 << 20  # viser's websocket message limit
COLORMAP = "viridis"
TARGET_RGB = (110, 190, 120)
BESIDE_OFFSET = np.array([0.0, 1.2, 0.0])  # scene units: "beside" puts the target behind the shape, on screen above it


# ----------------------------------------------------------------------------- shipped targets
@dataclass(frozen=True)
class ShippedTarget:
    """One file of ``assets/targets``.

    Attributes
    ----------
    name : str
        File stem, e.g. ``"calf_9x9"``.
    path : Path
    kind : {"patch", "scan", "analytic"}
        Scans are whole limbs to cut patches from; patches and analytic surfaces are sheet-sized.
    label : str
        What the dropdown shows.
    """

    name: str
    path: Path
    kind: str
    label: str


def shipped_targets(folder: str | Path | None = None) -> dict[str, ShippedTarget]:
    """The targets listed in ``patches.json`` whose files exist, patches first, then analytic, then scans.

    Returns an empty dict when the folder or its ``patches.json`` is missing (an installed copy without assets).
    """
    folder = Path(folder) if folder is not None else TARGETS_DIR
    index = folder / "patches.json"
    if not index.is_file():
        return {}
    try:
        data = json.loads(index.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{index}: cannot read the target index: {exc}") from exc
    out: dict[str, ShippedTarget] = {}
    for section, kind in (("patches", "patch"), ("analytic", "analytic"), ("scans", "scan")):
        for name, info in sorted((data.get(section) or {}).items()):
            path = folder / str(info.get("file", f"{name}.ply"))
            if not path.is_file():
                continue
            if kind == "patch":
                label = f"{name} ({info.get('sheet', '?')} patch, {info.get('scan', '')})"
            elif kind == "scan":
                label = f"{name} (whole scan: click it to cut a patch)"
            else:
                label = f"{name} (analytic)"
            out[name] = ShippedTarget(name=name, path=path, kind=kind, label=label)
    return out


def target_ref(path: str | Path, scale: float = 1.0) -> TargetRef:
    """The design's target reference for a file: its absolute path and the scale to mm."""
    return TargetRef(Path(path).resolve(), float(scale))


def default_target_ref() -> TargetRef | None:
    """Reference to the shipped calf patch, None when the assets are not there."""
    t = shipped_targets().get(DEFAULT_TARGET)
    return target_ref(t.path) if t is not None else None


def ref_key(ref) -> tuple | None:
    """Hashable identity of a target reference (TargetRef or its dict: path and scale)."""
    ref = TargetRef.of(ref)
    if ref is None:
        return None
    return (str(ref.path), ref.scale)


def load_target_ref(ref):
    """Load a design's target reference (TargetRef or its dict) as a :class:`solver.deviation.Target`
    (ValueError if it cannot be)."""
    from snagstudio.targets import load_target

    ref = TargetRef.of(ref)
    path = ref.path
    try:
        return load_target(path, scale=ref.scale)
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from exc


def check_target_upload(name: str, content: bytes, limit: int = TARGET_UPLOAD_LIMIT) -> str:
    """Check an uploaded target file before anything is written; returns its suffix (".stl", ...).

    Raises
    ------
    ValueError
        Naming the file: empty, larger than ``limit`` bytes, or not STL/PLY/OBJ.
    """
    suffix = Path(str(name)).suffix.lower()
    if suffix not in TARGET_SUFFIXES:
        raise ValueError(
            f"{name}: target files must be {', '.join(s[1:].upper() for s in TARGET_SUFFIXES)}, "
            f"not {suffix or 'a file without extension'!r}"
        )
    if len(content) == 0:
        raise ValueError(f"{name}: the file is empty")
    if len(content) > limit:
        raise ValueError(f"{name}: {len(content)} bytes is larger than the {limit} byte limit for target files")
    return suffix


#: longest target name the GUI panel shows whole, characters: a cut patch of an uploaded scan is named
#: ``<upload stem>-<sha8>_patch_<x>_<y>_<z>_<size>mm`` and would run past the panel's edge
DISPLAY_NAME_CHARS = 28


def display_name(name: str, limit: int = DISPLAY_NAME_CHARS) -> str:
    """``name`` shortened for the GUI panel: unchanged when at most ``limit`` characters, else its
    start and its end (the cut patch's centre and size) around one "…", ``limit`` characters in all.
    The full name stays in the design, the files and the notifications."""
    name = str(name)
    if limit < 3:
        raise ValueError(f"display name limit {limit}: must be at least 3 characters")
    if len(name) <= limit:
        return name
    head = limit // 2
    tail = limit - 1 - head
    return name[:head] + "…" + name[len(name) - tail :]


def safe_file_name(name: str, content: bytes) -> str:
    """A file name for an upload that cannot escape its folder and does not clash: ``stem-<sha8>.ext``."""
    p = Path(str(name).replace("\\", "/")).name
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(p).stem)[:60] or "target"
    return f"{stem}-{hashlib.sha256(content).hexdigest()[:8]}{Path(p).suffix.lower()}"


# ----------------------------------------------------------------------------- deviation overlay
@dataclass(frozen=True)
class Overlay:
    """Deviation of one rest shape from one target, ready to draw.

    Attributes
    ----------
    nodes : (Q, 3) float
        Smoothed-surface nodes (substrate only), rest-shape frame, mm.
    triangles : (T, 3) int
        Into ``nodes``.
    distance : (Q,) float
        δ_q, mm, after rigid registration.
    normalized : (Q,) float
        δ_q / L̄.
    mean_ribbon_length : float
        L̄, mm.
    mean_squared, rms, hausdorff : float
        (1/Q) Σ δ², its square root and max δ (mm², mm, mm).
    n_snags : int
        Σ θ_p.
    lam : float
        Sparsity weight λ used in ``fitness``.
    fitness : float
        Paper eq. (4): mean_squared + λ n_snags.
    rotation : (3, 3) float
    translation : (3,) float
        Registration: target-frame point = rotation @ node + translation.
    seconds : float
        Wall time of the computation.
    """

    nodes: np.ndarray
    triangles: np.ndarray
    distance: np.ndarray
    normalized: np.ndarray
    mean_ribbon_length: float
    mean_squared: float
    rms: float
    hausdorff: float
    n_snags: int
    lam: float
    fitness: float
    rotation: np.ndarray
    translation: np.ndarray
    seconds: float


def compute_overlay(shape, target, lam: float | None = None, initial=None) -> Overlay:
    """Register a rest shape's smoothed surface to a target and measure δ/L̄ and the fitness.

    Parameters
    ----------
    shape : RestShape
        Needs nodes, triangles, triangle_kind, weave, theta, material.
    target : solver.deviation.Target
    lam : float, optional
        Sparsity weight λ (default the paper's, ``solver.design.fitness.DEFAULT_LAMBDA``).
    initial : (rotation (3, 3) float, translation (3,) float), optional
        Warm start: refine only this pose (e.g. the previous edit's registration) instead of the global
        search from the principal-axes candidates (``solver.registration.register(initial=...,
        global_search=False)``): about half the time on a 9 x 9 sheet, and the same pose when the
        shape moved little. Without it the search is global.

    Raises
    ------
    ValueError
        From the core, e.g. when every cell is snagged and no substrate is left to compare.
    """
    from solver.measure.deviation import shape_deviation
    from solver.design.fitness import DEFAULT_LAMBDA
    from solver.model.ribbons import mean_ribbon_length
    from solver.geometry.smooth import smoothed_surface

    t0 = time.perf_counter()
    lam = DEFAULT_LAMBDA if lam is None else float(lam)
    if not (math.isfinite(lam) and lam >= 0):
        raise ValueError(f"sparsity weight λ must be a finite number >= 0, got {lam!r}")
    surface = smoothed_surface(shape)
    L = float(mean_ribbon_length(shape.weave, shape.theta, shape.material))
    options = {} if initial is None else {"initial": (initial[0], initial[1]), "global_search": False}
    dev = shape_deviation(shape, target, mean_ribbon_length=L, **options)
    n_snags = int(np.asarray(shape.theta, dtype=bool).sum())
    return Overlay(
        nodes=surface.nodes,
        triangles=surface.triangles,
        distance=np.asarray(dev.distance),
        normalized=np.asarray(dev.normalized),
        mean_ribbon_length=L,
        mean_squared=float(dev.mean_squared),
        rms=float(dev.rms),
        hausdorff=float(dev.hausdorff),
        n_snags=n_snags,
        lam=lam,
        fitness=float(dev.mean_squared) + lam * n_snags,
        rotation=np.asarray(dev.rotation),
        translation=np.asarray(dev.translation),
        seconds=time.perf_counter() - t0,
    )


def warm_up_kernels(shape) -> float:
    """Run the core's deviation kernels once (imports and first-use setup) with a throw-away registration
    of ``shape`` on a small sphere cap, so the first real target is not slow. Returns the seconds it took."""
    from solver.measure.deviation import shape_deviation
    from solver.geometry.targets import sphere_cap

    t0 = time.perf_counter()
    pts = np.asarray(shape.nodes, dtype=np.float64)
    size = float(np.ptp(pts[:, :2], axis=0).max()) or 10.0
    shape_deviation(shape, sphere_cap(3.0 * size, size=size, resolution=9), mean_ribbon_length=1.0)
    return time.perf_counter() - t0


def colour_scale_max(values, fixed: float | None = None) -> float:
    """Top of the colour scale: ``fixed`` if positive, else the largest value (at least 1e-9)."""
    if fixed is not None and fixed > 0:
        return float(fixed)
    v = np.asarray(values, dtype=np.float64)
    return max(float(v.max()) if v.size else 0.0, 1e-9)


def colormap_rgba(values, vmax: float, name: str = COLORMAP) -> np.ndarray:
    """Colours of values on [0, vmax] (clipped).

    Parameters
    ----------
    values : (n,) float
    vmax : float
        > 0.

    Returns
    -------
    (n, 4) uint8 RGBA, opaque.
    """
    import matplotlib

    if not vmax > 0:
        raise ValueError(f"colour scale maximum must be > 0, got {vmax!r}")
    cmap = matplotlib.colormaps[name]
    s = np.clip(np.asarray(values, dtype=np.float64) / vmax, 0.0, 1.0)
    return cmap(s, bytes=True)


def srgb_to_linear(rgba) -> np.ndarray:
    """(n, 4) uint8 sRGB colours → the linear values glTF vertex colours hold (alpha unchanged).

    three.js reads glTF ``COLOR_0`` as linear and converts to sRGB on screen; without this the
    surface would look paler than the legend.
    """
    c = np.asarray(rgba, dtype=np.float64) / 255.0
    rgb = c[:, :3]
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    return np.round(np.column_stack([lin, c[:, 3:]]) * 255.0).astype(np.uint8)


def legend_html(vmax: float, name: str = COLORMAP, n_ticks: int = 5) -> str:
    """A horizontal colour bar for δ/L̄ from 0 to vmax, as HTML for ``gui.add_html``."""
    stops = np.linspace(0.0, 1.0, 9)
    rgba = colormap_rgba(stops * vmax, vmax, name)
    grad = ", ".join(f"rgb({r},{g},{b}) {100 * s:.0f}%" for (r, g, b, _), s in zip(rgba, stops))
    ticks = "".join(f"<span>{v:.3g}</span>" for v in np.linspace(0.0, vmax, n_ticks))
    return (
        '<div style="font-size:0.8em;padding:2px 0.75em 6px 0.75em">'
        '<div class="snag-legend-title">deviation δ/L̄ (colour scale)</div>'
        f'<div style="height:12px;border-radius:3px;background:linear-gradient(to right, {grad})"></div>'
        f'<div style="display:flex;justify-content:space-between">{ticks}</div></div>'
    )


def overlay_markdown(ov: Overlay, target_name: str) -> str:
    """The numbers of an overlay: RMS, max, δ/L̄, fitness."""
    return "\n\n".join(
        [
            f"**{target_name}**: RMS δ **{ov.rms:.3g} mm**, max δ **{ov.hausdorff:.3g} mm**",
            f"RMS δ/L̄ {ov.rms / ov.mean_ribbon_length:.3g}, max δ/L̄ {ov.hausdorff / ov.mean_ribbon_length:.3g} "
            f"(L̄ = {ov.mean_ribbon_length:.4g} mm)",
            f"fitness L = {ov.mean_squared:.4g} mm² + {ov.lam:g} × {ov.n_snags} snags = **{ov.fitness:.4g}**",
            f"{len(ov.nodes)} substrate nodes, {ov.seconds * 1e3:.0f} ms",
        ]
    )


#: a target whose area or size is off the design's by more than this factor (either way) does not fit it
FIT_FACTOR = 1.4


def mesh_area(vertices, faces) -> float:
    """Surface area of a triangle mesh ((V, 3) vertices, (F, 3) faces), in the vertices' units squared."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return 0.5 * float(np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def span(points) -> float:
    """Twice the largest distance of ``points`` (K, 3) from their centroid: a size that does not depend on the
    pose, same units."""
    p = np.asarray(points, dtype=np.float64)
    return 2.0 * float(np.linalg.norm(p - p.mean(axis=0), axis=1).max())


def fit_warning(target, shape, design_area: float, target_name: str = "the target") -> str:
    """'' when ``target`` (vertices, faces in mm) could cover the design, else one line saying why not.

    ``design_area``: the design's woven area, mm² (cells × pitch²); the rest shape's nodes (mm) give its size. A
    target more than :data:`FIT_FACTOR` times larger or smaller in area or span than the design does not fit it
    (a 13 × 13 patch on a 9 × 9 sheet: area × 2.1).
    """
    ta = mesh_area(target.vertices, target.faces)
    ts, ss = span(target.vertices), span(shape.nodes)
    why = []
    for what, t, d, unit in (("area", ta, float(design_area), "mm²"), ("span", ts, ss, "mm")):
        r = t / d if d > 0 else np.inf
        if not (1.0 / FIT_FACTOR <= r <= FIT_FACTOR):
            why.append(f"{what} {t:.0f} {unit} against the design's {d:.0f} {unit} (× {r:.2g})")
    if not why:
        return ""
    return (
        f"**{target_name} does not fit this design**: "
        + "; ".join(why)
        + ". Choose a weave of its size, or cut a patch of the design's size from a scan."
    )


# ----------------------------------------------------------------------------- scene placement
def registered_pose(rotation, translation, scale: float, offset) -> tuple[np.ndarray, np.ndarray]:
    """Scene pose of the target mesh so that it sits where the registration put it under the shape.

    The shape is drawn at ``scale * x + offset`` (x in mm, rest-shape frame) and the registration maps
    x to ``y = R x + t`` (target frame), so a target point y belongs at ``scale * R^T (y - t) + offset``.

    Returns
    -------
    wxyz : (4,) float
        Quaternion of R^T (viser's order).
    position : (3,) float
        Scene position of the target frame's origin; the node's scale is ``scale``.
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    x, y, z, w = Rotation.from_matrix(R.T).as_quat()
    return np.array([w, x, y, z]), np.asarray(offset, dtype=np.float64) - scale * (R.T @ t)


def quaternion_apply(wxyz, points) -> np.ndarray:
    """Rotate (n, 3) points by a unit quaternion (w, x, y, z), the way three.js does: q p q*."""
    w, v = float(wxyz[0]), np.asarray(wxyz[1:], dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    c = np.cross(v, p)
    return p + 2.0 * w * c + 2.0 * np.cross(v, c)


def scan_placement(vertices, centre, size: float = 1.0) -> tuple[float, np.ndarray]:
    """Scale and position showing a whole scan ``size`` scene units across, centred on ``centre``.

    Returns (scale, position): scene point = scale * vertex + position.
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    s = size / max(float((hi - lo).max()), 1e-9)
    return s, np.asarray(centre, dtype=np.float64) - s * 0.5 * (lo + hi)


def pick_mesh_point(vertices, faces, origin, direction) -> np.ndarray | None:
    """First point where a ray hits a triangle mesh, None if it misses (trimesh's ray test).

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    origin, direction : (3,) float

    Returns
    -------
    (3,) float or None
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices=np.asarray(vertices, dtype=np.float64), faces=np.asarray(faces), process=False)
    o = np.asarray(origin, dtype=np.float64).reshape(1, 3)
    d = np.asarray(direction, dtype=np.float64).reshape(1, 3)
    locs, _, _ = mesh.ray.intersects_location(o, d, multiple_hits=True)
    if len(locs) == 0:
        return None
    return locs[int(np.argmin(np.linalg.norm(locs - o, axis=1)))]
