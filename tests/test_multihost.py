"""Multi-host: router and recorder on one host, the agents split over two others (docs/design.md §8).

The hosts are network namespaces joined by veth pairs (TEST-NET addresses, only inside the
namespaces this test makes and removes). The launcher runs on host R with ``--spawn none``; the
agents run on hosts A and B with the commands a user would type there. The records must equal
the in-process run's, record for record. Free-running (``--clock wall``), the agents run the
commands the launcher prints for them, and meet their specifications and their deadlines.
"""

from __future__ import annotations

import json
import queue
import re
import shlex
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from agents import runlog
from agents.launcher import agent_command
from dpmtl_core import scenario, sim
from dpmtl_core.freerun import DEADLINE
from tests.support import ip, namespaces

ROOT = Path(__file__).resolve().parent.parent
STEPS = 15
#: The free-running run: steps, period (generous: a healthy agent meets the 0.8-period deadline
#: on a loaded 2-core machine) and how long after printing the agents' commands step 0 is due.
FREE_STEPS, FREE_PERIOD_S, FREE_START_IN_S = 16, 1.0, 10.0
#: Hosts of the agents and the router's address as seen from each.
PLACES = ((1, "A", "192.0.2.1"), (2, "A", "192.0.2.1"), (3, "B", "198.51.100.1"), (4, "B", "198.51.100.1"))


@pytest.fixture
def hosts():
    """Three namespaces: R (192.0.2.1 towards A, 198.51.100.1 towards B), A and B."""
    with namespaces("RAB") as (names, tag):
        r, a, b = names["R"], names["A"], names["B"]
        ip("link", "add", f"vRA{tag}", "netns", r, "type", "veth", "peer", "name", f"vA{tag}", "netns", a)
        ip("link", "add", f"vRB{tag}", "netns", r, "type", "veth", "peer", "name", f"vB{tag}", "netns", b)
        ip("-n", r, "addr", "add", "192.0.2.1/24", "dev", f"vRA{tag}")
        ip("-n", a, "addr", "add", "192.0.2.2/24", "dev", f"vA{tag}")
        ip("-n", r, "addr", "add", "198.51.100.1/24", "dev", f"vRB{tag}")
        ip("-n", b, "addr", "add", "198.51.100.2/24", "dev", f"vB{tag}")
        for ns, dev in ((r, f"vRA{tag}"), (r, f"vRB{tag}"), (a, f"vA{tag}"), (b, f"vB{tag}")):
            ip("-n", ns, "link", "set", dev, "up")
        for ns in names.values():
            ip("-n", ns, "link", "set", "lo", "up")
        yield names


def _lines(stream, out: queue.Queue) -> None:
    for line in stream:
        out.put(line)
    out.put(None)


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.netns
def test_agents_on_two_hosts_match_the_in_process_run(hosts, tmp_path):
    port = 7447
    launcher = subprocess.Popen(
        ["ip", "netns", "exec", hosts["R"], sys.executable, "launch.py", "--steps", str(STEPS),
         "--listen", f"tcp/0.0.0.0:{port}", "--spawn", "none", "--out", str(tmp_path)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    agents: list[subprocess.Popen] = []
    try:
        err: queue.Queue = queue.Queue()
        threading.Thread(target=_lines, args=(launcher.stderr, err), daemon=True).start()
        run_id = run_dir = None
        while run_id is None:
            line = err.get(timeout=60)
            assert line is not None, "the launcher ended before it started recording"
            m = re.search(r"run (\S+): recording into (.+?)/?$", line.rstrip())
            if m:
                run_id, run_dir = m.group(1), Path(m.group(2))
        for agent, host, router in ((1, "A", "192.0.2.1"), (2, "A", "192.0.2.1"),
                                    (3, "B", "198.51.100.1"), (4, "B", "198.51.100.1")):
            agents.append(subprocess.Popen(
                ["ip", "netns", "exec", hosts[host]]
                + agent_command(agent, "case_study", run_id, f"tcp/{router}:{port}", STEPS, 2210),
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
        out, _ = launcher.communicate(timeout=600)
        for p in agents:
            assert p.wait(timeout=60) == 0, p.stderr.read()
        assert launcher.returncode == 0, out
    finally:
        for p in [launcher, *agents]:
            if p.poll() is None:
                p.kill()
                p.wait()

    log = runlog.read_run(run_dir)
    assert not log.truncated
    zenoh = sorted((r.comparable() for r in log.records), key=lambda r: (r["t"], r["agent"]))
    local = [r.comparable() for r in sim.simulate(scenario.load("case_study"), steps=STEPS).records]
    assert len(zenoh) == 4 * STEPS
    assert zenoh == local


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.netns
def test_free_running_agents_on_two_hosts_meet_their_tasks(hosts, tmp_path):
    """``launch.py --clock wall --spawn none`` on host R prints each agent's command (with the run's
    ``--start-at`` and a plant file relative to the agent's working directory); run on hosts A
    and B, the agents tick on the wall clock, every step has every agent's record, the
    specifications hold and no agent misses a deadline (after step 0: see below)."""
    port = 7447
    out = tmp_path / "runs"
    with open(tmp_path / "launcher.out", "w") as stdout:
        launcher = subprocess.Popen(
            ["ip", "netns", "exec", hosts["R"], sys.executable, "launch.py", "--clock", "wall",
             "--period", repr(FREE_PERIOD_S), "--steps", str(FREE_STEPS), "--spawn", "none",
             "--listen", f"tcp/0.0.0.0:{port}", "--start-in", repr(FREE_START_IN_S), "--out", str(out)],
            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=stdout, stderr=subprocess.PIPE, text=True)
    agents: dict[int, subprocess.Popen] = {}
    stderr: list[str] = []
    try:
        err: queue.Queue = queue.Queue()
        threading.Thread(target=_lines, args=(launcher.stderr, err), daemon=True).start()
        run_dir, commands = None, {}
        while run_dir is None or len(commands) < len(PLACES):
            line = err.get(timeout=60)
            assert line is not None, "the launcher ended before printing the agents' commands:\n" + "".join(stderr)
            stderr.append(line)
            if m := re.search(r"run (\S+): recording into (.+?)/?$", line.rstrip()):
                run_dir = Path(m.group(2))
            elif m := re.search(r"\s\s+agent (\d+): (.+)$", line.rstrip()):  # not "agent i: connected"
                commands[int(m.group(1))] = shlex.split(m.group(2))
        for agent, host, router in PLACES:
            cmd = commands[agent]
            assert cmd[:3] == ["python", "-m", "agents"] and "--start-at" in cmd, cmd
            assert not Path(cmd[cmd.index("--plant") + 1]).is_absolute(), cmd
            cmd[0] = sys.executable
            cmd[cmd.index("--connect") + 1] = f"tcp/{router}:{port}"
            with open(tmp_path / f"agent-{agent}.log", "w") as agent_log:
                # cwd: the agent's own directory on its host, where its relative plant file goes
                agents[agent] = subprocess.Popen(["ip", "netns", "exec", hosts[host], *cmd], cwd=tmp_path,
                                                 stdin=subprocess.DEVNULL, stdout=agent_log, stderr=subprocess.STDOUT)
        status = launcher.wait(timeout=FREE_START_IN_S + FREE_STEPS * FREE_PERIOD_S + 300)
        codes = {i: p.wait(timeout=60) for i, p in agents.items()}
    finally:
        for p in [launcher, *agents.values()]:
            if p.poll() is None:
                p.kill()
                p.wait()
    while (line := err.get(timeout=5)) is not None:
        stderr.append(line)
    logs = "\n".join(f"--- agent {i}\n{(tmp_path / f'agent-{i}.log').read_text()[-2000:]}" for i in agents)
    assert status == 0, "".join(stderr) + (tmp_path / "launcher.out").read_text() + logs
    assert codes == {1: 0, 2: 0, 3: 0, 4: 0}, logs

    summary = json.loads((run_dir / runlog.SUMMARY_FILE).read_text())
    a = summary["async"]
    figures = (f"deadline misses {a['deadline_misses']}, not run {a['not_run']}, data age (periods) "
               f"{a['data_age_periods']}, exchanges {a['exchanges']}, lost {a['lost']}; solve_ms {summary['solve_ms']}")
    log = runlog.read_run(run_dir)
    figures += "; step 0 solve_ms " + str({r.agent: r.solve_ms and round(r.solve_ms) for r in log.records if r.t == 0})
    print(figures)
    assert a["clock"] == "wall" and a["period_s"] == FREE_PERIOD_S
    assert summary["steps"] == FREE_STEPS and summary["complete"], figures
    assert all(v["satisfied"] for v in summary["agent_spec"].values()), summary["agent_spec"]
    assert summary["system_spec"]["satisfied"], summary["system_spec"]
    # No deadline is missed, except perhaps step 0's: all four agents solve their first (cold)
    # MILP (the run's hardest, ~100-150 ms alone) at the same instant T0 on two cores. Measured
    # in four runs on a loaded 2-core machine: step 0's solve took 300-790 ms against the 800 ms
    # deadline (0.8 of the period), and one agent missed it once; later steps took at most
    # ~200 ms (median 15 ms). So a miss is allowed at step 0 only, once per agent.
    assert len(log.records) == len(PLACES) * FREE_STEPS
    late = [(r.t, r.agent, r.fallback) for r in log.records if r.milp_status == "missed"]
    assert all(t == 0 and fallback == DEADLINE for t, _, fallback in late), (late, figures)
    assert all(0 <= v <= 1 for v in a["deadline_misses"].values()), figures
    assert a["not_run"] == {"1": 0, "2": 0, "3": 0, "4": 0}, figures
    assert a["lost"] == [] and a["rejoined"] == [], figures
    for agent, _, _ in PLACES:  # each host kept its agent's plant, after the last step
        plant = json.loads((tmp_path / commands[agent][commands[agent].index("--plant") + 1]).read_text())
        assert plant["t"] == FREE_STEPS, plant
