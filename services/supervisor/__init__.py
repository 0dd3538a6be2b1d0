"""The supervisor: mode switching and the safety rules (docs/design.md, "Safety rules").

``core`` is the pure state machine, ``eventlog`` the append-only log on disk.
"""
