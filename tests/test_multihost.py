"""Multi-host: router and recorder on one host, the agents split over two others (DESIGN §8).

The hosts are network namespaces joined by veth pairs (TEST-NET addresses, only inside the
namespaces this test makes and removes). The launcher runs on host R with ``--spawn none``; the
agents run on hosts A and B with the commands a user would type there. The records must equal
the in-process run's, record for record.
"""

from __future__ import annotations

import os
import queue
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from agents import runlog
from dpmtl_core import scenario, sim

ROOT = Path(__file__).resolve().parent.parent
STEPS = 15


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def hosts():
    """Three namespaces: R (192.0.2.1 towards A, 198.51.100.1 towards B), A and B."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2 (`ip`)")
    tag = str(os.getpid())[-6:]
    names = {h: f"dpmtl{h}{tag}" for h in "RAB"}
    made = []
    try:
        for n in names.values():
            _ip("netns", "add", n)
            made.append(n)
    except subprocess.CalledProcessError as exc:
        for n in made:
            subprocess.run(["ip", "netns", "del", n], capture_output=True)
        pytest.skip(f"cannot create network namespaces here: {exc.stderr.strip()}")
    try:
        r, a, b = names["R"], names["A"], names["B"]
        _ip("link", "add", f"vRA{tag}", "netns", r, "type", "veth", "peer", "name", f"vA{tag}", "netns", a)
        _ip("link", "add", f"vRB{tag}", "netns", r, "type", "veth", "peer", "name", f"vB{tag}", "netns", b)
        _ip("-n", r, "addr", "add", "192.0.2.1/24", "dev", f"vRA{tag}")
        _ip("-n", a, "addr", "add", "192.0.2.2/24", "dev", f"vA{tag}")
        _ip("-n", r, "addr", "add", "198.51.100.1/24", "dev", f"vRB{tag}")
        _ip("-n", b, "addr", "add", "198.51.100.2/24", "dev", f"vB{tag}")
        for ns, dev in ((r, f"vRA{tag}"), (r, f"vRB{tag}"), (a, f"vA{tag}"), (b, f"vB{tag}")):
            _ip("-n", ns, "link", "set", dev, "up")
        for ns in names.values():
            _ip("-n", ns, "link", "set", "lo", "up")
        yield names
    finally:
        for n in made:
            subprocess.run(["ip", "netns", "del", n], capture_output=True)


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
                ["ip", "netns", "exec", hosts[host], sys.executable, "-m", "agents", "--id", str(agent),
                 "--scenario", "case_study", "--run-id", run_id, "--connect", f"tcp/{router}:{port}",
                 "--steps", str(STEPS), "--seed", "2210"],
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
