"""Every TCP port erl opens by default listens on loopback: the rerun viewer of ``logger.rerun.spawn=true``
and the local Ray cluster of ``collector=ray``, its actors and the policy weights sent to them included.

The listening sockets are read from ``/proc/net/tcp`` and ``/proc/net/tcp6`` (state ``0A``) and matched,
by socket inode, to the file descriptors of this process and its descendants, so listeners of other
programs on the machine do not count.
"""

from __future__ import annotations

import ipaddress
import os
import signal
import socket
import sys

import pytest
import torch

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads Linux's /proc/net/tcp")

TCP_LISTEN = "0A"  # include/net/tcp_states.h: TCP_LISTEN = 10


def _descendants(root: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])  # field 4, after the (comm)
        except (OSError, IndexError, ValueError):
            continue  # exited meanwhile
        children.setdefault(ppid, []).append(int(entry))
    tree, todo = set(), [root]
    while todo:
        pid = todo.pop()
        tree.add(pid)
        todo += children.get(pid, [])
    return tree


def _socket_owners(pids: set[int]) -> dict[int, int]:
    """socket inode -> pid, over the file descriptors of ``pids``."""
    owners = {}
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                owners[int(target[8:-1])] = pid
    return owners


def _address(hex_addr: str, family: int) -> str:
    raw = bytes.fromhex(hex_addr)
    raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))  # 32-bit words in host (little) order
    return socket.inet_ntop(family, raw)


def listeners(root: int | None = None) -> set[tuple[str, int, int]]:
    """``(address, port, pid)`` of the TCP sockets in LISTEN state held by ``root`` (default: this
    process) and its descendants."""
    owners = _socket_owners(_descendants(os.getpid() if root is None else root))
    found = set()
    for table, family in (("/proc/net/tcp", socket.AF_INET), ("/proc/net/tcp6", socket.AF_INET6)):
        with open(table) as f:
            rows = f.read().splitlines()[1:]
        for row in rows:
            fields = row.split()
            inode = int(fields[9])
            if fields[3] == TCP_LISTEN and inode in owners:
                addr, port = fields[1].split(":")
                found.add((_address(addr, family), int(port, 16), owners[inode]))
    return found


def _is_loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address)
    ip = getattr(ip, "ipv4_mapped", None) or ip  # ::ffff:127.0.0.1, a v4 loopback bind of a dual-stack socket
    return ip.is_loopback


def _unmapped(address: str) -> str:
    ip = ipaddress.ip_address(address)
    return str(getattr(ip, "ipv4_mapped", None) or ip)


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")[:120]
    except OSError:
        return "?"


def _open_to_network(new: set[tuple[str, int, int]]) -> list[str]:
    return sorted(f"{a}:{p} ({_cmdline(pid)})" for a, p, pid in new if not _is_loopback(a))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_listener_reader_sees_loopback_and_every_interface():
    """The reader itself, on two sockets whose addresses are known."""
    with socket.socket() as lo, socket.socket(socket.AF_INET6) as anyv6:
        lo.bind(("127.0.0.1", 0))
        anyv6.bind(("::", 0))
        lo.listen()
        anyv6.listen()
        mine = {(a, p) for a, p, _ in listeners()}
        assert ("127.0.0.1", lo.getsockname()[1]) in mine
        assert ("::", anyv6.getsockname()[1]) in mine
    assert _is_loopback("::ffff:127.0.0.1") and _is_loopback("::1") and not _is_loopback("::")


def test_spawned_rerun_viewer_listens_on_loopback(tmp_path, monkeypatch):
    """``logger.rerun.spawn=true`` with the default ``bind``. No window opens on this machine (no display
    is forced), so the logger starts rerun's gRPC server: the same command line as the viewer's plus
    ``--serve-grpc``; data logged reaches it."""
    from erl.logging import RerunLogger
    from erl.logging.viewer import viewer_command

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    port = _free_port()
    before = listeners()
    logger = RerunLogger(tmp_path, spawn=True, stream=f"rerun+http://127.0.0.1:{port}/proxy")
    try:
        viewer = logger.viewer
        assert viewer is not None and viewer.poll() is None, "the spawned rerun process is not running"
        cmd = list(viewer.args)
        assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and "--serve-grpc" in cmd
        shown = viewer_command("127.0.0.1", port)  # what a machine with a display starts
        assert [c for c in cmd if c != "--serve-grpc"] == [c for c in shown if c != "--expect-data-soon"]
        logger.log_scalar("train/x", 1.0, step=0)
        logger.flush()
        new = listeners() - before
        rerun_pids = _descendants(viewer.pid)  # `rerun` may be a launcher script that starts the binary
        assert any(p == port and pid in rerun_pids for _, p, pid in new), f"nothing listens on {port}: {new}"
        assert not _open_to_network(new), f"listening on a non-loopback address: {_open_to_network(new)}"
    finally:
        logger.close()
        if logger.viewer is not None:  # its own session (it outlives a run): stop the whole group
            os.killpg(logger.viewer.pid, signal.SIGKILL)
            logger.viewer.wait(timeout=10)


def test_rerun_bind_is_checked(tmp_path):
    from erl.logging import RerunLogger
    from erl.logging.viewer import grpc_url, viewer_command

    with pytest.raises(ValueError, match=r"logger.rerun.bind must be an IP address.*'localhost:1'"):
        RerunLogger(tmp_path, spawn=True, bind="localhost:1")
    cmd = viewer_command("0.0.0.0", 9999)
    assert cmd[cmd.index("--bind") + 1] == "0.0.0.0" and cmd[cmd.index("--port") + 1] == "9999"
    assert grpc_url("0.0.0.0", 9999) == "rerun+http://127.0.0.1:9999/proxy"
    assert grpc_url("::1", 9) == "rerun+http://[::1]:9/proxy"


@pytest.mark.long
def test_ray_collector_listens_on_loopback_through_weight_syncs():
    """``collector=ray`` with the default ``bind``, over two iterations (two :func:`sync_weights` with
    different weights, two batches): every TCP socket listening in this process and its descendants that
    was not there before the collector (the GCS, raylet, object manager, runtime-env agent, the Ray
    actors' and the driver's core-worker servers, and whatever the weight sync opens) is on loopback."""
    pytest.importorskip("ray", reason="collector=ray needs Ray (pip install 'erl[ray]'; the test extra has it)")
    import ray

    from erl.collect.collection import ShardFactory, close_collector, make_collector, sync_weights
    from erl.nets.policy import WeightSampler, make_policy
    from mp.bmp import BMP
    from tasks.via_point import ViaPointEnv

    if ray.is_initialized():
        pytest.skip("an earlier test left a Ray runtime in this process")
    torch.manual_seed(0)
    mp = BMP(num_dof=2, duration=2.0, num_basis=4)
    sampler = WeightSampler(make_policy(3, mp.num_params))
    shards = [ShardFactory(ViaPointEnv, mp, 2 * w, 2, 4, None) for w in range(2)]
    before = listeners()
    collector = None
    try:
        collector = make_collector("ray", sampler, shards=shards)
        batches = iter(collector)
        for _ in range(2):
            sync_weights(collector, sampler)
            next(batches)  # the actors have applied the weights and collected
            with torch.no_grad():  # the next sync sends other weights, as after an update
                for p in sampler.parameters():
                    p.add_(0.01)
        up = listeners() - before
        actors = {ray.get(a.__ray_call__.remote(lambda self: os.getpid())) for a in collector.remote_collectors}
        assert actors <= {pid for _, _, pid in up}, f"the Ray actors {actors} are not seen listening: {up}"
        assert len({pid for _, _, pid in up}) >= 4, f"fewer Ray processes listening than expected: {up}"
        exposed = _open_to_network(up)
        assert not exposed, f"{len(exposed)} of {len(up)} listeners on a non-loopback address: {exposed}"
    finally:
        if collector is not None:
            close_collector(collector)
        elif ray.is_initialized():
            ray.shutdown()


def test_ray_bind_is_checked():
    pytest.importorskip("ray")
    from erl.collect.collection import ShardFactory, make_collector
    from erl.nets.policy import WeightSampler, make_policy
    from mp.bmp import BMP
    from tasks.via_point import ViaPointEnv

    mp = BMP(num_dof=2, duration=2.0, num_basis=4)
    shards = [ShardFactory(ViaPointEnv, mp, 0, 2, 2, None)]
    with pytest.raises(ValueError, match=r"collector.bind must be 127.0.0.1 .* or 0.0.0.0 .*got '10.0.0.1'"):
        make_collector("ray", WeightSampler(make_policy(3, mp.num_params)), shards=shards, bind="10.0.0.1")


def test_bind_keys_default_to_loopback_and_are_range_checked():
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    import erl.run.config as config

    conf = str(Path(__file__).resolve().parents[2] / "conf")
    with initialize_config_dir(version_base="1.3", config_dir=conf):
        cfg = compose("config", overrides=["collector=ray", "logger=[csv,rerun]"])
        assert cfg.collector.bind == "127.0.0.1" and cfg.logger.rerun.bind == "127.0.0.1"
        config.validate(cfg)
        for override, key in (("collector.bind=10.0.0.1", "collector.bind"),
                              ("logger.rerun.bind=localhost", "logger.rerun.bind")):
            bad = compose("config", overrides=["collector=ray", "logger=[csv,rerun]", override])
            with pytest.raises(ValueError, match=f"config key '{key}' must be"):
                config.validate(bad)
        config.validate(compose("config", overrides=["collector=ray", "collector.bind=0.0.0.0", "logger=[csv,rerun]",
                                                     "logger.rerun.bind=::"]))
