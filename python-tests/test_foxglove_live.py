"""The live Foxglove view of a sim session (`ctbot teleop --mode sim --live`), read by an
independent client (the `websockets` package) speaking the Foxglove WebSocket protocol:
the advertised channels are the recording's (topics, schema names, JSON Schemas), and the
messages it streams are the recorded ones."""

import json
import struct

from mcap.reader import make_reader
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from test_slicer_igtl import free_port, start_ctbot, wait_listening

SCRIPT = """# ctbot input script v1
0.0   key arm
2.0   key deadman
2.0   motion 0 0 0 0 0 0
2.2   motion 0 0.5 0 0 0 0
3.2   motion 0 0 0 0 0 0
3.4   keyup deadman
5.0   end
"""


def listen(port: int, subprotocol: str):
    """Connects, subscribes to every advertised channel and collects the messages until
    the server closes: (channels by id, topic -> [(log time, message)])."""
    received = {}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[subprotocol], open_timeout=10, max_size=None) as ws:
        assert ws.subprotocol == subprotocol
        info = json.loads(ws.recv(timeout=10))
        assert info["op"] == "serverInfo"
        adv = json.loads(ws.recv(timeout=10))
        assert adv["op"] == "advertise"
        channels = {c["id"]: c for c in adv["channels"]}
        subs = [{"id": 100 + cid, "channelId": cid} for cid in channels]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        try:
            while True:
                m = ws.recv(timeout=60)
                if isinstance(m, bytes):
                    assert m[0] == 1  # messageData
                    sub, t = struct.unpack("<IQ", m[1:13])
                    topic = channels[sub - 100]["topic"]
                    received.setdefault(topic, []).append((t, json.loads(m[13:])))
        except ConnectionClosed:
            pass  # the session ended
    return channels, received


def test_a_live_session_streams_the_recorded_channels(tmp_path):
    script = tmp_path / "input.txt"
    script.write_text(SCRIPT)
    out = tmp_path / "rec"
    port = free_port()
    proc = start_ctbot(
        "teleop", "--mode", "sim", "--input", f"script:{script}", "--out", str(out), "--live", f"127.0.0.1:{port}"
    )
    wait_listening(proc, port)
    channels, received = listen(port, "foxglove.websocket.v1")
    out_, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    assert f"Foxglove live view on ws://127.0.0.1:{port}" in err

    (mcap_file,) = sorted(out.glob("*.mcap"))
    with open(mcap_file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        recorded_channels = {
            c.topic: (summary.schemas[c.schema_id].name, json.loads(summary.schemas[c.schema_id].data))
            for c in summary.channels.values()
        }
        recorded = {}
        for schema, channel, message in reader.iter_messages():
            recorded.setdefault(channel.topic, {}).setdefault(message.log_time, []).append(json.loads(message.data))
    # The same channels, schema names and schemas as the recording.
    live_channels = {c["topic"]: (c["schemaName"], json.loads(c["schema"])) for c in channels.values()}
    assert live_channels == recorded_channels
    assert all(c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema" for c in channels.values())
    # The streamed messages are the recorded ones, at the same log times.
    for topic in ["/joints/commanded", "/robot/tip_pose", "/tf", "/loop/timing", "/input/reading"]:
        assert len(received.get(topic, [])) > 100, (topic, len(received.get(topic, [])))
    for topic, msgs in received.items():
        for t, m in msgs:
            assert m in recorded[topic][t], topic
    # The static geometry reaches a client that subscribed after it was published.
    first_scene = received["/scene"][0][1]
    assert {e["id"] for e in first_scene["entities"]} == {"bore", "table", "patient"}
    assert len(received["/session/info"]) >= 1
    tip = received["/robot/tip_pose"][-1][1]
    assert set(tip) == {"timestamp", "frame_id", "pose"}
    assert set(tip["pose"]["position"]) == {"x", "y", "z"}

    # A replay streams the whole file at its recorded pace to a client that connects.
    port = free_port()
    proc = start_ctbot("replay", str(mcap_file), "--live", f"127.0.0.1:{port}")
    wait_listening(proc, port)
    _, replayed = listen(port, "foxglove.sdk.v1")
    out_, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    for topic, by_time in recorded.items():
        n = sum(len(v) for v in by_time.values())
        assert len(replayed.get(topic, [])) == n, topic

    # A session that does not record streams the same channels, schemas and messages.
    port = free_port()
    proc = start_ctbot(
        "teleop", "--mode", "sim", "--input", f"script:{script}", "--no-record", "--live", f"127.0.0.1:{port}"
    )
    wait_listening(proc, port)
    unrecorded_channels, streamed = listen(port, "foxglove.websocket.v1")
    out_, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    assert {c["topic"]: (c["schemaName"], json.loads(c["schema"])) for c in unrecorded_channels.values()} == live_channels
    for topic in ["/joints/commanded", "/robot/tip_pose", "/tf", "/loop/timing", "/input/reading"]:
        assert len(streamed.get(topic, [])) > 100, (topic, len(streamed.get(topic, [])))
    assert {e["id"] for e in streamed["/scene"][0][1]["entities"]} == {"bore", "table", "patient"}
    assert streamed["/session/info"][0][1].keys() == received["/session/info"][0][1].keys()
    assert "recording" not in out_
