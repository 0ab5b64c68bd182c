"""The app's GUI panel, one module per tab: each holds the tab's builder (its handles and their callbacks) and
its controller (what the callbacks do), as a part of :class:`snagstudio.app.server.SnagStudioApp`."""
