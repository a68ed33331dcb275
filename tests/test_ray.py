"""The Ray backend: a private local cluster, listening on loopback only, gives the records of a local run and
resumes after a lost actor; bad or silent addresses fail cleanly, within a deadline, and Ctrl-C works.

Every cluster these tests start listens on 127.0.0.1 only (a test that sees anything else fails).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from planted_stores import episode_records

from libero_ivra.cli import main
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


def _kill_shard_actors() -> list[int]:
    pids = [p for p in _descendants() if _comm(p).startswith("ray::ShardActor")]
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    return pids


def test_a_private_loopback_cluster_gives_the_records_of_a_local_run_and_resumes_a_lost_actor(
        quick_random_reference, tmp_path, capsys, monkeypatch):
    # A cluster the command was not given must not be joined: this address answers nothing.
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")
    out = tmp_path / "ray"
    args = ["run", "--suite", "goal", "--model", str(QUICK_RANDOM), "--tasks", "0", "--trials", "3", "--max-steps",
            "6", "--workers", "1", "--backend", "ray", "--ray-actors", "2", "--out", str(out)]  # quick_random_spec
    real_insert, killed = Store._insert_episode, []

    def insert_then_kill_the_actors(store, run, rec):
        real_insert(store, run, rec)
        if not killed:
            killed.extend(_kill_shard_actors())

    monkeypatch.setattr(Store, "_insert_episode", insert_then_kill_the_actors)
    listeners = Listeners()
    listeners.start()
    try:
        with pytest.raises(SystemExit) as exc:
            main(args)
        err = capsys.readouterr().err.strip()
        monkeypatch.setattr(Store, "_insert_episode", real_insert)
        with Store.open(out / STORE_NAME) as store:
            (run,) = store.run_names()
            stored = len(store.episodes(run))
        assert len(killed) == 2 and exc.value.code == 2 and 1 <= stored < 3
        (line,) = err.splitlines()  # one line on stderr (Ray's own notice of the dead workers goes to stdout)
        # Which shard's episode was committed first is a race: each shard says how many it did not run.
        assert line.startswith("error: Ray actors failed (shard ") and re.search(r"\d+ episodes? not run", line)
        assert line.endswith(f"({stored} episode{'s' if stored > 1 else ''} of run {run} stored; rerunning resumes)")

        main(args)  # the same command resumes with exactly the missing episodes
    finally:
        listeners.stop()
    assert "already stored" in capsys.readouterr().out
    assert episode_records(out, run) == quick_random_reference
    names = {name for name, _ in listeners.seen}
    assert {"gcs_server", "raylet"} <= names and any(n.startswith("ray::") for n in names), listeners.seen
    wide = {key: pid for key, pid in listeners.seen.items() if key[1] not in LOOPBACK}
    assert not wide, f"Ray processes listen beyond the loopback interface: {wide}"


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
