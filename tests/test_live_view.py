"""`vsplan run --live`: a Foxglove WebSocket client receives the advertised channels and messages of the run.

The client speaks the Foxglove WebSocket protocol (subprotocol ``foxglove.sdk.v1``, the one foxglove-sdk 0.30 accepts) with the ``websockets`` package:
it subscribes to every channel the server advertises and decodes the binary ``MessageData`` frames
(opcode 1, subscription id u32, log time u64, payload).
"""

from __future__ import annotations

import json
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vsplan.logging import foxglove as fox
from vsplan.logging import read_mcap

websockets_sync = pytest.importorskip("websockets.sync.client")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "small" / "planned_planar.toml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _connect(port: int, proc: subprocess.Popen, deadline: float):
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"vsplan exited ({proc.returncode}) before a client could connect")
        try:
            return websockets_sync.connect(
                f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2, max_size=None
            )
        except OSError:
            time.sleep(0.05)
    raise AssertionError("could not connect to the live server")


def test_run_live_streams_advertised_channels_and_messages(tmp_path: Path) -> None:
    port = _free_port()
    out = tmp_path / "run"
    proc = subprocess.Popen(
        # servo held for its 4 s (100 frames, no convergence test) so that the stream outlasts the subscription
        [sys.executable, "-m", "vsplan", "run", "--config", str(CONFIG), "--out", str(out), "--live",
         "--port", str(port), "-q", "--set", "servo.max_time_s=4", "--set", "servo.convergence_px=1e-9"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    channels: dict[int, dict] = {}  # channel id -> advertised channel
    subs: dict[int, int] = {}  # subscription id -> channel id
    received: dict[str, list[bytes]] = {}
    closed: list[str] = []
    try:
        ws = _connect(port, proc, time.monotonic() + 60)
        with ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                try:
                    frame = ws.recv(timeout=1)
                except TimeoutError:  # silence (e.g. the calibration, whose channels are not subscribed)
                    if proc.poll() is not None:
                        break
                    continue
                except Exception as exc:  # the connection closes when the run ends and the server stops
                    closed.append(repr(exc))
                    break
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    unknown = re.fullmatch(r"Unknown channel ID: (\d+)", str(msg.get("message", "")))
                    if msg.get("op") == "status" and unknown and int(unknown.group(1)) in channels:
                        # foxglove-sdk 0.30 can advertise a channel before it accepts subscriptions to it
                        # (measured: 2 of 4 runs answered one subscribe so); subscribe again, as a viewer would
                        cid = int(unknown.group(1))
                        subs[len(subs) + 1] = cid
                        time.sleep(0.01)
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": len(subs), "channelId": cid}]}))
                        continue
                    if msg.get("op") not in ("advertise", "unadvertise", "serverInfo"):
                        closed.append(frame[:300])
                    if msg.get("op") == "advertise":
                        new = []
                        for ch in msg["channels"]:
                            channels[ch["id"]] = ch
                            if ch["topic"].startswith("/servo/"):  # what a viewer of the servo displays
                                subs[len(subs) + 1] = ch["id"]
                                new.append({"id": len(subs), "channelId": ch["id"]})
                        if new:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    continue
                assert frame[0] == 1, f"unexpected binary opcode {frame[0]}"
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                topic = channels[subs[sub_id]]["topic"]
                received.setdefault(topic, []).append(bytes(frame[13:]))
        rc = proc.wait(timeout=120)
        assert rc == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    topics = {ch["topic"]: ch for ch in channels.values()}
    servo_topics = [t for t in topics if t.startswith("/servo/")]
    assert "/servo/state" in servo_topics and "/servo/outcome" in servo_topics, sorted(topics)
    state = topics["/servo/state"]
    assert (state["encoding"], state["schemaName"]) == ("json", "vsplan.ServoState")
    log = read_mcap(out / "servo.mcap")
    # A channel is advertised with its first message, so the client's subscription (one round trip later)
    # misses the first few (3 of 19 on an idle machine); the server drops what a slow client has not read
    # when the run ends. What arrives is the file's records, byte for byte, in order and without a gap.
    got = [json.loads(p) for p in received.get("/servo/state", [])]
    written = [m for _, m in log.messages("/servo/state")]
    assert len(got) >= 10, (f"{len(got)} of {len(written)} /servo/state messages received; got "
                            f"{ {k: len(v) for k, v in received.items()} }, subscribed {len(subs)}, closed {closed}")
    first = written.index(got[0])
    assert got == written[first:first + len(got)]
    # (/servo/outcome, one message on a channel advertised with it as the run ends, is advertised only)
    # Foxglove-typed channels are advertised with the SDK's protobuf schema and decode with it
    ann_topic = "/servo/camera/features"
    ann = topics[ann_topic]
    assert (ann["schemaName"], ann["encoding"], ann["schemaEncoding"]) == (fox.IMAGE_ANNOTATIONS, "protobuf", "protobuf")
    assert received[ann_topic], f"no {ann_topic} message received"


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
