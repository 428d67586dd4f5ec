"""The dashboard's page and files, served by the engine's own aiohttp app at ``/``.

Everything it needs ships in the package (``server/static``): its HTML, script and style, and
the official Socket.IO client, vendored with its licence. The page talks to the engine over
Socket.IO as any client does: GetStatus for the brains, WatchDashboard for their seconds,
SaveBrain and ResetBrain for its buttons. The games in the browser (``server.serving.play``) are
added here too, beside the page that watches them train.
"""

from pathlib import Path

from aiohttp import web

from server.serving import play

STATIC = Path(__file__).parents[1] / "static"


async def _index(_request: web.Request) -> web.FileResponse:
    return web.FileResponse(STATIC / "dashboard" / "index.html")


def add_routes(app: web.Application) -> None:
    app.router.add_get("/", _index)
    app.router.add_static("/static/", STATIC, show_index=False, follow_symlinks=False)
    play.add_routes(app)
