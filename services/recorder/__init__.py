"""Recording, replay and reports.

- ``mcapio``: the one place that writes and reads rowpilot MCAP files.
- ``record`` / ``replay``: the ``rowpilot record`` and ``rowpilot replay`` shells.
- ``analysis``: pure figures of a run (per-row lateral error, track, steering,
  mode and alarm timeline) from decoded messages; the report and the demo share it.
- ``report``: ``rowpilot report``, Markdown + JSON + PNG figures from a recording.

See docs/recording.md.
"""
