"""Small helpers at the Zenoh edge: session configs from ``broker_config/`` and an embedded router.

The JSON5 files in ``broker_config/`` (package data, installed as ``agents.broker_config`` and
found with ``importlib.resources``, so a wheel and a checkout read the same files) hold every setting of the router and of the agent clients,
each explained there (client mode, no scouting, a 2 s lease: DESIGN D8); this module only loads
them and applies the per-run overrides (endpoints, lease, credentials) through
``zenoh.Config.insert_json5``, so no JSON5 parser is needed. Nothing else lives here: sessions,
subscribers and queryables belong to the agent and recorder processes.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import zenoh

#: The package that holds the Zenoh configs (the top-level ``broker_config/``, mapped into
#: ``agents`` by the build, see pyproject.toml).
CONFIG_PACKAGE = "agents.broker_config"


def _config_dir() -> Path:
    """The directory of the installed configs (``zenoh.Config.from_file`` reads a file path)."""
    try:
        return Path(str(resources.files(CONFIG_PACKAGE)))
    except ModuleNotFoundError:  # a source tree run without installing it: the same files
        return Path(__file__).resolve().parent.parent / "broker_config"


#: The directory of the Zenoh configs.
CONFIG_DIR = _config_dir()
ROUTER_CONFIG = CONFIG_DIR / "router.json5"
AGENT_CONFIG = CONFIG_DIR / "agent.json5"
#: Link lease (ms) on both ends: a hung node is noticed in about this long.
DEFAULT_LEASE_MS = 2000
# How often open_router tries another free port when the one it picked was taken meanwhile.
_PORT_ATTEMPTS = 3


def load_config(path: str | os.PathLike[str], overrides: Mapping[str, Any] | None = None
                ) -> zenoh.Config:
    """The Zenoh config in JSON5 file ``path``, with ``overrides`` ({"a/b/c": value}) applied."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"Zenoh config {path} not found")
    config = zenoh.Config.from_file(str(path))
    for key, value in (overrides or {}).items():
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as e:
            raise ValueError(f"{path}: cannot set {key} to {value!r}: {e}") from None
    return config


def _lease(lease_ms: int) -> int:
    if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms <= 0:
        raise ValueError(f"lease_ms must be a positive int, got {lease_ms!r}")
    return lease_ms


def router_config(listen: str, lease_ms: int = DEFAULT_LEASE_MS) -> zenoh.Config:
    """Config of a router listening on ``listen`` (e.g. ``tcp/127.0.0.1:7447``)."""
    return load_config(ROUTER_CONFIG, {
        "listen/endpoints": [listen],
        "transport/link/tx/lease": _lease(lease_ms),
    })


def client_config(connect: str, lease_ms: int = DEFAULT_LEASE_MS, user: str | None = None,
                  password: str | None = None) -> zenoh.Config:
    """Config of an agent client of the router at ``connect``, with optional user/password."""
    overrides: dict[str, Any] = {
        "connect/endpoints": [connect],
        "transport/link/tx/lease": _lease(lease_ms),
    }
    if (user is None) != (password is None):
        raise ValueError("give both user and password, or neither")
    if user is not None:
        overrides["transport/auth/usrpwd"] = {"user": user, "password": password}
    return load_config(AGENT_CONFIG, overrides)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (another process may still take it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def open_router(endpoint: str | None = None, lease_ms: int = DEFAULT_LEASE_MS
                ) -> tuple[zenoh.Session, str]:
    """Open an embedded router (a session in router mode) and return it with its endpoint.

    Without ``endpoint`` it listens on a free loopback port, retrying with another port if the
    one picked was taken in between. The caller closes the session.
    """
    if endpoint is not None:
        return zenoh.open(router_config(endpoint, lease_ms)), endpoint
    for _ in range(_PORT_ATTEMPTS - 1):
        try:
            return open_router(f"tcp/127.0.0.1:{free_port()}", lease_ms)
        except zenoh.ZError:
            pass  # the port was taken in between: pick another
    return open_router(f"tcp/127.0.0.1:{free_port()}", lease_ms)
