"""The vehicle's grant key on disk: read it, or create it on first start.

The supervisor signs its auto grants with this key and the bridges check them
(protocol/grant.py, docs/security.md). Whichever of them starts first creates the
file: 32 bytes from the OS's random source, mode 0600, written to a temporary
file and linked into place so that no reader ever sees a half-written key and
two processes starting at once end with one key. A key file that others may
read is refused: the key is what makes a grant the supervisor's.
"""

from __future__ import annotations

import logging
import os
import stat
from pathlib import Path

from rowpilot.protocol.grant import GRANT_KEY_BYTES, GrantKeyError, format_grant_key, parse_grant_key
from rowpilot.services.runtime.errors import ConfigError

log = logging.getLogger(__name__)

__all__ = ["load_or_create_grant_key"]


def load_or_create_grant_key(path: str | os.PathLike[str]) -> bytes:
    """The key in ``path``, created there if there is none. Raises ConfigError."""
    path = Path(path)
    try:
        return _read(path)
    except FileNotFoundError:
        pass
    _create(path)
    return _read(path)


def _read(path: Path) -> bytes:
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"grant key {path}: not a regular file")
        if st.st_mode & stat.S_IROTH:
            raise ConfigError(f"grant key {path}: readable by every user (mode {stat.S_IMODE(st.st_mode):04o}); "
                              "chmod o-r it: only the supervisor and the bridges may read it")
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise
    except UnicodeDecodeError as err:
        raise ConfigError(f"grant key {path}: not a key file (64 hexadecimal digits)") from err
    except OSError as err:
        raise ConfigError(f"grant key {path}: cannot read: {err.strerror or err}") from err
    try:
        return parse_grant_key(text)
    except GrantKeyError as err:
        raise ConfigError(f"grant key {path}: {err}") from err


def _create(path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, format_grant_key(os.urandom(GRANT_KEY_BYTES)).encode("ascii"))
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, path)  # fails if another process made it first: theirs is the key
            log.warning("created the vehicle's grant key %s (mode 0600)", path)
        except FileExistsError:
            pass
    except OSError as err:
        raise ConfigError(f"grant key {path}: cannot create: {err.strerror or err}") from err
    finally:
        try:
            os.unlink(tmp)
        except OSError:
            pass
