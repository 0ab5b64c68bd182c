"""Snag Studio: the web app, the command line, import and export around :mod:`solver`."""

__version__ = "0.1.0"
