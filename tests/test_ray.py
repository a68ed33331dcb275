"""The Ray backend: actors pull keys from the driver's queue and absorb lost actors and nodes, giving the
records of a local run; bad or silent addresses fail cleanly, within a deadline, and Ctrl-C works.

Two kinds of cluster: a private one that the command starts itself, and one multi-node cluster
(``ray.cluster_utils.Cluster``: a head without CPUs and two worker nodes of one CPU each, each its
own raylet), shared by the tests of this module and joined with ``--ray-address``. Every process of
both listens on 127.0.0.1 only (a test that sees anything else fails).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from frame_blocks import left_in_dev_shm, mapped_frame_blocks
from planted_stores import episode_records, stored_episode_count

from libero_ivra.cli import main
from libero_ivra.policies.plumbing import SLOWDOWN_ENV
from libero_ivra.run.ray_backend import LOOPBACK_ENV
from libero_ivra.store import STORE_NAME, Store

QUICK_RANDOM = Path(__file__).parent / "fixtures" / "quick-random.toml"  # 96 px, 2 settle steps


# -- what the processes of this test listen on (Linux /proc) ------------------------------------


def _descendants() -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    found, todo = [], list(children.get(os.getpid(), []))
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += children.get(pid, [])
    return found


def _listening_sockets() -> dict[int, str]:
    """Socket inode -> local address of every listening TCP socket (IPv4 and IPv6)."""
    found = {}
    for table, family in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != "0A":  # TCP_LISTEN
                continue
            raw = bytes.fromhex(fields[1].split(":")[0])
            raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))  # each 32-bit word is host order
            found[int(fields[9])] = socket.inet_ntop(family, raw)
    return found


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
            if link.startswith("socket:["):
                inodes.add(int(link[8:-1]))
    except OSError:  # the process ended, or an fd closed, while we looked
        pass
    return inodes


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


class Listeners(threading.Thread):
    """Samples, until stopped, the addresses that this process's descendants listen on."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.seen: dict[tuple[str, str], int] = {}  # (process name, address) -> pid
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.is_set():
            listening = _listening_sockets()
            for pid in _descendants():
                for inode in _socket_inodes(pid) & listening.keys():
                    self.seen[(_comm(pid), listening[inode])] = pid
            time.sleep(0.2)

    def stop(self) -> None:
        self._stop_event.set()
        self.join()


LOOPBACK = {"127.0.0.1", "::1", "::ffff:127.0.0.1"}


def _kill_actors(blocks: dict[str, bool]) -> list[int]:
    """SIGKILL the actors (Ray kills their simulator workers with them); ``blocks`` gets their frame blocks."""
    pids = [p for p in _descendants() if _comm(p).startswith("ray::PullActor")]
    for pid in pids:
        blocks.update(mapped_frame_blocks(pid))
        os.kill(pid, signal.SIGKILL)
    return pids


def _assert_loopback_only(listeners: Listeners) -> None:
    names = {name for name, _ in listeners.seen}
    assert {"gcs_server", "raylet"} <= names and any(n.startswith("ray::") for n in names), listeners.seen
    wide = {key: pid for key, pid in listeners.seen.items() if key[1] not in LOOPBACK}
    assert not wide, f"Ray processes listen beyond the loopback interface: {wide}"


def test_a_private_loopback_cluster_absorbs_lost_actors_and_gives_the_records_of_a_local_run(
        quick_random_reference, tmp_path, capsys, monkeypatch):
    # A cluster the command was not given must not be joined: this address answers nothing.
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")
    out = tmp_path / "ray"
    args = ["run", "--suite", "goal", "--model", str(QUICK_RANDOM), "--tasks", "0", "--trials", "3", "--max-steps",
            "6", "--workers", "1", "--backend", "ray", "--ray-actors", "2", "--out", str(out)]  # quick_random_spec
    real_insert, killed, blocks = Store._insert_episode, [], {}

    def insert_then_kill_the_actors(store, run, rec):
        real_insert(store, run, rec)
        if not killed:
            killed.extend(_kill_actors(blocks))

    monkeypatch.setattr(Store, "_insert_episode", insert_then_kill_the_actors)
    listeners = Listeners()
    listeners.start()
    try:
        main(args)  # both actors die after the first episode: their keys run on the replacements
    finally:
        listeners.stop()
    assert len(killed) == 2
    assert len(blocks) == 2 and not any(blocks.values()), f"frame blocks still named when their actors died: {blocks}"
    assert left_in_dev_shm(blocks) == []  # nothing left behind by the lost actors and their workers
    with Store.open(out / STORE_NAME) as store:
        (run,) = store.run_names()
    assert episode_records(out, run) == quick_random_reference  # nothing missing, nothing twice
    _assert_loopback_only(listeners)


# -- a multi-node cluster on this host, shared by the tests below -------------------------------

SLOWDOWN = 5  # the slow node's plumbing policies run this many times slower


@pytest.fixture(scope="module")
def nodes():
    """A head (no CPUs: it runs no actor) and two worker nodes, the second slowed; all on 127.0.0.1.

    Yields ``(cluster, fast node, slow node, listeners)``; everything it started is stopped after.
    """
    os.environ[LOOPBACK_ENV] = "0"  # this process's Ray (the cluster's nodes) binds to 127.0.0.1
    from ray.cluster_utils import Cluster

    listeners = Listeners()
    listeners.start()
    cluster = Cluster(initialize_head=True,
                      head_node_args={"num_cpus": 0, "include_dashboard": False, "dashboard_host": "127.0.0.1"})
    try:
        fast = cluster.add_node(num_cpus=1)
        slow = cluster.add_node(num_cpus=1, env_vars={SLOWDOWN_ENV: str(SLOWDOWN)})
        cluster.wait_for_nodes()
        yield cluster, fast, slow, listeners
    finally:
        cluster.shutdown()
        listeners.stop()
        os.environ.pop(LOOPBACK_ENV, None)


def _node_counts(out: Path) -> dict[str, int]:
    with Store.open(out / STORE_NAME) as store:
        (run,) = store.run_names()
        return dict(Counter(n.node_id for n in store.episode_nodes(run).values()))


def test_a_slow_node_takes_fewer_keys_and_the_summary_counts_episodes_per_node(nodes, tmp_path, capsys):
    cluster, fast, slow, _ = nodes
    out = tmp_path / "slow"
    trials = 10
    main(["run", "--suite", "goal", "--model", str(QUICK_RANDOM), "--tasks", "0", "--trials", str(trials),
          "--max-steps", "10", "--workers", "1", "--backend", "ray", "--ray-actors", "2",
          "--ray-address", cluster.address, "--out", str(out)])
    counts = _node_counts(out)
    # Pulled keys: the node 5x slower runs about a sixth (1.7 of 10); static shards gave each node 5.
    assert set(counts) == {fast.node_id, slow.node_id} and sum(counts.values()) == trials, counts
    assert counts[fast.node_id] >= 7, counts
    shown = capsys.readouterr().out
    assert "episodes per Ray node" in shown and fast.node_id in shown and slow.node_id in shown
    main(["results", str(out), "--json"])
    (summary,) = json.loads(capsys.readouterr().out)
    assert {n["node_id"]: n["episodes"] for n in summary["nodes"]} == counts


def test_a_node_removed_mid_run_costs_only_its_keys_in_flight_when_joining_a_loopback_cluster_without_a_variable(
        nodes, quick_random_reference, tmp_path):
    cluster, fast, slow, listeners = nodes
    out = tmp_path / "removed"
    env = {k: v for k, v in os.environ.items() if k != LOOPBACK_ENV}  # a user's shell: no variable set by hand
    proc = subprocess.Popen(
        [sys.executable, "-m", "libero_ivra.cli", "run", "--suite", "goal", "--model", str(QUICK_RANDOM), "--tasks",
         "0", "--trials", "3", "--max-steps", "6", "--workers", "1", "--backend", "ray", "--ray-actors", "2",
         "--ray-address", cluster.address, "--out", str(out)],  # quick_random_spec
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while not stored_episode_count(out / STORE_NAME) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()
        cluster.remove_node(slow)  # its raylet and its actor, with the key it holds
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, stderr
    with Store.open(out / STORE_NAME) as store:
        (run,) = store.run_names()
    assert episode_records(out, run) == quick_random_reference  # nothing missing, nothing twice
    assert fast.node_id in _node_counts(out) and "episodes per Ray node" in stdout
    _assert_loopback_only(listeners)


@pytest.mark.parametrize("address, message", [
    ("127.0.0.1:1", "cannot reach the Ray cluster at 127.0.0.1:1"),
    ("ray://127.0.0.1:1", "cannot reach the Ray cluster"),
    ("not-an-address", "Ray address must be host:port"),
])
def test_unreachable_ray_address_is_one_line_and_exit_2(address, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1", "--out", str(tmp_path),
              "--backend", "ray", "--ray-address", address])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / STORE_NAME).exists()


def test_ray_options_need_the_ray_backend(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--suite", "goal", "--model", "zero", "--out", str(tmp_path), "--ray-address", "127.0.0.1:1"])
    assert exc.value.code == 2
    assert "need --backend ray" in capsys.readouterr().err


_JOIN = """
import sys
import libero_ivra.run.ray_backend as ray_backend
ray_backend.CONNECT_DEADLINE_S = float(sys.argv[1])
from libero_ivra.cli import main
main(["run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1", "--out", sys.argv[3],
      "--backend", "ray", "--ray-address", sys.argv[2]])
"""


@pytest.fixture
def silent_address():
    """A loopback port that accepts TCP connections and never answers (a hung cluster head)."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(16)
    accepted = []

    def accept() -> None:
        while True:
            try:
                accepted.append(server.accept()[0])
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    yield f"127.0.0.1:{server.getsockname()[1]}"
    server.close()
    for conn in accepted:
        conn.close()


@pytest.mark.parametrize("deadline_s, interrupt_after_s, code, message", [
    (3, None, 2, "error: cannot connect to the Ray cluster at {address}: no answer within 3 s"),
    (120, 3, 130, "interrupted: nothing stored"),
])
def test_joining_a_silent_cluster_has_a_deadline_and_ctrl_c_works(silent_address, tmp_path, deadline_s,
                                                                  interrupt_after_s, code, message):
    proc = subprocess.Popen([sys.executable, "-c", _JOIN, str(deadline_s), silent_address, str(tmp_path / "out")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    if interrupt_after_s is not None:
        time.sleep(interrupt_after_s)
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C in a terminal
    try:
        _, err = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        pytest.fail("the command still waited on the silent cluster after 90 s")
    assert proc.returncode == code and err.strip() == message.format(address=silent_address), err
