"""weave.py
----------
The Weave tab: the weave's kind (sheet, cone, saddle, column) and parameters, and the ribbon material.

:class:`WeaveTab` is one part of :class:`snagstudio.app.server.SnagStudioApp`.
"""

from __future__ import annotations

import functools
import logging

from ..state import DEFAULT_WEAVE_PARAMS, MATERIAL_PRESETS, MAX_SHEET, WEAVE_KINDS, WEAVE_PARAMS, Design

log = logging.getLogger("snagstudio.app")

MATERIAL_FIELDS = (
    ("E", "E (MPa)"),
    ("nu", "ν"),
    ("t", "thickness t (mm)"),
    ("w", "ribbon width w (mm)"),
    ("d", "gap d (mm)"),
    ("C_B", "C_B"),
    ("C_A", "C_A"),
)
WEAVE_LABELS = {
    "M": "Cells M (x)",
    "N": "Cells N (y)",
    "n": "Cells per sector side n",
    "a": "Base a (cells)",
    "b": "Base b (cells)",
    "h": "Height h (cells)",
}
WEAVE_HINTS = {
    "sheet": "flat M x N sheet",
    "cone": "three n x n sectors around a cube corner (n = 7: the paper's 21 ribbons)",
    "saddle": "six n x n sectors around a valence-6 vertex (n = 7: 42 ribbons)",
    "column": "surface of an a x b x h box, closed by its cover or open at the top",
}


class WeaveTab:
    """Builder and controller of the Weave tab."""

    def _build_weave_tab(self, gui) -> None:
        """The Weave tab: the weave's kind and parameters, the ribbon material."""
        g = self._guard
        d = self.state.design
        self.weave_dd = gui.add_dropdown(
            "Weave",
            options=WEAVE_KINDS,
            initial_value=d.weave_kind,
            hint="changing the weave starts an empty pattern (undo brings it back)",
        )
        self.weave_md = gui.add_markdown(self._weave_text(d))
        self.weave_inputs = {}
        for key, label in WEAVE_LABELS.items():
            value = d.weave_params.get(key, DEFAULT_WEAVE_PARAMS["column" if key in "abh" else "cone" if key == "n" else "sheet"][key])
            self.weave_inputs[key] = gui.add_number(label, int(value), min=1, max=MAX_SHEET, step=1)
        self.weave_inputs["cover"] = gui.add_checkbox("Cover (closed column)", bool(d.weave_params.get("cover", True)))
        self.size_m, self.size_n = self.weave_inputs["M"], self.weave_inputs["N"]
        self._show_weave_inputs(d.weave_kind)
        self.preset = gui.add_dropdown(
            "Material preset", options=("custom",) + tuple(MATERIAL_PRESETS), initial_value=self._preset_name(d.material)
        )
        self.mat_inputs = {}
        for name, label in MATERIAL_FIELDS:
            self.mat_inputs[name] = gui.add_number(label, float(getattr(d.material, name)), step=1e-4)

        @self.weave_dd.on_update
        @g
        def _(ev) -> None:
            self._apply_weave(ev)

        for handle in self.weave_inputs.values():
            handle.on_update(g(self._apply_weave))

        @self.preset.on_update
        @g
        def _(_) -> None:
            if self._syncing or self.preset.value == "custom":
                return
            self.state.set_material(MATERIAL_PRESETS[self.preset.value])

        for name, handle in self.mat_inputs.items():
            handle.on_update(g(functools.partial(self._apply_material_field, name)))

    def _sync_weave_tab(self, design: Design, put) -> None:
        put(self.weave_dd, "value", design.weave_kind)
        for key, v in design.weave_params.items():
            put(self.weave_inputs[key], "value", v)
        for key, handle in self.weave_inputs.items():
            put(handle, "visible", key in WEAVE_PARAMS[design.weave_kind])
        put(self.weave_dd, "hint", WEAVE_HINTS[design.weave_kind])
        put(self.weave_md, "content", self._weave_text(design))
        put(self.preset, "value", self._preset_name(design.material))
        for name, handle in self.mat_inputs.items():
            put(handle, "value", float(getattr(design.material, name)))

    @staticmethod
    def _preset_name(material) -> str:
        for name, m in MATERIAL_PRESETS.items():
            if m == material:
                return name
        return "custom"

    def _show_weave_inputs(self, kind: str) -> None:
        for key, handle in self.weave_inputs.items():
            handle.visible = key in WEAVE_PARAMS[kind]
        self.weave_dd.hint = WEAVE_HINTS[kind]

    @staticmethod
    def _weave_text(d: Design) -> str:
        return f"**{d.describe()}**: {d.n_cells} cells"

    def weave_inputs_params(self, kind: str) -> dict:
        """The Weave tab's values for a kind's parameters (ValueError naming a value that is not whole)."""
        out = {}
        for key in WEAVE_PARAMS[kind]:
            v = self.weave_inputs[key].value
            if key == "cover":
                out[key] = bool(v)
                continue
            if v is None or float(v) != int(v):
                raise ValueError(f"{kind} weave: {WEAVE_LABELS[key]} must be a whole number, got {v!r}")
            out[key] = int(v)
        return out

    def _apply_weave(self, ev=None) -> None:
        """Weave tab edit: the weave kind or one of its parameters changed."""
        if self._syncing:
            return
        kind = self.weave_dd.value
        try:
            params = self.weave_inputs_params(kind)
            if kind != self.state.design.weave_kind:
                # a new kind opens with its defaults; the inputs of the kinds share keys only for sheets
                params = dict(DEFAULT_WEAVE_PARAMS[kind]) if kind != "sheet" else params
            self.state.set_weave(kind, params)
        except ValueError:
            self._sync_gui(self.state.design)  # put the old weave back (the GUI differs now), then tell the user
            raise

    def _apply_material_field(self, name: str, ev) -> None:
        if self._syncing:
            return
        try:
            mat = self.state.design.material.replace(**{name: float(self.mat_inputs[name].value)})
        except (TypeError, ValueError):
            self._sync_gui(self.state.design)
            raise
        self.state.set_material(mat)
