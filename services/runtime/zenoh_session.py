"""Opening the Zenoh session: the one place that builds a Zenoh config.

A service's Zenoh config is an optional JSON5 file (TLS, authentication, access
control live there) plus the vehicle config's and the command line's overrides.
Multicast scouting is forced off unless the file itself turns it on: rowpilot
always names its endpoints (docs/design.md, Deployment).

Whatever cannot work is a :class:`ConfigError` with one readable line, before
Zenoh is asked to open anything: an endpoint that does not parse, a file the
config names (users, TLS keys and certificates) that cannot be read, a setting
Zenoh refuses (the dotted key is named). Zenoh's own messages are translated:
no Rust source locations. Only "no router answers" is a :class:`TransportError`
(a client waits for its router: services/runtime/bus.py retries it).
"""

from __future__ import annotations

import copy
import json
import logging
import re
from pathlib import Path
from typing import Any

import json5
import zenoh

from rowpilot.services.runtime.config import DEFAULT_ROUTER_ENDPOINT, ZenohMode, ZenohSettings
from rowpilot.services.runtime.errors import ConfigError, TransportError

log = logging.getLogger(__name__)

# Zenoh's link protocols; those with a HOST:PORT address first.
_PORT_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws")
_PROTOCOLS = (*_PORT_PROTOCOLS, "unixsock-stream", "unixpipe", "serial", "vsock")
_TLS_PROTOCOLS = ("tls", "quic")
ENDPOINT_FORM = "PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"

# Files a Zenoh config may name; the TLS ones matter only with a tls/quic endpoint.
_AUTH_FILES = (("transport", "auth", "usrpwd", "dictionary_file"),
               ("transport", "auth", "pubkey", "public_key_file"),
               ("transport", "auth", "pubkey", "private_key_file"),
               ("transport", "auth", "pubkey", "known_keys_file"))
_TLS_FILES = tuple(("transport", "link", "tls", k) for k in (
    "root_ca_certificate", "listen_private_key", "listen_certificate", "connect_private_key",
    "connect_certificate"))

_RUST_LOCATION = re.compile(r"\s*\bat\s+\S+\.rs:\d+(?::\d+)?\.?")
_OS_ERROR = re.compile(r"\s*\(os error \d+\)")
_EXPECTED_LIST = re.compile(r",\s*expected one of .*$")
_UNREACHABLE = "Unable to connect to any of"


def endpoint_problem(endpoint: object, *, listen: bool = False) -> str | None:
    """What is wrong with a Zenoh endpoint (``PROTOCOL/ADDRESS[?META][#CONFIG]``),
    or None. Checked here so that a typo is one clear line, not Zenoh's error (or,
    for a client, a retry loop waiting for a router at an address that cannot be)."""
    if not isinstance(endpoint, str) or not endpoint.strip():
        return f"an endpoint is {ENDPOINT_FORM}"
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    protocol, slash, address = locator.partition("/")
    if not slash or not protocol or not address:
        return f"expected {ENDPOINT_FORM}"
    if protocol not in _PROTOCOLS:
        return f"unknown protocol {protocol!r} (one of {', '.join(_PROTOCOLS)})"
    if protocol in _PORT_PROTOCOLS:
        host, colon, port = address.rpartition(":")
        if not colon or not host:
            return f"expected {protocol}/HOST:PORT, e.g. {protocol}/127.0.0.1:7447"
        low = 0 if listen else 1
        if not port.isdigit() or not low <= int(port) <= 65535:
            return f"port {port!r} is not a number in {low}..65535"
    return None


def check_endpoints(endpoints: Any, what: str, *, listen: bool) -> None:
    """Raise :class:`ConfigError` naming ``what`` (an option or a key) for the first
    bad endpoint of ``endpoints`` (a list, or Zenoh's per-mode dict of lists)."""
    for endpoint in _endpoint_list(endpoints):
        problem = endpoint_problem(endpoint, listen=listen)
        if problem is not None:
            raise ConfigError(f"{what} {endpoint!r}: {problem}")


def _endpoint_list(endpoints: Any) -> list[Any]:
    if isinstance(endpoints, dict):  # Zenoh's { router: [...], peer: [...], client: [...] }
        return [e for v in endpoints.values() for e in (v if isinstance(v, list) else [v])]
    if isinstance(endpoints, list):
        return endpoints
    return [] if endpoints is None else [endpoints]


def zenoh_error_text(err: BaseException | str) -> str:
    """A Zenoh error as one readable line: no Rust source locations, os error
    numbers or the list of every key Zenoh knows."""
    text = str(err)
    in_use = re.search(r"bound to (\S+?):? \[.*Address already in use", text)
    if in_use:
        return f"{in_use.group(1)}: address already in use (another router on that port?)"
    text = _OS_ERROR.sub("", _RUST_LOCATION.sub("", text))
    text = _EXPECTED_LIST.sub("", text)
    text = " ".join(text.split()).replace("[", "").replace("]", "")
    return text.rstrip(" .!") or "unknown Zenoh error"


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
            found = re.fullmatch(r"<string>:(\d+) (.*) at column (\d+)", str(err))
            where = f"line {found[1]}, column {found[3]}: {found[2]}" if found else str(err)
            raise ConfigError(f"{path}: not valid JSON5: {where}") from err
        if not isinstance(doc, dict):
            raise ConfigError(f"{path}: a Zenoh config must be a JSON5 object")
        for section in ("connect", "listen"):
            if section in doc and not isinstance(doc[section], dict):
                raise ConfigError(f"{path}: {section} must be an object, e.g. {{ endpoints: [...] }}")
            check_endpoints(doc.get(section, {}).get("endpoints"), f"{path}: {section}.endpoints",
                            listen=section == "listen")
    doc["mode"] = settings.mode.value
    scouting = doc.setdefault("scouting", {})
    mcast = scouting.setdefault("multicast", {})
    # Off unless the file itself switched it on, literally.
    explicitly_on = mcast.get("enabled") is True
    mcast["enabled"] = explicitly_on
    # Endpoints: the command line / vehicle config, else the file's, else the
    # local router (a client connects to it; a router listens on it).
    if settings.connect:
        check_endpoints(list(settings.connect), "connect endpoint", listen=False)
        doc.setdefault("connect", {})["endpoints"] = list(settings.connect)
    elif settings.mode is ZenohMode.CLIENT and not doc.get("connect", {}).get("endpoints"):
        doc.setdefault("connect", {})["endpoints"] = [DEFAULT_ROUTER_ENDPOINT]
    if settings.listen:
        check_endpoints(list(settings.listen), "listen endpoint", listen=True)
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


def _get(doc: Any, keys: tuple[str, ...]) -> Any:
    for k in keys:
        if not isinstance(doc, dict):
            return None
        doc = doc.get(k)
    return doc


def _check_files(doc: dict[str, Any], source: str) -> None:
    """Every file the config names can be read (Zenoh's own error for a missing
    users file or TLS key says less, and a client would wait for a router forever)."""
    endpoints = [*_endpoint_list(_get(doc, ("connect", "endpoints"))),
                 *_endpoint_list(_get(doc, ("listen", "endpoints")))]
    tls = any(isinstance(e, str) and e.split("/", 1)[0] in _TLS_PROTOCOLS for e in endpoints)
    for keys in (*_AUTH_FILES, *(_TLS_FILES if tls else ())):
        value = _get(doc, keys)
        if value is None:
            continue
        dotted = ".".join(keys)
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{source}: {dotted}: expected a file path, got {value!r}")
        try:
            with open(value, "rb"):
                pass
        except OSError as err:
            raise ConfigError(f"{source}: {dotted}: cannot read {value}: {err.strerror or err}") from err


def _accepts(doc: dict[str, Any]) -> bool:
    try:
        zenoh.Config.from_json5(json.dumps(doc))
    except zenoh.ZError:
        return False
    return True


def _culprit(doc: dict[str, Any]) -> str:
    """The dotted key of the setting Zenoh refuses: the deepest key whose removal
    makes the rest acceptable ("" if no single key does)."""
    path: list[str] = []
    node: Any = doc
    while isinstance(node, dict):
        for key in list(node):
            trial = copy.deepcopy(doc)
            parent = trial
            for k in path:
                parent = parent[k]
            del parent[key]
            if _accepts(trial):
                path.append(key)
                node = node[key]
                break
        else:
            break
    return ".".join(path)


def _source(settings: ZenohSettings) -> str:
    return settings.config_file or "Zenoh config"


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The Zenoh config of ``settings``, checked; raises :class:`ConfigError`."""
    doc = zenoh_config_dict(settings)
    _check_files(doc, _source(settings))
    try:
        return zenoh.Config.from_json5(json.dumps(doc))
    except zenoh.ZError as err:
        key = _culprit(doc)
        where = f"{_source(settings)}: {key}" if key else _source(settings)
        raise ConfigError(f"{where}: Zenoh rejects it: {zenoh_error_text(err)}") from err


def _endpoints(doc: dict[str, Any], section: str) -> str:
    return ", ".join(str(e) for e in _endpoint_list(_get(doc, (section, "endpoints")))) or "(none)"


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session. Raises :class:`TransportError` if no router answers
    (worth retrying), :class:`ConfigError` if the config cannot work."""
    config = zenoh_config(settings)
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        doc = zenoh_config_dict(settings)
        if _UNREACHABLE in str(err):
            # Zenoh says the same when the router refuses the login or the TLS handshake.
            refused = [what for what, on in (
                ("user/password", _get(doc, ("transport", "auth", "usrpwd", "user")) is not None),
                ("TLS certificate", any(str(e).split("/", 1)[0] in _TLS_PROTOCOLS
                                        for e in _endpoint_list(_get(doc, ("connect", "endpoints")))))) if on]
            hint = f" (or it refuses this client's {' or '.join(refused)})" if refused else ""
            raise TransportError(f"no Zenoh router answers at {_endpoints(doc, 'connect')}{hint}") from err
        where = (f"connecting to {_endpoints(doc, 'connect')}" if settings.mode is ZenohMode.CLIENT
                 else f"listening on {_endpoints(doc, 'listen')}")
        raise ConfigError(f"cannot open the Zenoh session ({settings.mode.value}, {where}): "
                          f"{zenoh_error_text(err)}") from err

