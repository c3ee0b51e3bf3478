"""`vsplan run --live`: a Foxglove WebSocket client receives every channel of the run, whenever it connects.

The client speaks the Foxglove WebSocket protocol (subprotocol ``foxglove.sdk.v1``, the one foxglove-sdk 0.30
accepts) with the ``websockets`` package: it subscribes to every channel the server advertises, reads the
binary ``MessageData`` frames (opcode 1, subscription id u32, log time u64, payload) and decodes every payload
with the schema of the channel's advertisement: protobuf channels with the ``FileDescriptorSet`` it carries
(which must be the foxglove-sdk's own schema), JSON channels validated against their JSON schema.

No step depends on timing: the client waits, with bounded time-outs, for conditions (the run's stdout line
of a stage, every message the finished logs hold); the server lingers after the run until the client has
left (``--linger``), and the client leaves once it has everything.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import foxglove.messages as fm
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from mcap.reader import make_reader

from vsplan.logging.export import RUN_LOGS
from vsplan.logging.live import LINGER_S, LiveServer

websockets_sync = pytest.importorskip("websockets.sync.client")
jsonschema = pytest.importorskip("jsonschema")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "small" / "planned_planar.toml"
SUBPROTOCOL = "foxglove.sdk.v1"
RUN_TIMEOUT_S = 900  # the whole run under load (25-45 s measured with seven other engineers' runs on two cores)
DRAIN_TIMEOUT_S = 60  # after the run: the server holds everything; a client reads it in < 1 s when idle


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Viewer:
    """A Foxglove WebSocket client that subscribes to every advertised channel and keeps what it receives."""

    def __init__(self, port: int, alive: Callable[[], bool] = lambda: True, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                conn = websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                               open_timeout=5, max_size=None)  # fmt: skip
                break
            except OSError:
                if not alive() or time.monotonic() > deadline:
                    raise AssertionError("could not connect to the live server") from None
                time.sleep(0.05)
        self._stack = ExitStack()
        self.ws = self._stack.enter_context(conn)
        assert self.ws.subprotocol == SUBPROTOCOL
        self.channels: dict[int, dict[str, Any]] = {}  # channel id -> advertisement
        self.subs: dict[int, int] = {}  # subscription id -> channel id
        self.received: dict[str, list[tuple[int, bytes]]] = {}  # topic -> [(log time ns, payload)]
        self.errors: list[str] = []

    def subscribe(self, channel_id: int) -> None:
        self.subs[len(self.subs) + 1] = channel_id
        self.ws.send(
            json.dumps({"op": "subscribe", "subscriptions": [{"id": len(self.subs), "channelId": channel_id}]})
        )

    def pump(self, timeout_s: float) -> bool:
        """Handle one frame (False if none came within ``timeout_s``)."""
        try:
            frame = self.ws.recv(timeout=timeout_s)
        except TimeoutError:
            return False
        if isinstance(frame, bytes):
            assert frame[0] == 1, f"unexpected binary opcode {frame[0]}"
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = self.channels[self.subs[sub_id]]["topic"]
            self.received.setdefault(topic, []).append((log_time, bytes(frame[13:])))
            return True
        msg = json.loads(frame)
        if msg["op"] == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["id"]] = ch
                self.subscribe(ch["id"])
        elif msg["op"] == "status":
            unknown = re.fullmatch(r"Unknown channel ID: (\d+)", msg.get("message", ""))
            if unknown and int(unknown.group(1)) in self.channels:
                # foxglove-sdk 0.30 sends an advertisement before it accepts subscriptions to the channel
                # (connected_client.rs: advertise, then insert): subscribe again, the answer is deterministic
                self.subscribe(int(unknown.group(1)))
            else:
                self.errors.append(frame)
        elif msg["op"] not in ("serverInfo", "unadvertise", "removeStatus"):
            self.errors.append(frame)
        return True

    def pump_until(self, done: Callable[[], bool], timeout_s: float | Callable[[], float], what: str) -> None:
        """Handle frames until ``done()``; fail after ``timeout_s`` (or once ``timeout_s()``, a deadline on
        the monotonic clock, has passed)."""
        start = time.monotonic()
        deadline = timeout_s if callable(timeout_s) else (lambda: start + timeout_s)
        while not done():
            assert time.monotonic() < deadline(), f"timed out waiting for {what}; got {self.counts()}"
            self.pump(0.2)

    def counts(self) -> dict[str, int]:
        return {t: len(v) for t, v in self.received.items()}

    def close(self) -> None:
        self._stack.close()


# ---------------------------------------------------------------------------------------------------------------
# decoding with the advertised schema


def _protobuf_class(name: str, descriptor_set: bytes) -> type:
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(descriptor_set).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def decode_with_advertisement(channel: dict[str, Any], payload: bytes) -> dict[str, Any]:
    """One payload decoded (protobuf) or validated (JSON) with the schema its channel was advertised with."""
    if channel["encoding"] == "protobuf":
        assert channel["schemaEncoding"] == "protobuf"
        descriptor_set = base64.b64decode(channel["schema"])
        sdk_type = getattr(fm, channel["schemaName"].removeprefix("foxglove."))
        assert descriptor_set == bytes(sdk_type.get_schema().data), f"{channel['topic']}: not the SDK's schema"
        msg = _protobuf_class(channel["schemaName"], descriptor_set).FromString(payload)
        assert msg.SerializeToString(deterministic=True) == payload  # nothing unknown, nothing lost
        return json_format.MessageToDict(msg, preserving_proto_field_name=True)
    assert (channel["encoding"], channel["schemaEncoding"]) == ("json", "jsonschema")
    value = json.loads(payload)
    schema = json.loads(channel["schema"])
    _validator(schema)(schema).validate(value)
    return value


def _validator(schema: dict[str, Any]) -> type:
    """The schema's JSON-schema validator, where a number may be null: vsplan writes NaN as null, which its
    field descriptions say (Foxglove's schema parser accepts no ``["number", "null"]`` type)."""
    base = jsonschema.validators.validator_for(schema)
    checker = base.TYPE_CHECKER.redefine("number", lambda c, x: x is None or base.TYPE_CHECKER.is_type(x, "number"))
    return jsonschema.validators.extend(base, type_checker=checker)


def _file_messages(out: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Topic -> [(log time ns, payload)] of every stage log of the finished run."""
    got: dict[str, list[tuple[int, bytes]]] = {}
    for rel in RUN_LOGS:
        with open(out / rel, "rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages(log_time_order=False):
                got.setdefault(channel.topic, []).append((message.log_time, bytes(message.data)))
    return got


# ---------------------------------------------------------------------------------------------------------------
# the run


class Run:
    """``vsplan run --live`` in a subprocess, its stdout lines read on a thread."""

    def __init__(self, out: Path, port: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "vsplan", "run", "--config", str(CONFIG), "--out", str(out), "--live", "--port",
             str(port), "--linger", str(RUN_TIMEOUT_S), "-q"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def saw(self, stage: str) -> bool:
        """Whether the run printed its ``stage:`` result line (the stage's log is finished)."""
        while not self.lines.empty():
            self.seen.append(self.lines.get())
        return any(line.startswith(f"{stage}:") for line in self.seen)

    def wait_for(self, stage: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.saw(stage):
            assert self.alive(), f"vsplan exited ({self.proc.returncode}): {self.proc.stderr.read()}"
            assert time.monotonic() < deadline, f"no {stage!r} line within {timeout_s} s"
            time.sleep(0.05)

    def finish(self, timeout_s: float) -> int:
        rc = self.proc.wait(timeout=timeout_s)
        assert rc == 0, self.proc.stderr.read() if self.proc.stderr else ""
        return rc

    def kill(self) -> None:
        if self.alive():
            self.proc.kill()
            self.proc.wait()


def _watch_run(tmp_path: Path, connect_after: str | None) -> tuple[Viewer, dict[str, list[tuple[int, bytes]]], Run]:
    """Run, connect (at once, or after the ``connect_after`` stage), receive until the viewer holds every
    message the finished logs hold, leave; return the viewer, the logs' messages and the run."""
    out, port = tmp_path / "run", _free_port()
    run = Run(out, port)
    try:
        if connect_after is not None:
            run.wait_for(connect_after, RUN_TIMEOUT_S)
            assert (out / f"{connect_after}.mcap").exists()
        viewer = Viewer(port, run.alive)
        expected: dict[str, list[tuple[int, bytes]]] = {}
        deadline = [time.monotonic() + RUN_TIMEOUT_S]

        def complete() -> bool:
            if not expected and run.saw("analyze"):  # the run is done: its logs are final, the server lingers
                expected.update(_file_messages(out))
                deadline[0] = time.monotonic() + DRAIN_TIMEOUT_S
            return bool(expected) and all(len(viewer.received.get(t, [])) >= len(m) for t, m in expected.items())

        viewer.pump_until(complete, lambda: deadline[0], "every logged message")
        viewer.close()  # the lingering server stops once its only viewer has left
        run.finish(120)
    finally:
        run.kill()
    return viewer, expected, run


def _check_everything_received(viewer: Viewer, expected: dict[str, list[tuple[int, bytes]]]) -> None:
    assert len(expected) == 23  # the run's channels: 4 calibrate, 10 plan, 8 servo, 1 analyze
    assert not viewer.errors, viewer.errors
    advertised = {ch["topic"]: ch for ch in viewer.channels.values()}
    assert set(advertised) == set(expected)
    for topic, messages in expected.items():
        # every message of the log, first ones included, once, in order, with its log time, byte for byte
        assert viewer.received[topic] == messages, f"{topic}: {len(viewer.received[topic])} of {len(messages)}"
        for _, payload in viewer.received[topic]:
            decode_with_advertisement(advertised[topic], payload)
    ((_, payload),) = viewer.received["/servo/outcome"]
    outcome = decode_with_advertisement(advertised["/servo/outcome"], payload)
    metrics = json.loads(json.loads(viewer.received["/analyze/metrics"][0][1])["metrics_json"])
    assert outcome["outcome"] == "converged" and outcome["converged"] is True
    assert outcome["final_error_px"] == metrics["final_feature_error_px"] < 0.5  # measured 0.000 px
    assert outcome["frame"] == metrics["outcome_frame"] and outcome["iterations"] == metrics["iterations"]
    calibration = decode_with_advertisement(advertised["/servo/camera/calibration"],
                                            viewer.received["/servo/camera/calibration"][0][1])  # fmt: skip
    assert (calibration["width"], calibration["height"]) == (320, 240) and len(calibration["K"]) == 9


def test_a_viewer_from_the_start_receives_every_message_of_every_channel(tmp_path: Path) -> None:
    viewer, expected, _ = _watch_run(tmp_path, connect_after=None)
    _check_everything_received(viewer, expected)


def test_a_viewer_connecting_after_the_plan_stage_receives_every_channel(tmp_path: Path) -> None:
    viewer, expected, run = _watch_run(tmp_path, connect_after="plan")
    assert run.saw("plan")
    # what nobody watched was held: the calibration and plan channels' messages all arrive on subscribing
    _check_everything_received(viewer, expected)


# ---------------------------------------------------------------------------------------------------------------
# the server alone: latch for a second viewer, linger


def _log(server: LiveServer, topic: str, t_ns: int, value: int) -> bytes:
    data = json.dumps({"v": value}).encode()
    server.log(topic, ("x.V", "jsonschema", b'{"type": "object"}'), "json", data, t_ns)
    return data


def test_a_second_viewer_gets_each_channels_latest_message_and_the_server_lingers_for_viewers() -> None:
    server = LiveServer(port=0)
    try:
        one_shot = _log(server, "/plan/result", 1, 0)
        stream = [_log(server, "/servo/state", t, t) for t in (2, 3)]
        a = Viewer(server.port)
        a.pump_until(lambda: len(a.received.get("/servo/state", [])) == 2 and "/plan/result" in a.received, 30,
                     "the held messages")  # fmt: skip
        assert a.received == {"/plan/result": [(1, one_shot)], "/servo/state": [(2, stream[0]), (3, stream[1])]}
        newer = _log(server, "/servo/state", 4, 4)
        a.pump_until(lambda: len(a.received["/servo/state"]) == 3, 30, "the live message")
        b = Viewer(server.port)
        b.pump_until(lambda: len(b.received) == 2, 30, "the latched messages")
        assert b.received == {"/plan/result": [(1, one_shot)], "/servo/state": [(4, newer)]}
        # A, subscribed already, receives the latched messages once more (the SDK sends to every subscriber)
        a.pump_until(lambda: len(a.received["/servo/state"]) == 4 and len(a.received["/plan/result"]) == 2, 30,
                     "the repeated latest messages")  # fmt: skip
        assert a.received["/servo/state"][-1] == (4, newer) and a.received["/plan/result"][-1] == (1, one_shot)
        assert len(server.subscribed_clients()) == 2
        a.close()
        b.close()
        waited = server.linger(60.0)  # returns when both have left
        assert waited < 30.0, waited
    finally:
        server.stop()
    lonely = LiveServer(port=0)
    try:
        assert 0.2 <= lonely.linger(0.2) < 10.0  # nobody ever subscribed: the whole linger
    finally:
        lonely.stop()


def test_live_port_in_use_is_a_usage_error(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        res = subprocess.run(
            [sys.executable, "-m", "vsplan", "servo", "--config", str(CONFIG), "--out", str(tmp_path), "--live",
             "--port", str(port)],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert "--port" in res.stderr and "Address already in use" in res.stderr


def test_the_help_states_the_linger_default() -> None:
    res = subprocess.run([sys.executable, "-m", "vsplan", "run", "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120, env={**os.environ, "COLUMNS": "200"})  # fmt: skip
    assert res.returncode == 0 and f"(default {LINGER_S:g})" in res.stdout, res.stdout
