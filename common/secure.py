"""Secrets a zenoh configuration names or holds must be its owner's alone.

A password or private key that the file's group or other users can read is
one any process on the host can take, and with it act as that client (or as
the router). Like ssh with its keys, qbfd then refuses to start, naming the
file and its mode, rather than run on credentials it cannot vouch for.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any, Iterable

from qbfd.common.errors import ConfigError

__all__ = ["SECRET_FILES", "INLINE_SECRETS", "check_secrets", "secret_problem"]

#: Configuration keys naming a file that holds a secret, and what that secret is.
SECRET_FILES = {
    "transport/auth/usrpwd/dictionary_file": "user:password dictionary",
    "transport/link/tls/listen_private_key": "TLS private key",
    "transport/link/tls/connect_private_key": "TLS private key",
    "transport/auth/pubkey/private_key_file": "private key",
}
#: Configuration keys whose value is itself a secret: the file holding them is a secret file.
INLINE_SECRETS = {
    "transport/auth/usrpwd/password": "a password",
    "transport/link/tls/listen_private_key_base64": "a TLS private key",
    "transport/link/tls/connect_private_key_base64": "a TLS private key",
    "transport/auth/pubkey/private_key_pem": "a private key",
}
#: Options of an endpoint (``tls/HOST:PORT#name=value;...``) naming a private key file.
_ENDPOINT_KEY_FILES = ("listen_private_key_file", "connect_private_key_file")


def secret_problem(path: Path) -> str | None:
    """What makes ``path`` unfit to hold a secret (missing, or open to group or others); None if nothing."""
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        return "not found"
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    open_bits = mode & 0o077
    if open_bits:
        who = " and ".join(w for w, bits in (("its group", 0o070), ("others", 0o007)) if open_bits & bits)
        how = "readable" if open_bits & 0o044 else "writable"
        return f"{how} by {who} (mode {mode:04o}); a secret must be its owner's alone: chmod 600 {path}"
    if not os.access(path, os.R_OK):
        return (f"not readable by this user (uid {os.getuid()}, mode {mode:04o}): "
                f"it must belong to the user the command runs as")
    return None


def _value(config: Any, key: str) -> Any:
    try:
        return json.loads(config.get_json(key))
    except Exception:  # zenoh's ZError: a key this zenoh does not have
        return None


def check_secrets(config: Any, config_file: str | Path | None, endpoints: Iterable[str] = ()) -> None:
    """Raise :class:`ConfigError` for a secret of ``config`` that others could read.

    ``config`` is a ``zenoh.Config`` read from ``config_file`` (None: built
    from flags); ``endpoints`` its connect and listen endpoints, whose
    ``#...private_key_file=PATH`` options name key files too.
    """
    source = f" in {config_file}" if config_file is not None else ""
    named = [(Path(str(path)), f"{what} ({key}{source})")
             for key, what in SECRET_FILES.items() if (path := _value(config, key))]
    for endpoint in endpoints:
        for option in endpoint.partition("#")[2].split(";"):
            name, _, path = option.partition("=")
            if name in _ENDPOINT_KEY_FILES and path:
                named.append((Path(path), f"TLS private key ({name} of endpoint {endpoint.partition('#')[0]})"))
    if config_file is not None:
        held = [what for key, what in INLINE_SECRETS.items() if _value(config, key)]
        if held:
            named.append((Path(config_file), f"zenoh configuration holding {' and '.join(dict.fromkeys(held))}"))
    for path, what in named:
        problem = secret_problem(path)
        if problem:
            raise ConfigError(f"{path}: {what}: {problem}")
