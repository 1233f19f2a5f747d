"""Hosts for the tests that need more than one: Linux network namespaces joined by veth pairs
(root and iproute2; a test that cannot have them says so, :func:`_require.unavailable`), and
the stopping of the processes a test started on them."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import uuid

from _require import unavailable

__all__ = ["namespaces", "stop"]


def _sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=20)


@contextlib.contextmanager
def namespaces(hosts: list[str], links: list[tuple[str, str, str, str]]):
    """A namespace per host (loopback up) and, per link ``(a, b, address_a, address_b)``
    (addresses with their prefix, e.g. ``10.200.1.2/24``), a veth pair between them. Yields
    ``(ns, ifaces)``: host → namespace name, ``(a, b)`` → the interface on ``a``'s side (to
    cut the link: ``ip -n ns[a] link set ifaces[a, b] down``). Everything is deleted after."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        unavailable("network namespaces need root and iproute2 (`ip`)")
    tag = uuid.uuid4().hex[:6]
    ns = {h: f"tmpc{tag}{i}" for i, h in enumerate(hosts)}
    made, ifaces = [], {}
    try:
        for name in ns.values():
            try:
                _sh("ip", "netns", "add", name)
            except subprocess.CalledProcessError as e:
                unavailable(f"cannot create network namespaces: {e.stderr.decode().strip()}")
            made.append(name)
            _sh("ip", "-n", name, "link", "set", "lo", "up")
        for i, (a, b, addr_a, addr_b) in enumerate(links):
            ia, ib = f"v{tag}{i}a", f"v{tag}{i}b"
            _sh("ip", "link", "add", ia, "netns", ns[a], "type", "veth", "peer", ib, "netns",
                ns[b])  # fmt: skip
            _sh("ip", "-n", ns[a], "addr", "add", addr_a, "dev", ia)
            _sh("ip", "-n", ns[b], "addr", "add", addr_b, "dev", ib)
            _sh("ip", "-n", ns[a], "link", "set", ia, "up")
            _sh("ip", "-n", ns[b], "link", "set", ib, "up")
            ifaces[a, b] = ia
        yield ns, ifaces
    finally:
        for name in made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=20)


def stop(proc: subprocess.Popen, timeout_s: float = 20.0) -> int | None:
    """SIGTERM (a service finishes its files), SIGKILL after ``timeout_s``; its exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode
