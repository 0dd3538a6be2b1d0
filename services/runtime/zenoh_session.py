"""Opening the Zenoh session: the one place that builds a Zenoh config.

A service's Zenoh config is an optional JSON5 file (TLS, authentication, access
control live there) plus the vehicle config's and the command line's overrides.
Multicast scouting is forced off unless the file itself turns it on: rowpilot
always names its endpoints (docs/design.md, Deployment).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import json5
import zenoh

from rowpilot.services.runtime.config import DEFAULT_ROUTER_ENDPOINT, ZenohMode, ZenohSettings
from rowpilot.services.runtime.errors import ConfigError, TransportError

log = logging.getLogger(__name__)


def zenoh_config_dict(settings: ZenohSettings) -> dict[str, Any]:
    """The effective Zenoh configuration as a plain dict (testable without Zenoh)."""
    doc: dict[str, Any] = {}
    if settings.config_file:
        path = Path(settings.config_file)
        try:
            doc = json5.loads(path.read_text(encoding="utf-8"))
        except OSError as err:
            raise ConfigError(f"{path}: cannot read Zenoh config: {err.strerror or err}") from err
        except ValueError as err:
            raise ConfigError(f"{path}: not valid JSON5: {err}") from err
        if not isinstance(doc, dict):
            raise ConfigError(f"{path}: a Zenoh config must be a JSON5 object")
    doc["mode"] = settings.mode.value
    scouting = doc.setdefault("scouting", {})
    mcast = scouting.setdefault("multicast", {})
    # Off unless the file itself switched it on, literally.
    explicitly_on = mcast.get("enabled") is True
    mcast["enabled"] = explicitly_on
    # Endpoints: the command line / vehicle config, else the file's, else the
    # local router (a client connects to it; a router listens on it).
    if settings.connect:
        doc.setdefault("connect", {})["endpoints"] = list(settings.connect)
    elif settings.mode is ZenohMode.CLIENT and not doc.get("connect", {}).get("endpoints"):
        doc.setdefault("connect", {})["endpoints"] = [DEFAULT_ROUTER_ENDPOINT]
    if settings.listen:
        doc.setdefault("listen", {})["endpoints"] = list(settings.listen)
    elif settings.mode is ZenohMode.ROUTER and not doc.get("listen", {}).get("endpoints"):
        doc.setdefault("listen", {})["endpoints"] = [DEFAULT_ROUTER_ENDPOINT]
    if settings.mode is ZenohMode.CLIENT:
        # Fail fast so the runtime's own retry loop (with backoff and a log line)
        # is what waits for the router, not a blocking call inside Zenoh.
        doc.setdefault("connect", {}).setdefault("timeout_ms", 0)
    if settings.lease_ms:
        doc.setdefault("transport", {}).setdefault("link", {}).setdefault("tx", {})["lease"] = settings.lease_ms
    # HLC timestamps on every sample (recording, latency): off by default in peers.
    doc.setdefault("timestamping", {}).setdefault("enabled", True)
    return doc


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session; raises :class:`TransportError` if Zenoh refuses."""
    doc = zenoh_config_dict(settings)
    try:
        config = zenoh.Config.from_json5(json.dumps(doc))
    except zenoh.ZError as err:
        raise ConfigError(f"Zenoh rejected the configuration: {err}") from err
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        raise TransportError(f"cannot open Zenoh session ({settings.mode.value}): {err}") from err
