"""Regenerate the shipped target scans, patches and analytic targets in this folder.

    python assets/targets/make_patches.py --raw RAW

Reads the raw scans from the folder RAW (see README.md for sources, licences and file names), writes binary PLY files (mm) and
``patches.json`` (how each patch was cut). Deterministic: running it again gives the same files.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np

from snagstudio.targets import cut_patch, load_mesh, save_mesh
from solver.geometry import targets as analytic
from solver.geometry.target import Target

HERE = Path(__file__).resolve().parent
PITCH = 10.5  # Mylar cell pitch a = w + d, mm
SHEETS = {"9x9": 9 * PITCH, "13x13": 13 * PITCH}

SCANS = {
    # name: (raw file, licence, keep largest piece)
    "openlimb_skin": ("openlimbtt_v2025-04_fullsize_mean_skin.stl", "CC-BY-SA-4.0", False),
    "meshtbd_forearm": ("meshtbd_just_forearm.stl", "MIT", True),
}
# Patch centres. The calf and forearm centres are on the side of each limb where a quadric fits a
# patch best (OpenLimb at axial fraction 0.35, the forearm at 0.5). The knee sits on the same side of the limb as the calf at
# a larger axial fraction (0 = distal stump end, 1 = proximal cut); 13 x 13 patches move inward so
# the larger square stays off the stump dome and the open proximal cut.
CALF_SIDE = np.array([30.34, -21.12, -63.38])
FOREARM_CENTRE = np.array([-23.38, -31.02, 77.73])
PATCHES = [
    # (patch name, scan, sheet, axial fraction or explicit centre)
    ("calf", "openlimb_skin", "9x9", 0.35),
    ("calf", "openlimb_skin", "13x13", 0.42),
    ("knee", "openlimb_skin", "9x9", 0.85),
    ("knee", "openlimb_skin", "13x13", 0.74),
    ("forearm", "meshtbd_forearm", "9x9", FOREARM_CENTRE),
    ("forearm", "meshtbd_forearm", "13x13", FOREARM_CENTRE),
]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def limb_point(target: Target, side_point: np.ndarray, fraction: float) -> np.ndarray:
    """Surface vertex at an axial fraction of the long axis, on the side of ``side_point``."""
    ax = target.axes[:, 0]
    V = target.vertices[np.unique(target.faces)]
    s = (V - target.centroid) @ ax
    s_side = (side_point - target.centroid) @ ax
    # orient the axis so that the distal end (the stump, at fraction 0) has the smaller s, as in the
    # analysis: the calf side point at fraction 0.35 lies in the lower half
    if s_side > 0.5 * (s.min() + s.max()):
        ax, s, s_side = -ax, -s, -s_side
    s0 = s.min() + fraction * (s.max() - s.min())
    radial = side_point - target.centroid - s_side * ax
    radial /= np.linalg.norm(radial)
    near = np.abs(s - s0) < 2.0
    score = (V[near] - target.centroid) @ radial
    return V[near][int(np.argmax(score))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--raw", required=True, help="folder with the raw scans (file names in SCANS)")
    args = ap.parse_args(argv)
    raw = Path(args.raw)
    info = {"scans": {}, "patches": {}, "analytic": {}}
    meshes = {}
    for name, (fname, licence, largest) in SCANS.items():
        mesh = load_mesh(raw / fname, largest=largest)
        meshes[name] = Target(np.asarray(mesh.vertices), np.asarray(mesh.faces), name=name)
        out = HERE / f"{name}.ply"
        save_mesh(out, mesh.vertices, mesh.faces)
        info["scans"][name] = {
            "source_file": fname,
            "source_sha256": sha256(raw / fname),
            "licence": licence,
            "largest_piece_only": largest,
            "vertices": len(mesh.vertices),
            "faces": len(mesh.faces),
            "file": out.name,
        }
        print(f"{out.name}: {len(mesh.faces)} faces")
    for pname, scan, sheet, where in PATCHES:
        target = meshes[scan]
        centre = where if isinstance(where, np.ndarray) else limb_point(target, CALF_SIDE, where)
        size = SHEETS[sheet]
        patch = cut_patch(target, centre, size)
        out = HERE / f"{pname}_{sheet}.ply"
        save_mesh(out, patch.vertices, patch.faces)
        d = patch.describe()
        d.update(
            {
                "scan": scan,
                "licence": SCANS[scan][1],
                "sheet": sheet,
                "axial_fraction": None if isinstance(where, np.ndarray) else where,
                "area_mm2": round(patch.target().area, 1),
                "area_over_size2": round(patch.target().area / size**2, 3),
                "file": out.name,
            }
        )
        info["patches"][out.stem] = d
        print(f"{out.name}: {d['faces']} faces, area {d['area_mm2']} mm^2 ({d['area_over_size2']} of size^2)")
    for name, t in {
        "sphere_cap_R100": analytic.sphere_cap(100.0, resolution=41),
        "cylinder_R50": analytic.cylinder(50.0, resolution=41),
        "saddle_R80_R120": analytic.saddle(80.0, 120.0, resolution=41),
    }.items():
        out = HERE / f"analytic_{name}.ply"
        save_mesh(out, t.vertices, t.faces)
        info["analytic"][out.stem] = {
            "generator": f"solver.geometry.targets ({t.name}, resolution 41)",
            "faces": t.n_faces,
            "licence": "MIT (project)",
            "file": out.name,
        }
    (HERE / "patches.json").write_text(json.dumps(info, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
