"""``rowpilot monitor``: a live terminal dashboard of one vehicle or of every vehicle
seen under ``rowpilot/**``, and ``--once --json`` snapshots for scripts.

- ``state.py``: the pure model (:class:`~services.monitor.state.VehicleSnapshot`,
  :class:`~services.monitor.state.Fleet`) updated from decoded messages and
  liveliness changes with the time passed in.
- ``render.py``: rich renderables (panels, ASCII mini-map, xte sparkline) built from
  a snapshot; :func:`~services.monitor.render.render_text` for tests.
- ``main.py``: the asyncio shell (subscriptions, frame loop, keys, engage queries).
"""
