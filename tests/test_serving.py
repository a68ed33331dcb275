"""Policies over the network, without a simulator: openpi's codec and protocol, the real openpi
client 0.1.2 (in its own venv, ``make openpi-client``), batching across clients, the API key,
malformed replies. One tiny SmolVLA server on loopback serves the module."""

import json
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.server import serve as sync_serve

from libero_ivra.errors import UserError
from libero_ivra.serving import msgpack_numpy
from libero_ivra.serving.client import Connection, ServerError
from libero_ivra.serving.hosting import policy_server
from libero_ivra.serving.protocol import PROTOCOL, Item, ProtocolError, read_chunks, request
from libero_ivra.serving.server import check_bind
from libero_ivra.spec import build_spec

OPENPI_PYTHON = Path(__file__).resolve().parent.parent / ".venv-openpi" / "bin" / "python"


def openpi_python() -> str:
    assert OPENPI_PYTHON.exists(), f"{OPENPI_PYTHON} is missing: `make openpi-client` (make test) creates it"
    return str(OPENPI_PYTHON)


UNIT_QUAT = np.array([0.1, 0.2, 0.3, 0.927]) / np.linalg.norm([0.1, 0.2, 0.3, 0.927])


def frames(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"agentview": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "robot0_eye_in_hand": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "robot0_eef_pos": rng.normal(size=3), "robot0_eef_quat": UNIT_QUAT,
            "robot0_gripper_qpos": rng.normal(size=2) * 0.04}


@pytest.fixture(scope="module")
def smolvla_spec(tiny_checkpoints):
    return build_spec(suite="goal", model="smolvla", tasks=(0,), trials=1, max_steps=11,
                      checkpoint=str(tiny_checkpoints / "smolvla"))


@pytest.fixture(scope="module")
def server(smolvla_spec, torch_one_thread):
    """Batch 4, waiting up to 300 ms for a batch to fill."""
    srv = policy_server(smolvla_spec, port=0, batch_size=4, max_wait_ms=300)
    srv.start()
    yield srv
    srv.stop()


def url(srv) -> str:
    return f"ws://127.0.0.1:{srv.port}"


def test_codec_round_trip_and_refusals():
    message = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.float32(2.5), "t": "x", "n": [1, {"b": b"y"}]}
    back = msgpack_numpy.unpackb(msgpack_numpy.packb(message))
    assert back["a"].dtype == np.float32 and back["a"].shape == (2, 3) and (back["a"] == message["a"]).all()
    assert type(back["s"]) is np.float32 and back["s"] == 2.5 and back["n"] == [1, {"b": b"y"}]
    assert not back["a"].flags.writeable  # openpi's decoding: a view over the message bytes
    for refused in (np.zeros(2, dtype=object), np.zeros(2, dtype=np.complex64), np.zeros(2, dtype="V4")):
        with pytest.raises(msgpack_numpy.CodecError, match="unsupported dtype"):
            msgpack_numpy.packb({"x": refused})
    forged = {b"__ndarray__": True, b"data": b"\0" * 16, b"dtype": "|O", b"shape": [2]}
    import msgpack
    with pytest.raises(msgpack_numpy.CodecError, match="unsupported dtype"):
        msgpack_numpy.unpackb(msgpack.packb(forged))
    with pytest.raises(msgpack_numpy.CodecError, match="not a msgpack-numpy message"):
        msgpack_numpy.unpackb(b"\xc1garbage")


def test_metadata_healthz_and_loopback(server):
    meta = Connection(url(server)).metadata
    assert meta["protocol"] == PROTOCOL and meta["kind"] == "smolvla" and meta["model_settings"] == {"numerics": "strict"}
    assert len(meta["checkpoint"]["digest"]) == 16 and meta["ivra"] == {"applies": True, "per_request": True}
    assert meta["observation"]["image_size"] == 256 and meta["batch_size"] == 4
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as answer:
        assert answer.status == 200 and answer.read() == b"OK\n"
    assert server.host == "127.0.0.1"
    with pytest.raises(UserError, match="needs an API key"):
        check_bind("0.0.0.0", None)
    check_bind("0.0.0.0", "k")  # given a key, anywhere
    check_bind("::1", None)


def test_api_key_is_checked_before_any_inference(smolvla_spec, server):
    keyed = policy_server(smolvla_spec, port=0, api_key="s3cret")
    keyed.engine = server.engine  # the module's loaded model, so a call would count
    keyed.start()
    try:
        calls = server.engine.calls
        for key in (None, "wrong"):
            with pytest.raises(UserError, match="refused the API key .HTTP 401"):
                Connection(url(keyed), api_key=key or "")
        good = Connection(url(keyed), api_key="s3cret")
        assert server.engine.calls == calls
        chunks = read_chunks(good.infer(request([Item(0, 1, 0, "go", frames(0))])), 1)
        assert chunks.shape == (1, 10, 7) and server.engine.calls == calls + 1
    finally:
        keyed.stop()


def test_four_concurrent_clients_get_their_chunks_alone_in_fewer_calls(server):
    alone = []
    for i in range(4):
        c = Connection(url(server))
        alone.append(read_chunks(c.infer(request([Item(0, 100 + i, 0, f"task {i}", frames(i))])), 1))
        c.close()
    calls = server.engine.calls
    got: dict[int, np.ndarray] = {}
    connections = [Connection(url(server)) for _ in range(4)]
    barrier = threading.Barrier(4)

    def client(i: int) -> None:
        barrier.wait()
        got[i] = read_chunks(connections[i].infer(request([Item(0, 100 + i, 0, f"task {i}", frames(i))])), 1)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(got) == [0, 1, 2, 3]
    for i in range(4):
        assert np.array_equal(got[i], alone[i]), f"client {i}'s chunk changed in a batch"
    assert len({a.tobytes() for a in alone}) == 4  # the inputs differ, so the equality above means something
    assert server.engine.calls - calls < 4, "four concurrent requests were not batched"


def test_ivra_per_request_and_step_keyed_noise(server):
    c = Connection(url(server))
    base = read_chunks(c.infer(request([Item(0, 7, 0, "go", frames(0))])), 1)
    mixed = read_chunks(c.infer(request([Item(0, 7, 0, "go", frames(0))],
                                        {"enabled": True, "layers": [1], "position": "P0", "lam": 0.9,
                                         "source": "vision_last", "clip_negative": True, "spans": "patches"})), 1)
    later = read_chunks(c.infer(request([Item(0, 7, 10, "go", frames(0))])), 1)
    again = read_chunks(c.infer(request([Item(0, 7, 0, "go", frames(0))])), 1)
    assert not np.array_equal(base, mixed) and not np.array_equal(base, later) and np.array_equal(base, again)
    with pytest.raises(ServerError, match="no episode state for client slot 3 at step 5"):
        c.infer(request([Item(3, 7, 5, "go", frames(0))]))


def _openpi(script: str, port: int) -> subprocess.CompletedProcess:
    return subprocess.run([openpi_python(), "-c", script, str(port)], capture_output=True, text=True, timeout=120)


OPENPI_CLIENT = """
import sys, json, numpy as np
from openpi_client import image_tools, websocket_client_policy as wcp
client = wcp.WebsocketClientPolicy(host="127.0.0.1", port=int(sys.argv[1]))
meta = client.get_server_metadata()
rng = np.random.default_rng(0)
img = image_tools.convert_to_uint8(image_tools.resize_with_pad(rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)[::-1, ::-1], 224, 224))
obs = {"observation/image": img, "observation/wrist_image": img, "prompt": "put the bowl on the plate",
       "observation/state": np.array([0.1, 0.0, 1.0, 3.1, 0.1, -0.2, 0.03, -0.03])}
out = client.infer(obs)
try:
    client.infer({"observation/image": img})
    error = None
except RuntimeError as e:
    error = str(e)
print(json.dumps({"kind": meta["kind"], "shape": list(out["actions"].shape), "dtype": str(out["actions"].dtype),
                  "timing": sorted(out["server_timing"]), "error": error}))
"""


def test_real_openpi_client_drives_the_server(server):
    done = _openpi(OPENPI_CLIENT, server.port)
    assert done.returncode == 0, done.stderr
    said = json.loads(done.stdout)
    assert said["kind"] == "smolvla" and said["shape"] == [10, 7] and said["dtype"] == "float64"
    assert said["timing"] == ["infer_ms"]
    assert said["error"].startswith("Error in inference server:\nTraceback") and "needs 'prompt'" in said["error"]


OPENPI_CODEC_SERVER = """
import sys, numpy as np
from websockets.sync.server import serve
from openpi_client import msgpack_numpy
def handler(ws):
    ws.send(msgpack_numpy.packb({"protocol": "openpi-websocket/msgpack-numpy", "echo": True}))
    for frame in ws:
        got = msgpack_numpy.unpackb(frame)
        ws.send(msgpack_numpy.packb({"actions": np.full((len(got["items"]), 2, 7), 0.25), "echo": got}))
with serve(handler, "127.0.0.1", 0) as server:
    print(server.socket.getsockname()[1], flush=True)
    server.serve_forever()
"""


def test_our_client_against_openpi_codec():
    proc = subprocess.Popen([openpi_python(), "-c", OPENPI_CODEC_SERVER], stdout=subprocess.PIPE, text=True)
    try:
        port = int(proc.stdout.readline())
        c = Connection(f"ws://127.0.0.1:{port}")
        assert c.metadata == {"protocol": PROTOCOL, "echo": True}
        sent = request([Item(2, 9, 4, "go", frames(1))], {"enabled": False})
        answer = c.infer(sent)
        assert read_chunks(answer, 1).tolist() == np.full((1, 2, 7), 0.25).tolist()
        echoed = answer["echo"]["items"][0]
        assert (echoed["slot"], echoed["seed"], echoed["step"], echoed["prompt"]) == (2, 9, 4, "go")
        for k, v in frames(1).items():
            assert echoed["frames"][k].dtype == v.dtype and np.array_equal(echoed["frames"][k], v)
    finally:
        proc.kill()
        proc.wait(10)


BAD_REPLIES = {
    "no actions": ({"server_timing": {}}, "has no 'actions'"),
    "wrong shape": ({"actions": np.zeros((1, 5, 6))}, r"shape \(1, 5, 6\), expected \(1, 'T', 7\)"),
    "wrong dtype": ({"actions": np.zeros((1, 5, 7), dtype=np.int32)}, "dtype int32, expected float"),
    "nan": ({"actions": np.array([[[0, 0, 0, np.nan, 0, 0, 0]]])}, r"hold nan at index \(0, 0, 3\)"),
}


@pytest.fixture(scope="module")
def bad_server():
    """Answers request i with the i-th malformed reply, then garbage bytes, then a text error."""
    replies = [msgpack_numpy.packb(r) for r, _ in BAD_REPLIES.values()] + [b"\xc1\xc1", "Traceback ...\nValueError: boom"]

    def handler(ws):
        ws.send(msgpack_numpy.packb({"protocol": PROTOCOL}))
        for i, _ in enumerate(ws):
            ws.send(replies[i])

    with sync_serve(handler, "127.0.0.1", 0) as srv:
        thread = threading.Thread(target=srv.serve_forever, daemon=True)
        thread.start()
        yield srv.socket.getsockname()[1]
        srv.shutdown()


def test_malformed_replies_are_named(bad_server):
    c = Connection(f"ws://127.0.0.1:{bad_server}")
    one = request([Item(0, 1, 0, "go", frames(0))])
    for _, fault in BAD_REPLIES.values():
        with pytest.raises(ProtocolError, match=fault):
            read_chunks(c.infer(one), 1)
    with pytest.raises(ServerError, match="reply is malformed"):
        c.infer(one)
    with pytest.raises(ServerError, match="server error: ValueError: boom"):
        c.infer(one)


def test_unreachable_server_is_one_line_within_the_deadline(monkeypatch):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nobody listens there
    monkeypatch.setenv("LIBERO_IVRA_SERVER_TIMEOUT_S", "2")
    started = time.monotonic()
    with pytest.raises(UserError, match=f"cannot reach the policy server at ws://127.0.0.1:{port} within 2 s"):
        Connection(f"ws://127.0.0.1:{port}")
    assert time.monotonic() - started < 5
    with pytest.raises(UserError, match="must look like ws://HOST:PORT"):
        Connection("http://127.0.0.1:1")


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    import os
    import sys

    return subprocess.run([sys.executable, "-m", "libero_ivra.cli", *args], capture_output=True, text=True,
                          timeout=180, env={**os.environ, **(env or {})})


def test_cli_faults_are_one_line(tiny_checkpoints, tmp_path):
    started = time.monotonic()
    done = _cli("run", "--suite", "goal", "--model", "smolvla", "--tasks", "0", "--trials", "1",
                "--server", "ws://127.0.0.1:9", "--out", str(tmp_path), env={"LIBERO_IVRA_SERVER_TIMEOUT_S": "1"})
    assert done.returncode == 2 and time.monotonic() - started < 60, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "cannot reach the policy server" in done.stderr
    assert not (tmp_path / "results.sqlite").exists()
    done = _cli("serve", "--model", "smolvla", "--checkpoint", str(tiny_checkpoints / "smolvla"), "--host", "0.0.0.0",
                env={"LIBERO_IVRA_API_KEY": ""})
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        "error: serving on 0.0.0.0 (beyond this machine) needs an API key: set LIBERO_IVRA_API_KEY (clients send "
        "the same), or serve on 127.0.0.1 and reach it through an SSH tunnel"], done.stderr


RESIZE = """
import sys, numpy as np
from openpi_client import image_tools
img = np.load(sys.argv[1])
np.save(sys.argv[2], image_tools.convert_to_uint8(image_tools.resize_with_pad(img, 224, 224)))
np.save(sys.argv[3], image_tools.resize_with_pad(img[:200], 224, 224))
"""


def test_openpi_preset_sends_what_openpis_libero_client_sends(server, tmp_path):
    from libero_ivra.policies.remote import OpenpiPolicy
    from libero_ivra.serving import openpi
    from libero_ivra.serving.protocol import Observation, read_request

    image = frames(3)["agentview"]
    np.save(tmp_path / "in.npy", image)
    done = subprocess.run([openpi_python(), "-c", RESIZE, *(str(tmp_path / n) for n in ("in.npy", "sq.npy", "pad.npy"))],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    square, padded = openpi.resize_with_pad(image, 224, 224), openpi.resize_with_pad(image[:200], 224, 224)
    assert np.array_equal(square, np.load(tmp_path / "sq.npy")) and np.array_equal(padded, np.load(tmp_path / "pad.npy"))
    assert not np.array_equal(square, image[:224, :224]) and (padded[:12] == 0).all()  # resized, and padded with zeros

    given = frames(3)
    sent = openpi.observation(given, "go", ("agentview", "robot0_eye_in_hand"), 224)
    (item,), _, single = read_request(msgpack_numpy.unpackb(msgpack_numpy.packb(sent)),
                                      Observation(("agentview", "robot0_eye_in_hand"), 256, openpi.LIBERO_STATE_KEYS))
    assert single and np.allclose(item.frames["robot0_eef_quat"], UNIT_QUAT, atol=1e-12)  # the state back where it came from
    assert np.array_equal(item.frames["robot0_gripper_qpos"], given["robot0_gripper_qpos"])

    spec = build_spec(suite="goal", model="openpi", tasks=(0,), trials=1, server=url(server))
    policy = OpenpiPolicy(spec)
    policy.reset(0, 5)
    chunk = policy.predict_chunks([0], [given], ["go"])
    direct = Connection(url(server)).infer(sent)["actions"]
    assert chunk.shape == (1, 5, 7) and np.array_equal(chunk[0], direct[:5])
    assert policy.identity["foreign"] and policy.identity["metadata"]["kind"] == "smolvla"
    with pytest.raises(UserError, match="cannot apply IVRA"):
        build_spec(suite="goal", model="openpi", ivra=True, server=url(server))


def test_a_server_keeps_at_most_two_idle_policies_loaded():
    from libero_ivra.policies.plumbing import ZeroPolicy
    from libero_ivra.presets import IVRAConfig, load_policy_preset
    from libero_ivra.serving.server import Engine

    closed = []

    class Counted(ZeroPolicy):
        def close(self):
            closed.append(self.lam)

    def build(ivra):
        policy = Counted(load_policy_preset("zero").protocol)
        policy.lam = ivra.lam
        return policy

    engine = Engine(build, IVRAConfig(), applies_ivra=True)
    item = [Item(0, 1, 0, "go", {})]

    def ask(connection, lam):
        (chunks,) = engine.answer([(connection, item, {"enabled": True, "lam": lam})])
        assert chunks.shape == (1, 1, 7)

    ask(0, 0.1)
    engine.forget(0)  # 0.1 idle
    ask(1, 0.2)  # connection 1's episode holds 0.2
    ask(2, 0.3)  # two loaded: the idle 0.1 goes, the held 0.2 stays
    assert closed == [0.1] and len(engine._policies) == 2
    ask(3, 0.4)  # both held: a third is loaded
    assert closed == [0.1] and len(engine._policies) == 3
    for connection in (1, 2, 3):
        engine.forget(connection)
    ask(4, 0.5)
    assert closed == [0.1, 0.2, 0.3] and sorted(p.lam for p in engine._policies.values()) == [0.4, 0.5]


def test_openvla_deploy_preset_speaks_json_numpy_rest(tmp_path):
    """A stand-in for deploy.py on loopback (http.server): the body it receives, the action it returns."""
    import http.server

    import json_numpy

    from libero_ivra.policies.prismatic.observation import libero_preprocess
    from libero_ivra.policies.remote import DeployPolicy
    from libero_ivra.serving import json_numpy as ours

    got, answers = [], [np.array([0.1, -0.2, 0.3, 0.0, 0.0, 0.5, 0.9], dtype=np.float32), "error",
                        np.array([0.0, np.nan, 0, 0, 0, 0, 0])]

    class Act(http.server.BaseHTTPRequestHandler):
        def do_POST(self):
            assert self.path == "/act"
            got.append(json_numpy.loads(self.rfile.read(int(self.headers["Content-Length"]))))
            body = json_numpy.dumps(answers[len(got) - 1]).encode()
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    srv = http.server.HTTPServer(("127.0.0.1", 0), Act)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        spec = build_spec(suite="goal", model="openvla_deploy", tasks=(0,), trials=1,
                          server=f"http://127.0.0.1:{srv.server_port}")
        policy = DeployPolicy(spec)
        image = frames(4)["agentview"]
        action = policy.act([0], [{"agentview": image}], ["open the drawer"])
        assert got[0]["instruction"] == "open the drawer" and got[0]["unnorm_key"] == "libero_goal"
        assert np.array_equal(got[0]["image"], libero_preprocess(image, crop=True)) and got[0]["image"].shape == (224, 224, 3)
        assert np.allclose(action[0, :6], answers[0][:6]) and action[0, 6] == -1.0  # gripper 0.9 -> +1 -> inverted
        with pytest.raises(ServerError, match="answered 'error'"):
            policy.act([0], [{"agentview": image}], ["open the drawer"])
        with pytest.raises(ProtocolError, match="non-finite"):
            policy.act([0], [{"agentview": image}], ["open the drawer"])
    finally:
        srv.shutdown()
    value = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.uint8(7), "c": "x"}
    assert ours.dumps(value) == json_numpy.dumps(value)  # the codec, byte for byte
    back = ours.loads(json_numpy.dumps(value))
    assert back["a"].dtype == np.float32 and np.array_equal(back["a"], value["a"]) and back["b"] == 7
