"""``rowpilot bench``: benchmarks that print figures and, with --json, one JSON document."""
