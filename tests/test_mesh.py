"""The router mesh (``launch.py --hosts FILE``, agents/hosts.py; docs/design.md D8).

The hosts file is checked before anything starts (core). Two routers on two loopback ports run
the case study with the in-process records (zenoh). In network namespaces, three hosts with a
router each run a swarm of 48 agents with the in-process records, and when one host's router is
killed mid-run its agents are reported lost, the others finish, and the run exits 3 (netns).
The complete run and the one that loses a host are two runs, each against the in-process run.
Waiting is on the processes' output, never on sleeps.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from agents import hosts, launcher
from agents.exits import EXIT_INCOMPLETE, EXIT_USAGE
from agents.runlog import SUMMARY_FILE, read_run
from dpmtl_core import scenario, sim
from dpmtl_core.swarm import swarm
from tests.support import ROOT, Launched, comparable, ip, namespaces

GOOD = {"hosts": [{"name": "a", "listen": "tcp/192.0.2.1:7447", "agents": [1, 3]},
                  {"name": "b", "listen": "tcp/192.0.2.2:7447", "agents": [2, 4]}]}


def _with(k: int, **fields) -> dict:
    """GOOD with entry ``k`` (0-based) changed: a field set, or removed when None."""
    data = json.loads(json.dumps(GOOD))
    for key, value in fields.items():
        if value is None:
            del data["hosts"][k][key]
        else:
            data["hosts"][k][key] = value
    return data


def _toml(data: dict) -> str:
    out = []
    for key, value in data.items():
        if key != "hosts":
            out.append(f"{key} = {json.dumps(value)}")
    for entry in data.get("hosts", []):
        out.append("[[hosts]]")
        out += [f"{k} = {json.dumps(v)}" for k, v in entry.items()]
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------- the file (core)

@pytest.mark.core
def test_a_good_file_gives_each_router_the_others_as_peers():
    mesh = hosts.parse(GOOD, "h.toml", 4)
    a, b = mesh.hosts
    assert (a.name, a.listen, a.agents) == ("a", "tcp/192.0.2.1:7447", (1, 3))
    assert mesh.peers(a) == ["tcp/192.0.2.2:7447"] and mesh.peers(b) == ["tcp/192.0.2.1:7447"]
    assert mesh.where() == {1: "a", 3: "a", 2: "b", 4: "b"}
    assert mesh.here("b") is b
    with pytest.raises(hosts.HostsError, match=r"--host c: h.toml has no host of that name \(it has a, b\)"):
        mesh.here("c")


BAD = [  # (data, the entry and field the message names)
    ({**GOOD, "routers": 1}, "h.toml: unknown key 'routers'"),
    ({"hosts": []}, "h.toml: hosts: expected [[hosts]] entries"),
    (_with(1, port=7447), "h.toml: hosts[2] (b): unknown key 'port'"),
    (_with(0, listen=None), "h.toml: hosts[1] (a): listen: missing"),
    (_with(1, agents=None), "h.toml: hosts[2] (b): agents: missing"),
    (_with(1, name="a"), "h.toml: hosts[2] (a): name: 'a' names an earlier host too"),
    (_with(1, name="b c"), "h.toml: hosts[2] (b c): name: expected"),
    (_with(1, agents=[2, 3]), "h.toml: hosts[2] (b): agents: agent 3 is on host a too"),
    (_with(1, agents=[2]), "h.toml: hosts: agent 4 on no host"),
    (_with(1, agents=[2, 4, 5]), "h.toml: hosts[2] (b): agents: 5 is not an agent id of the scenario (1..4)"),
    (_with(1, agents=[2, True]), "h.toml: hosts[2] (b): agents: True is not an agent id"),
    (_with(1, agents=[]), "h.toml: hosts[2] (b): agents: expected a list of agent ids"),
    (_with(1, listen="tcp/192.0.2.2:99999"), "h.toml: hosts[2] (b): listen: 'tcp/192.0.2.2:99999': port must be"),
    (_with(1, listen="192.0.2.2:7447"), "h.toml: hosts[2] (b): listen: '192.0.2.2:7447': expected PROTO/HOST:PORT"),
    (_with(1, listen="tcp/0.0.0.0:7447"), "h.toml: hosts[2] (b): listen: 'tcp/0.0.0.0:7447': name this host's"),
    (_with(1, listen="tcp/192.0.2.1:7447"), "h.toml: hosts[2] (b): listen: 'tcp/192.0.2.1:7447' is host a's too"),
    (_with(1, listen=7447), "h.toml: hosts[2] (b): listen: expected an endpoint"),
]


@pytest.mark.core
@pytest.mark.parametrize("data, message", BAD, ids=[m.split(": ", 1)[1][:40] for _, m in BAD])
def test_a_bad_file_is_one_line_naming_the_file_entry_and_field(data, message):
    with pytest.raises(hosts.HostsError) as e:
        hosts.parse(data, "h.toml", 4)
    text = str(e.value)
    assert text.startswith(message), text
    assert "\n" not in text


@pytest.mark.core
def test_the_launcher_refuses_a_bad_hosts_file_before_anything_starts(tmp_path, capsys):
    out = tmp_path / "runs"
    for data, field in ((_with(1, agents=[2, 3]), "hosts[2] (b): agents: agent 3 is on host a too"),
                        (_with(0, listen="tcp/192.0.2.1:0"), "hosts[1] (a): listen: 'tcp/192.0.2.1:0': port")):
        path = tmp_path / "hosts.toml"
        path.write_text(_toml(data), encoding="utf-8")
        assert launcher.main(["--hosts", str(path), "--out", str(out)]) == EXIT_USAGE
        lines = capsys.readouterr().err.splitlines()
        assert lines == [f"dpmtl: error: {path}: {field}" + lines[0].split(field, 1)[1]], lines
    (tmp_path / "bad.toml").write_text("[[hosts]\n", encoding="utf-8")
    assert launcher.main(["--hosts", str(tmp_path / "bad.toml"), "--out", str(out)]) == EXIT_USAGE
    assert f"{tmp_path / 'bad.toml'}: not TOML" in capsys.readouterr().err
    for flags, message in ((["--hosts", str(path), "--spawn", "1"], "--spawn: not with --hosts"),
                           (["--hosts", str(path), "--clock", "wall"], "--clock wall: not with --hosts"),
                           (["--host", "a"], "--host: only with --hosts"),
                           (["--hosts", str(path), "--join", "x y"], "--join: ")):
        with pytest.raises(SystemExit) as stop:
            launcher.main(flags + ["--out", str(out)])
        assert stop.value.code == EXIT_USAGE and message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.core
def test_every_host_runs_with_the_same_flags():
    args = launcher._parser().parse_args(["--scenario", "s.json", "--hosts", "h.toml", "--steps", "3", "--seed", "7",
                                          "--set", "controller.r_min=0.2", "--barrier-timeout", "90", "--out", "x"])
    forward = launcher._forwarded(args)
    assert forward == ["--scenario", "s.json", "--hosts", "h.toml", "--steps", "3", "--seed", "7",
                       "--set", "controller.r_min=0.2", "--barrier-timeout", "90.0"]
    cmd = hosts.member_command(hosts.parse(GOOD, "h.toml", 4).hosts[1], "run-1", forward)
    assert cmd == ["python", "launch.py", *forward, "--host", "b", "--join", "run-1"]


# --------------------------------------------------------------------- two routers on loopback

def _comparable(records) -> list[str]:
    """In-process records as :func:`tests.support.comparable` gives a run's."""
    return [json.dumps(r.comparable(), sort_keys=True) for r in sorted(records, key=lambda r: (r.t, r.agent))]


def _member_commands(coordinator: Launched, names: list[str]) -> dict[str, list[str]]:
    """The command the coordinator prints for each other host."""
    out = {}
    while len(out) < len(names):
        m = coordinator.wait_for(r"^dpmtl:\s+host (\S+): (python launch\.py .+)$")
        out[m[1]] = shlex.split(m[2])
    return out


def _start_member(cmd: list[str], out: Path, netns: str | None = None) -> subprocess.Popen[str]:
    assert cmd[:2] == ["python", "launch.py"], cmd
    full = [sys.executable, *cmd[1:], "--out", str(out)]
    return subprocess.Popen((["ip", "netns", "exec", netns] if netns else []) + full, cwd=ROOT, text=True,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


@pytest.mark.zenoh
def test_two_routers_on_loopback_give_the_in_process_records(tmp_path):
    """Host a (found by its loopback address) records; host b joins with the printed command."""
    from agents.zenoh_io import free_port

    steps = 4
    path = tmp_path / "hosts.toml"
    path.write_text(_toml({"hosts": [
        {"name": "a", "listen": f"tcp/127.0.0.1:{free_port()}", "agents": [1, 3]},
        {"name": "b", "listen": f"tcp/127.0.0.1:{free_port()}", "agents": [2, 4]}]}), encoding="utf-8")
    coordinator = Launched("--steps", str(steps), "--hosts", str(path), out=tmp_path / "a")
    member = None
    try:
        _, run_id, run_dir = coordinator.started()
        cmd = _member_commands(coordinator, ["b"])["b"]
        assert cmd[-4:] == ["--host", "b", "--join", run_id], cmd
        member = _start_member(cmd, tmp_path / "b")
        status = coordinator.finish()
        out, member_err = member.communicate(timeout=60)
    finally:
        for p in (coordinator.proc, member):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert status == 0, coordinator.text
    assert member.returncode == 0, member_err
    assert "host b: done (2 of 2 agents exited with status 0)" in member_err
    assert sorted(p.name for p in (tmp_path / "b" / run_id).glob("agent-*.log")) == ["agent-2.log", "agent-4.log"]
    local = sim.simulate(scenario.load("case_study"), steps=steps).records
    assert comparable(run_dir) == _comparable(local)
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert summary["hosts"] == {"a": [1, 3], "b": [2, 4]} and summary["complete"]


# ------------------------------------------------------------ three hosts in network namespaces

#: The swarm of the netns tests, its hosts (agents dealt round-robin, so every edge of the ring
#: joins two hosts and every agent of a killed host has neighbours elsewhere) and their addresses.
SWARM_N, MESH_HOSTS = 48, ("a", "b", "c")
ADDRESS = {"a": "192.0.2.1", "b": "192.0.2.2", "c": "192.0.2.3"}
#: 48 processes start on 2 cores: the agents wait this long for each other (the first one up
#: waits for the last) before starting without a neighbour.
BARRIER_S = 240.0


@pytest.fixture(scope="module")
def lan():
    """Three namespaces a, b, c on one bridge (in a fourth namespace): 192.0.2.1-3/24."""
    with namespaces((*MESH_HOSTS, "s")) as (names, tag):
        switch = names["s"]
        ip("-n", switch, "link", "add", "br0", "type", "bridge")
        ip("-n", switch, "link", "set", "br0", "up")
        for h in MESH_HOSTS:
            ns, dev, port = names[h], f"v{h}{tag}", f"p{h}{tag}"
            ip("link", "add", dev, "netns", ns, "type", "veth", "peer", "name", port, "netns", switch)
            ip("-n", switch, "link", "set", port, "master", "br0")
            ip("-n", switch, "link", "set", port, "up")
            ip("-n", ns, "addr", "add", f"{ADDRESS[h]}/24", "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
            ip("-n", ns, "link", "set", "lo", "up")
        yield names


@pytest.fixture(scope="module")
def swarm_files(tmp_path_factory):
    """The 48-agent swarm's scenario file (one gossip round a step: cheap) and its hosts file."""
    d = tmp_path_factory.mktemp("mesh")
    sc = swarm(SWARM_N, rounds=1)
    (d / "swarm.json").write_text(json.dumps(sc.resolved()), encoding="utf-8")
    entries = [{"name": h, "listen": f"tcp/{ADDRESS[h]}:7447",
                "agents": list(range(k + 1, SWARM_N + 1, len(MESH_HOSTS)))} for k, h in enumerate(MESH_HOSTS)]
    (d / "hosts.toml").write_text(_toml({"hosts": entries}), encoding="utf-8")
    return sc, d / "swarm.json", d / "hosts.toml", {e["name"]: e["agents"] for e in entries}


class _Mesh:
    """The coordinator on host a (found by its address) and the members it asks for."""

    def __init__(self, lan, files, steps: int, out: Path) -> None:
        _, scenario_file, hosts_file, _ = files
        self.members: dict[str, subprocess.Popen[str]] = {}
        self.coordinator = Launched("--scenario", str(scenario_file), "--hosts", str(hosts_file), "--steps", str(steps),
                                    "--barrier-timeout", repr(BARRIER_S), out=out / "a", netns=lan["a"])
        self.lan, self.out = lan, out

    def start(self) -> tuple[str, Path]:
        _, run_id, run_dir = self.coordinator.started()
        for h, cmd in _member_commands(self.coordinator, ["b", "c"]).items():
            self.members[h] = _start_member(cmd, self.out / h, self.lan[h])
        return run_id, run_dir

    def close(self) -> None:
        for p in (self.coordinator.proc, *self.members.values()):
            if p.poll() is None:
                p.kill()
                p.wait()
        for h, p in self.members.items():   # the agents of a killed member, left without a parent
            text = p.stderr.read() if p.stderr and not p.stderr.closed else ""
            for pid in re.findall(r"agent \d+: pid (\d+)", text):
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except ProcessLookupError:
                    pass


#: The complete netns run's steps: the swarm's first plans (where its solves are costliest) and
#: a few steps on; every one of them is compared with the in-process run.
COMPLETE_STEPS = 4


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.netns
def test_three_routers_give_the_in_process_records_of_48_agents(lan, swarm_files, tmp_path):
    """Hosts a, b, c with a router each run the 48-agent swarm to its end, every edge of the
    ring between two hosts (outputs and gossip cross the routers): every host exits 0, the run
    is complete, and its records are the in-process run's for the seed, record for record."""
    sc, where = swarm_files[0], swarm_files[3]
    mesh = _Mesh(lan, swarm_files, COMPLETE_STEPS, tmp_path)
    try:
        _, run_dir = mesh.start()
        status = mesh.coordinator.finish()
        codes = {h: p.wait(timeout=120) for h, p in mesh.members.items()}
    finally:
        mesh.close()
    assert status == 0, mesh.coordinator.text[-4000:]
    assert codes == {"b": 0, "c": 0}
    local = sim.simulate(sc, steps=COMPLETE_STEPS).records
    assert len(local) == SWARM_N * COMPLETE_STEPS
    assert comparable(run_dir) == _comparable(local)
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert summary["hosts"] == where and summary["complete"] and not summary["lost_agents"]


#: The netns run: its steps, and after how many recorded steps host c's router is killed. Once
#: the agents are past their first solves a step of all 48 takes a fraction of a second, and
#: agents run ahead of the recorder's last complete step (each at most one step ahead of its
#: neighbours, so across the ring by more): the run is long enough that none is near its end yet.
MESH_STEPS, KILL_AFTER = 10, 2


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.netns
def test_three_routers_run_48_agents_and_the_run_survives_losing_one(lan, swarm_files, tmp_path):
    """Hosts a, b, c with a router each run the 48-agent swarm, every edge of the ring between two
    hosts. Until host c's launcher (its router) is killed, once steps 0 and 1 are recorded, the
    records are the in-process run's, record for record (outputs and gossip crossed the routers).
    Then a and b go on to the end without c's agents, which their neighbours report lost, and the
    run exits 3 (incomplete). The records up to the kill and the survival after it are checked in
    one run: 48 processes start in about 10-30 s on two cores.

    Every survivor finishes every step (its own log says so), and all its records and its end
    event reach the coordinator: a finished agent closes its session only once the recorder has
    confirmed them (docs/design.md D10). Before that, in 2 of 7 runs of this test within the
    suite, one agent of host b lost its last record and its end, and was counted gone."""
    sc, where = swarm_files[0], swarm_files[3]
    mesh = _Mesh(lan, swarm_files, MESH_STEPS, tmp_path)
    try:
        _, run_dir = mesh.start()
        mesh.coordinator.wait_for(rf"dpmtl: {KILL_AFTER}/{MESH_STEPS} steps")
        mesh.members["c"].send_signal(signal.SIGKILL)
        status = mesh.coordinator.finish()
        code_b = mesh.members["b"].wait(timeout=120)
    finally:
        mesh.close()
    assert status == EXIT_INCOMPLETE, mesh.coordinator.text[-4000:]
    assert code_b == 0
    records = read_run(run_dir).records
    # A step's records do not depend on how many steps follow (the run length only ends the loop).
    before = [r for r in records if r.t < KILL_AFTER]
    local = sim.simulate(sc, steps=KILL_AFTER).records
    assert len(before) == len(local) == SWARM_N * KILL_AFTER
    assert _comparable(before) == _comparable(local)
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert summary["hosts"] == where and not summary["complete"]
    assert {lost["agent"] for lost in summary["lost_agents"]} == set(where["c"])
    assert {lost["seen_by"] for lost in summary["lost_agents"]} <= set(where["a"]) | set(where["b"])
    survivors = sorted(where["a"] + where["b"])
    for host in ("a", "b"):
        for i in where[host]:
            log = next((tmp_path / host).glob(f"*/agent-{i}.log")).read_text()
            assert f"agent {i}: finished {MESH_STEPS} steps" in log, log[-2000:]
            assert "did not confirm" not in log, log[-2000:]
    for t in range(MESH_STEPS):
        assert sorted(r.agent for r in records if r.t == t and r.agent in survivors) == survivors, t
    ends = {e.agent for e in read_run(run_dir).events if e.kind == "end"}
    assert set(survivors) <= ends and not set(survivors) & set(summary["recorder"]["agents_gone"]), summary["recorder"]
    assert not [r for r in records if r.t == MESH_STEPS - 1 and r.agent in where["c"]]
    assert not [e for e in read_run(run_dir).events if e.kind == "end" and e.agent in where["c"]]
