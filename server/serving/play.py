"""Games played in the browser against the engine, served by its own aiohttp app at ``/play/``.

``/play/match-to-sample`` is NeuroStudio's match-to-sample world (``clients/match_to_sample.py``,
its ``cone`` rules) drawn on a canvas: the page explores at random, then lets the engine's
predictions drive its NPC, as ``clients/match_to_sample_demo.py`` does. Its files are in
``server/static/play`` and it talks to the engine through the vendored Socket.IO client, like
any other game; the engine knows nothing of it beyond these routes.
"""

from pathlib import Path

from aiohttp import web

PAGES = Path(__file__).parents[1] / "static" / "play"


async def _match_to_sample(_request: web.Request) -> web.FileResponse:
    return web.FileResponse(PAGES / "match-to-sample.html")


def add_routes(app: web.Application) -> None:
    """The game pages; their scripts and styles are under ``/static/play/``, which
    ``server.serving.dashboard`` serves with the rest of ``server/static``."""
    app.router.add_get("/play/match-to-sample", _match_to_sample)
