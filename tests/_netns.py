"""Several machines on one: network namespaces, and node processes started by hand.

Shared by ``tests/test_deployment.py`` (agents in namespaces reach the plant only through the
router), ``tests/test_hosts_netns.py`` and ``benchmarks/netns_hosts.py`` (``rdlmpc run --hosts`` over a veth
pair), ``benchmarks/netns_split.py`` (the CPU each host of such a split needs) and
``benchmarks/netns_routers.py`` (one router against a router per machine). No pytest here: the tests turn
:func:`unavailable` into a skip, the benchmarks into a one-line exit.

* :func:`network_namespaces`: a bridge in the root namespace on a free ``10.213.N.0/24`` (its
  ``.1`` is the router's address), and namespaces each with a veth on the bridge (``.10``,
  ``.11``, ...), nothing but the bridge's subnet routed inside; everything removed at the end,
  whatever happened, and checked gone.
* :class:`Procs` and :func:`start_router`: ``rdlmpc`` processes, each logging to its own file,
  optionally inside a namespace (``prefix=("ip", "netns", "exec", ns)``).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rdlmpc.protocol.zenohcfg import free_port

ROOT = Path(__file__).resolve().parent.parent
IP_TIMEOUT_S = 20  # one `ip` call; they take milliseconds, a hang would be a stuck kernel or netlink
SUBNET_PREFIX = "10.213"
ROUTER_WAIT_S = 30


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=IP_TIMEOUT_S, check=check)


def unavailable(tag: str) -> str | None:
    """Why network namespaces cannot be made here (``None``: they can; a probe one is made and removed)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "`ip` (iproute2) not available"
    probe = f"rdl{tag}probe"
    p = ip("netns", "add", probe, check=False)
    if p.returncode != 0:
        return f"`ip netns add` not permitted here: {p.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


def free_subnet() -> str | None:
    """A 10.213.N.0/24 that no address or route on this machine uses: '10.213.N' (``None``: none free)."""
    used = ip("-4", "addr").stdout + ip("-4", "route").stdout
    for n in range(10, 250):
        if f"{SUBNET_PREFIX}.{n}." not in used:
            return f"{SUBNET_PREFIX}.{n}"
    return None


def tag_and_subnet() -> tuple[str, str]:
    """A tag for this process's namespaces and a free subnet for them, or the test skipped with the one-line
    reason (not root, no ``ip``, no free subnet)."""
    import pytest

    tag = f"{os.getpid() % 100000}"
    reason = unavailable(tag)
    if reason is not None:
        pytest.skip(reason)
    net = free_subnet()
    if net is None:
        pytest.skip("no free 10.213.N.0/24 subnet")
    return tag, net


@contextmanager
def network_namespaces(tag: str, count: int, net: str) -> Iterator[tuple[str, list[str]]]:
    """A bridge ``rdb<tag>`` on ``<net>.1/24`` and ``count`` namespaces ``rdl<tag>a<i>`` with a veth on it.

    Yields (the bridge's address, [namespace names]). Every namespace, veth and the bridge are
    removed at the end; a namespace or link still there afterwards raises ``RuntimeError``.
    """
    bridge = f"rdb{tag}"
    names = [f"rdl{tag}a{i}" for i in range(count)]
    made_ns: list[str] = []
    made_links: list[str] = []
    try:
        ip("link", "add", bridge, "type", "bridge")
        made_links.append(bridge)
        ip("addr", "add", f"{net}.1/24", "dev", bridge)
        ip("link", "set", bridge, "up")
        for i, ns in enumerate(names):
            ip("netns", "add", ns)
            made_ns.append(ns)
            host, inner = f"rdh{tag}{i}", f"rdn{tag}{i}"
            ip("link", "add", host, "type", "veth", "peer", "name", inner)
            made_links.append(host)
            ip("link", "set", inner, "netns", ns)
            ip("link", "set", host, "master", bridge)
            ip("link", "set", host, "up")
            ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
            ip("netns", "exec", ns, "ip", "addr", "add", f"{net}.{10 + i}/24", "dev", inner)
            ip("netns", "exec", ns, "ip", "link", "set", inner, "up")
            # Inside: only the namespace's own link, no default route (nothing else is reachable).
            routes = ip("netns", "exec", ns, "ip", "-4", "route").stdout
            if "default" in routes:
                raise RuntimeError(f"namespace {ns} has a default route: {routes}")
        yield f"{net}.1", names
    finally:
        for ns in made_ns:
            # Processes still inside (there should be none: the caller stopped them) would keep it alive.
            for pid in ip("netns", "pids", ns, check=False).stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            ip("netns", "del", ns, check=False)  # deletes its veth end, hence the pair
        for link in reversed(made_links):
            ip("link", "del", link, check=False)  # already gone for the veths: ignore the error
        left_ns = [ns for ns in names if ns in ip("netns", "list").stdout.split()]
        links = ip("-o", "link").stdout
        left_links = [link for link in made_links if f" {link}:" in links or f" {link}@" in links]
        if left_ns or left_links:
            raise RuntimeError(f"left behind: namespaces {left_ns}, links {left_links}")


class Procs:
    """``rdlmpc`` processes, each logging to ``<dir>/<name>.log``; stopped (and printed) at close."""

    def __init__(self, log_dir: Path, print_logs: bool = True) -> None:
        self.dir = log_dir
        self.print_logs = print_logs
        self.p: dict[str, subprocess.Popen] = {}

    def start(
        self, name: str, *args: str, prefix: tuple[str, ...] = (), env: dict[str, str] | None = None
    ) -> subprocess.Popen:
        log = open(self.dir / f"{name}.log", "w")
        self.p[name] = subprocess.Popen(
            [*prefix, sys.executable, "-m", "rdlmpc.launch.cli", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            env=env,
        )
        log.close()
        return self.p[name]

    def log(self, name: str) -> str:
        f = self.dir / f"{name}.log"
        return f.read_text() if f.exists() else ""

    def wait_line(self, name: str, text: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            out = self.log(name)
            for line in out.splitlines():
                if text in line:
                    return line
            if self.p[name].poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{name}: no line with {text!r} within {timeout:g}s (exit {self.p[name].poll()})")

    def close(self) -> None:
        for p in self.p.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.p.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        if self.print_logs:
            for name in self.p:
                print(f"--- {name}.log\n{self.log(name)[-3000:]}")


def start_router(procs: Procs, conf: Path, host: str = "127.0.0.1") -> str:
    """``rdlmpc router --host host`` on a free port with ``conf``; its endpoint once it listens."""
    port = free_port(host)
    procs.start("router", "router", "--host", host, "--port", str(port), "--zenoh-config", str(conf))
    line = procs.wait_line("router", "router listening on", timeout=ROUTER_WAIT_S)
    endpoint = line.split()[-1]
    if endpoint != f"tcp/{host}:{port}":
        raise AssertionError(f"router listens on {endpoint}, not tcp/{host}:{port}")
    return endpoint


@contextmanager
def veth_pair(tag: str, net: str) -> Iterator[tuple[list[str], list[str]]]:
    """Two namespaces ``rdl<tag>A`` and ``rdl<tag>B`` joined by one veth pair, ``<net>.1`` and ``<net>.2``: two
    machines on one cable, nothing else reachable from either. Yields ([names], [addresses]); both removed at the
    end (their veth ends with them), checked gone."""
    names, addresses = [f"rdl{tag}A", f"rdl{tag}B"], [f"{net}.1", f"{net}.2"]
    made: list[str] = []
    try:
        for ns in names:
            ip("netns", "add", ns)
            made.append(ns)
        ip(
            "link",
            "add",
            f"rdv{tag}a",
            "netns",
            names[0],
            "type",
            "veth",
            "peer",
            "name",
            f"rdv{tag}b",
            "netns",
            names[1],
        )
        for ns, addr, dev in zip(names, addresses, (f"rdv{tag}a", f"rdv{tag}b")):
            ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
            ip("netns", "exec", ns, "ip", "addr", "add", f"{addr}/24", "dev", dev)
            ip("netns", "exec", ns, "ip", "link", "set", dev, "up")
        yield names, addresses
    finally:
        for ns in made:
            for pid in ip("netns", "pids", ns, check=False).stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            ip("netns", "del", ns, check=False)
        left = [ns for ns in names if ns in ip("netns", "list").stdout.split()]
        if left:
            raise RuntimeError(f"left behind: namespaces {left}")
