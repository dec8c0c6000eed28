"""A router mesh from a hosts file: ``python launch.py --hosts hosts.toml`` (docs/design.md D8).

The file names the hosts of a run, each with the endpoint its router listens on and the agents it
runs::

    [[hosts]]
    name = "a"
    listen = "tcp/192.0.2.1:7447"
    agents = [1, 2]

    [[hosts]]
    name = "b"
    listen = "tcp/192.0.2.2:7447"
    agents = [3, 4]

Every host runs one Zenoh router; each router listens on its entry's ``listen`` and connects to
every other entry's, so the routers form a full mesh and Zenoh routes between them. Every agent
is a client of its own host's router. :func:`load` reads and checks the file (every key, every
agent of the scenario on exactly one host, endpoints well formed and distinct) before anything
starts; a bad file is one :class:`HostsError` line naming the file, the entry and the field.
:meth:`Mesh.here` says which entry is this host: the one ``--host`` names, else the first whose
listen address belongs to this machine. :func:`member_command` is the command that starts a
host's part of a run (its router and its agents) on that host.
"""

from __future__ import annotations

import re
import socket
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from agents.zenoh_io import check_endpoint, parse_endpoint

#: The keys of one ``[[hosts]]`` entry (all required).
ENTRY_KEYS = ("name", "listen", "agents")
#: A host's name: used in file names and on command lines.
_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")


class HostsError(ValueError):
    """A bad hosts file: the message is one line naming the file, the entry and the field."""


@dataclass(frozen=True)
class Host:
    """One entry: its ``name``, the endpoint its router listens on, the agents it runs."""

    name: str
    listen: str
    agents: tuple[int, ...]


@dataclass(frozen=True)
class Mesh:
    """The hosts of a run, in the file's order (``source``: the file, for messages)."""

    source: str
    hosts: tuple[Host, ...]

    def host(self, name: str) -> Host:
        """The entry called ``name`` (HostsError naming the entries if there is none)."""
        for h in self.hosts:
            if h.name == name:
                return h
        raise HostsError(f"--host {name}: {self.source} has no host of that name "
                         f"(it has {', '.join(h.name for h in self.hosts)})")

    def here(self, name: str | None = None) -> Host:
        """This host's entry: ``name``'s (``--host``), or the first whose listen address is an
        address of this machine (two entries on one machine: the first; name the other)."""
        if name is not None:
            return self.host(name)
        for h in self.hosts:
            if is_local(h.listen):
                return h
        raise HostsError(f"{self.source}: no host listens on an address of this machine; "
                         "say which host this is with --host NAME")

    def peers(self, host: Host) -> list[str]:
        """The endpoints ``host``'s router connects to: every other host's router."""
        return [h.listen for h in self.hosts if h is not host]

    def where(self) -> dict[int, str]:
        """Agent -> the name of its host."""
        return {a: h.name for h in self.hosts for a in h.agents}


def parse(data: Mapping[str, Any], source: str, n_agents: int) -> Mesh:
    """The mesh in ``data`` (a parsed hosts file called ``source``) for a scenario of agents
    1..``n_agents``; HostsError at the first problem (pure: no I/O)."""
    extra = sorted(set(data) - {"hosts"})
    if extra:
        raise HostsError(f"{source}: unknown key {extra[0]!r} (a hosts file holds [[hosts]] entries only)")
    entries = data.get("hosts")
    if not isinstance(entries, list) or not entries:
        raise HostsError(f"{source}: hosts: expected [[hosts]] entries with {', '.join(ENTRY_KEYS)}")
    hosts: list[Host] = []
    owner: dict[int, str] = {}
    names: set[str] = set()
    listens: dict[tuple[str, str, str], str] = {}
    for k, entry in enumerate(entries, 1):
        where = f"{source}: hosts[{k}]"
        if not isinstance(entry, dict):
            raise HostsError(f"{where}: expected a table with {', '.join(ENTRY_KEYS)}")
        if isinstance(entry.get("name"), str):
            where += f" ({entry['name']})"
        for key in entry:
            if key not in ENTRY_KEYS:
                raise HostsError(f"{where}: unknown key {key!r} (expected {', '.join(ENTRY_KEYS)})")
        for key in ENTRY_KEYS:
            if key not in entry:
                raise HostsError(f"{where}: {key}: missing")
        name, listen, agents = entry["name"], entry["listen"], entry["agents"]
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise HostsError(f"{where}: name: expected 1-64 of A-Z a-z 0-9 _ . -, got {name!r}")
        if name in names:
            raise HostsError(f"{where}: name: {name!r} names an earlier host too")
        names.add(name)
        if not isinstance(listen, str):
            raise HostsError(f"{where}: listen: expected an endpoint like tcp/192.0.2.1:7447, got {listen!r}")
        problem = check_endpoint(listen)   # a concrete host: the other routers connect to it
        if problem:
            raise HostsError(f"{where}: listen: {problem}")
        proto, addr, port, _ = parse_endpoint(listen)  # type: ignore[misc]
        if addr in ("0.0.0.0", "[::]"):
            raise HostsError(f"{where}: listen: {listen!r}: name this host's address, not every "
                             "interface (the other routers connect to it)")
        if (proto, addr, port) in listens:
            raise HostsError(f"{where}: listen: {listen!r} is host {listens[proto, addr, port]}'s too")
        listens[proto, addr, port] = name
        if not isinstance(agents, list) or not agents:
            raise HostsError(f"{where}: agents: expected a list of agent ids, got {agents!r}")
        for a in agents:
            if isinstance(a, bool) or not isinstance(a, int) or not 1 <= a <= n_agents:
                raise HostsError(f"{where}: agents: {a!r} is not an agent id of the scenario (1..{n_agents})")
            if a in owner:
                raise HostsError(f"{where}: agents: agent {a} is on host {owner[a]} too")
            owner[a] = name
        hosts.append(Host(name, listen, tuple(agents)))
    missing = [a for a in range(1, n_agents + 1) if a not in owner]
    if missing:
        raise HostsError(f"{source}: hosts: agent {_ids(missing)} on no host (every agent 1..{n_agents} "
                         "must be in one entry's agents)")
    return Mesh(source, tuple(hosts))


def _ids(ids: Sequence[int]) -> str:
    return ", ".join(map(str, ids[:8])) + (", ..." if len(ids) > 8 else "")


def load(path: str | Path, n_agents: int) -> Mesh:
    """Read and check the hosts file ``path`` (see :func:`parse`)."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise HostsError(f"{path}: no such hosts file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise HostsError(f"{path}: cannot read it: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise HostsError(f"{path}: not TOML: {e}") from None
    return parse(data, str(path), n_agents)


def is_local(endpoint: str) -> bool:
    """Whether the host of ``endpoint`` is an address of this machine (one it can bind)."""
    parts = parse_endpoint(endpoint)
    if parts is None:
        return False
    host = parts[1].strip("[]")
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except OSError:
        return False
    for family, kind, _, _, addr in infos:
        try:
            with socket.socket(family, kind) as s:
                s.bind((addr[0], 0))
            return True
        except OSError:
            continue
    return False


def member_command(host: Host, run_id: str, forward: Sequence[str], python: str = "python") -> list[str]:
    """The command that runs ``host``'s part of run ``run_id`` on that host: its router and its
    agents (``launch.py --host NAME --join RUN``); ``forward``: the run's flags (scenario,
    hosts file, steps, seed, ``--set`` values, barrier time-out), the same on every host."""
    return [python, "launch.py", *forward, "--host", host.name, "--join", run_id]


__all__ = ["ENTRY_KEYS", "Host", "HostsError", "Mesh", "is_local", "load", "member_command", "parse"]
