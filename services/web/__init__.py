"""``rowpilot web``: the cab display in a browser (docs/web.md).

``model.py`` (pure) turns the monitor's vehicle model (services/monitor/state.py)
into what the page draws and says which controls a user may press;
``server.py`` is the asyncio shell: one Zenoh session, an aiohttp HTTP +
WebSocket server, logins and the ``supervisor/engage`` queries; ``static/`` holds
the page (HTML, CSS and plain JavaScript, served by rowpilot itself).
"""
