"""The engine's front, in its own process: the aiohttp + Socket.IO app and one handler per
event, the command line and its settings, access control, pacing, the monitor, the dashboard and
the browser game. It answers with NumPy and never imports torch."""
