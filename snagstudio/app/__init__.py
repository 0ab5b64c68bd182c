"""Snag Studio web app (viser): paint snags, see the rest shape live, save and export.

``main()`` starts the server; :class:`SnagStudioApp` is the app object (tests drive it in-process);
:mod:`.state` holds the design, the painting tools and undo/redo without any viser dependency.
"""

from .state import Autosaver, Design, DesignState, default_design, design_from_json, design_to_json

__all__ = ["Autosaver", "Design", "DesignState", "SnagStudioApp", "default_design", "design_from_json",
           "design_to_json", "main"]


def __getattr__(name: str):
    # viser is an optional dependency: import the server module only when it is asked for
    if name in ("SnagStudioApp", "main"):
        from . import server

        return getattr(server, name)
    raise AttributeError(name)
