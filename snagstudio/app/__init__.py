"""Snag Studio web app (viser): paint snags, see the rest shape live, save and export.

``main()`` starts the server; :class:`SnagStudioApp` is the app object (tests drive it in-process);
:mod:`.design`, :mod:`.painting`, :mod:`.state` and :mod:`.autosave` hold the design, the painting tools,
undo/redo and autosave without any viser dependency.
"""

from .autosave import Autosaver
from .design import Design, default_design, design_from_json, design_to_json
from .state import DesignState

__all__ = ["Autosaver", "Design", "DesignState", "SnagStudioApp", "default_design", "design_from_json", "design_to_json", "main"]


def __getattr__(name: str):
    # viser is an optional dependency: import the server module only when it is asked for
    if name in ("SnagStudioApp", "main"):
        from . import server

        return getattr(server, name)
    raise AttributeError(name)
