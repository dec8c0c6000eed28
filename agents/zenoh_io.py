"""The Zenoh edge in one place: endpoints, session configs from ``broker_config/``, an embedded router.

The JSON5 files in ``broker_config/`` (package data, installed as ``agents.broker_config`` and
found with ``importlib.resources``, so a wheel and a checkout read the same files) hold every setting of the router and of the agent clients,
each explained there (client mode, no scouting: docs/design.md D8); this module only loads
them and applies the per-run overrides (endpoints, lease, credentials) through
``zenoh.Config.insert_json5``, so no JSON5 parser is needed. The link lease is declared once, in
``router.json5`` (the file a standalone router runs with): :data:`DEFAULT_LEASE_MS` is read from
it, and every config loaded here, router or client, default or secure, gets it (or ``--lease-ms``).
:func:`client_config` is the one builder of every client's config (agents, the recorder; with a
secure run's credentials, read by :func:`client_credentials`), and :func:`open_router` the one
way to open a router, default or secure. Endpoints (``proto/host:port...``) are read by
:func:`parse_endpoint`. Nothing else lives here: sessions, subscribers and queryables belong to
the agent and recorder processes.
"""

from __future__ import annotations

import json
import os
import re
import socket
import stat
from collections.abc import Callable, Mapping, Sequence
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
#: Where the link lease is set in a Zenoh config.
LEASE_KEY = "transport/link/tx/lease"


def _declared_lease() -> int:
    """The lease of ``router.json5``: the one place it is written down."""
    return int(json.loads(zenoh.Config.from_file(str(ROUTER_CONFIG)).get_json(LEASE_KEY)))


#: Link lease (ms) on both ends, from ``router.json5``: a hung node is noticed in about this long.
DEFAULT_LEASE_MS = _declared_lease()
# How often open_router tries another free port when the one it picked was taken meanwhile.
_PORT_ATTEMPTS = 3
#: A Zenoh locator: ``proto/host:port`` and anything after the port (``#...``, ``?...``).
_ENDPOINT = re.compile(r"(?P<proto>[a-z0-9]+)/(?P<host>\[[^\]]*\]|[^:/]*):(?P<port>\d+)(?P<rest>.*)")
# Hosts that mean "every interface" in a listening endpoint.
_WILDCARDS = ("0.0.0.0", "[::]", "")


def parse_endpoint(endpoint: str) -> tuple[str, str, str, str] | None:
    """``(proto, host, port, rest)`` of ``proto/host:port...`` (an IPv6 host keeps its brackets),
    or None if ``endpoint`` is not of that form."""
    m = _ENDPOINT.fullmatch(endpoint or "")
    return (m["proto"], m["host"], m["port"], m["rest"]) if m else None


#: The link protocols an endpoint of ours may name (``--listen``, ``--connect``).
PROTOCOLS = ("tcp", "udp", "tls", "quic")


def check_endpoint(endpoint: str, *, listen: bool = False) -> str | None:
    """Why ``endpoint`` is not a usable ``proto/HOST:PORT`` (proto one of :data:`PROTOCOLS`, port
    1..65535, then nothing or Zenoh's ``?metadata`` / ``#config``), or None if it is. A listening
    endpoint may leave the host empty (every interface). Our own check, made before Zenoh sees it:
    Zenoh's own message names its Rust sources."""
    form = "expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447"
    parts = parse_endpoint((endpoint or "").strip())
    if parts is None or endpoint != endpoint.strip():
        return f"{endpoint!r}: {form}"
    proto, host, port, rest = parts
    if proto not in PROTOCOLS:
        return f"{endpoint!r}: unknown protocol {proto!r} (one of {', '.join(PROTOCOLS)})"
    if not host and not listen:
        return f"{endpoint!r}: no host ({form})"
    if host.startswith("[") and not re.fullmatch(r"\[[0-9A-Fa-f:.%a-z0-9]+\]", host):
        return f"{endpoint!r}: bad IPv6 address {host}"
    if not 1 <= int(port) <= 65535:
        return f"{endpoint!r}: port must be in 1..65535, got {int(port)}"
    if rest and rest[0] not in "?#":
        return f"{endpoint!r}: {form}"
    return None


#: OS errors Zenoh reports, as a user reads them.
_OS_REASONS = {98: "address in use", 99: "address not available on this host", 111: "connection refused",
               113: "no route to host", 101: "network unreachable", 13: "permission denied"}


def error_reason(error: BaseException | str) -> str:
    """A Zenoh error (``zenoh.ZError``, or an exception from ``zenoh.open``) as one short line for a
    user: the OS error it comes from when there is one, without the Rust source paths (`` at
    /root/.cargo/...rs:61``) that Zenoh appends; log the raw text at DEBUG."""
    text = str(error)
    m = re.search(r"os error (\d+)", text)
    if m:
        code = int(m[1])
        return _OS_REASONS.get(code) or os.strerror(code).lower()
    if "Unable to connect to any of" in text:
        return "no router answers there"
    text = re.sub(r"\s*at /\S+\.rs:\d+\.?", "", text)   # Zenoh's "at /root/.cargo/.../x.rs:61."
    text = re.sub(r"\s+", " ", text).strip(" .![]")
    return text[:200] or type(error).__name__


def local_endpoint(endpoint: str) -> str:
    """The endpoint clients on this host use for a router listening on ``endpoint``: a wildcard
    address is replaced by loopback."""
    parts = parse_endpoint(endpoint)
    if parts is None or parts[1] not in _WILDCARDS:
        return endpoint
    proto, host, port, rest = parts
    return f"{proto}/{'[::1]' if host == '[::]' else '127.0.0.1'}:{port}{rest}"


def reachable_endpoint(endpoint: str) -> str:
    """The endpoint a client on another host uses to reach a router listening on ``endpoint``:
    a wildcard address (0.0.0.0, [::]) is replaced by this host's address."""
    parts = parse_endpoint(endpoint)
    if parts is None or parts[1] not in _WILDCARDS:
        return endpoint
    proto, _, port, rest = parts
    host = None
    try:  # the address of the interface of the default route (no packet is sent)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))
            host = s.getsockname()[0]
    except OSError:
        pass
    if not host or host.startswith("127."):
        try:
            host = socket.gethostbyname(socket.gethostname())
        except OSError:
            host = None
    return f"{proto}/{host or '<this-host-address>'}:{port}{rest}"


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


def router_config(listen: str, lease_ms: int = DEFAULT_LEASE_MS, peers: Sequence[str] = ()) -> zenoh.Config:
    """Config of a router listening on ``listen`` (e.g. ``tcp/127.0.0.1:7447``) and connecting to
    the routers at ``peers`` (a mesh: :mod:`agents.hosts`; Zenoh keeps retrying one that is not up)."""
    return load_config(ROUTER_CONFIG, {
        "listen/endpoints": [listen],
        LEASE_KEY: _lease(lease_ms),
        **({"connect/endpoints": list(peers)} if peers else {}),
    })


def client_config(connect: str, lease_ms: int = DEFAULT_LEASE_MS, user: str | None = None,
                  password: str | None = None, *, config: str | os.PathLike[str] | None = None,
                  credentials: str | os.PathLike[str] | None = None) -> zenoh.Config:
    """Config of a client (an agent, the recorder) of the router at ``connect``.

    ``config``: a JSON5 client config to use instead of ``broker_config/agent.json5``.
    ``user``/``password``: a login. ``credentials``: a secure run's credential file (one
    ``user:password`` line, made by :mod:`agents.security`, read by :func:`client_overrides`) to
    log in with, and for a ``tls/...`` endpoint the run's certificates beside it; ValueError if
    they are unusable."""
    overrides: dict[str, Any] = {
        "connect/endpoints": [connect],
        LEASE_KEY: _lease(lease_ms),
    }
    if (user is None) != (password is None):
        raise ValueError("give both user and password, or neither")
    if user is not None and credentials is not None:
        raise ValueError("give a login (user, password) or a credential file, not both")
    if user is not None:
        overrides["transport/auth/usrpwd"] = {"user": user, "password": password}
    if credentials is not None:
        overrides.update(client_overrides(credentials, connect))
    return load_config(AGENT_CONFIG if config is None else config, overrides)


# ------------------------------------------------------- a secure run's files, as a client reads them
# (agents.security makes them; it builds on this module, which never imports it)

#: The run's certificate authority (TLS), beside the credential files.
CA_FILE = "ca.pem"
# A user name or password is one chunk of a "user:password" line: no separator, no blanks.
_TOKEN = re.compile(r"[A-Za-z0-9_-]{1,128}")


def client_credentials(path: str | os.PathLike[str]) -> tuple[str, str]:
    """The ``(user, password)`` in credential file ``path`` (one ``user:password`` line).

    Refused (ValueError) if the file is not a regular file, if group or others may read or write
    it (like ssh with a private key: ``chmod 600 FILE``), or if it does not hold exactly one valid
    line. The message never quotes the file's content.
    """
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise ValueError(f"credential file {path}: no such file") from None
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"credential file {path}: not a regular file")
    if info.st_mode & 0o077:
        raise ValueError(f"credential file {path}: readable by others (mode {stat.S_IMODE(info.st_mode):o}); "
                         f"chmod 600 {path}")
    if info.st_size > 1024:
        raise ValueError(f"credential file {path}: too large to be a credential file")
    lines = [line.strip() for line in path.read_text(encoding="utf-8", errors="replace").splitlines()]
    lines = [line for line in lines if line]
    if len(lines) != 1 or lines[0].count(":") != 1:
        raise ValueError(f"credential file {path}: expected one line user:password")
    user, password = lines[0].split(":")
    if not (_TOKEN.fullmatch(user) and _TOKEN.fullmatch(password)):
        raise ValueError(f"credential file {path}: user and password must be 1-128 of A-Z a-z 0-9 _ -")
    return user, password


def _private_file(path: Path, what: str) -> Path:
    try:
        info = path.stat()
    except FileNotFoundError:
        raise ValueError(f"{what} {path}: no such file (copy it beside the credential file)") from None
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"{what} {path}: not a regular file")
    if info.st_mode & 0o077 and path.suffix == ".key":
        raise ValueError(f"{what} {path}: readable by others (mode {stat.S_IMODE(info.st_mode):o}); chmod 600 {path}")
    return path


def client_overrides(credentials: str | os.PathLike[str], connect: str) -> dict[str, Any]:
    """The Zenoh settings a client needs to log in with the ``credentials`` file: its user and
    password, and for a ``tls/...`` endpoint the run's CA and the client's certificate and key,
    found beside the credential file (``ca.pem``, ``<user>.pem``, ``<user>.key``)."""
    path = Path(credentials)
    user, password = client_credentials(path)
    out: dict[str, Any] = {"transport/auth/usrpwd": {"user": user, "password": password}}
    if str(connect).startswith("tls/"):
        d = path.parent
        out["transport/link/tls"] = {
            "root_ca_certificate": str(_private_file(d / CA_FILE, "CA certificate")),
            "connect_certificate": str(_private_file(d / f"{user}.pem", "certificate")),
            "connect_private_key": str(_private_file(d / f"{user}.key", "private key")),
            "enable_mtls": True,
        }
    return out


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (another process may still take it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def open_router(endpoint: str | None = None, lease_ms: int = DEFAULT_LEASE_MS, *,
                config: Callable[[str], zenoh.Config] | None = None, proto: str = "tcp"
                ) -> tuple[zenoh.Session, str]:
    """Open an embedded router (a session in router mode) and return it with its endpoint.

    ``config`` makes the router's config for a listening endpoint (default: :func:`router_config`
    with ``lease_ms``; the secure profile passes its own). Without ``endpoint`` it listens on a
    free loopback port (``proto/127.0.0.1:PORT``), retrying with another port if the one picked
    was taken in between. The caller closes the session.
    """
    make = config or (lambda listen: router_config(listen, lease_ms))
    if endpoint is not None:
        return zenoh.open(make(endpoint)), endpoint
    for attempt in range(_PORT_ATTEMPTS):
        endpoint = f"{proto}/127.0.0.1:{free_port()}"
        try:
            return zenoh.open(make(endpoint)), endpoint
        except zenoh.ZError:
            if attempt == _PORT_ATTEMPTS - 1:
                raise  # taken every time: not a race
    raise AssertionError("unreachable")  # pragma: no cover
