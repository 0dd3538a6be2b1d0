"""Coverage planning: field boundaries to headlands, swaths, routes and mission files.

A tool run on a laptop or the IPC before a mission (``rowpilot plan``), not a
vehicle service: it needs the ``plan`` extra (shapely; pyshp for shapefiles).
``boundary.py`` reads GeoJSON, KML, ISOXML and shapefiles into a :class:`Field`
in local metres; ``coverage.py`` is the pure planner; ``turns.py`` the turn and
transit shapes; ``export.py`` the GeoJSON / PNG / metrics outputs; ``main.py`` the
command. docs/planning.md describes it.
"""
