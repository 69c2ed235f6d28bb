"""`triseek run --live`: a real run served to a real WebSocket client speaking Foxglove's protocol
(advertise, subscribe, message data, time), and `--pace`."""

import asyncio
import json
import struct
import subprocess
import time

from tests.conftest import ROOT, TRISEEK
from tests.zenoh_util import kill_run

#: The views a live run serves (common/views.py), with a Foxglove schema or one of ours.
VIEWS = {"/tf": "foxglove.FrameTransforms", "/triseek/scene": "foxglove.SceneUpdate",
         "/triseek/trails": "foxglove.SceneUpdate", "/triseek/field": "foxglove.Grid",
         "/triseek/fixtures": "foxglove.SceneUpdate", "/triseek/log": "foxglove.Log",
         **{f"/triseek/agent/{a}/plot": "triseek.agent_plot/1" for a in "012"}}


async def _watch(port: int, seconds: float) -> dict:
    """Connect (retrying while the server is not up), subscribe to every channel as it is
    advertised, and collect what comes until the server goes or ``seconds`` pass."""
    import websockets

    deadline = time.monotonic() + seconds
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)
    seen = {"info": None, "channels": {}, "messages": {}, "times": []}
    sub_of = {}
    async with ws:
        while time.monotonic() < deadline:
            try:
                m = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            except (asyncio.TimeoutError, websockets.ConnectionClosed):
                break
            if isinstance(m, str):
                d = json.loads(m)
                if d["op"] == "serverInfo":
                    seen["info"] = d
                elif d["op"] == "advertise":
                    subs = []
                    for c in d["channels"]:
                        seen["channels"][c["topic"]] = c
                        sub_of[len(sub_of) + 1] = c["topic"]
                        subs.append({"id": len(sub_of), "channelId": c["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif m[0] == 1:  # message data: subscription id, log time (ns), payload
                sid, _t = struct.unpack_from("<IQ", m, 1)
                seen["messages"].setdefault(sub_of[sid], []).append(json.loads(m[13:]))
            elif m[0] == 2:  # time
                seen["times"].append(struct.unpack_from("<Q", m, 1)[0])
    return seen


def test_a_live_run_serves_every_view_with_its_schema_and_the_run_s_time(tmp_path):
    """A paced lockstep run of 60 simulated s at 15x: a Foxglove WebSocket client gets every
    view channel advertised with the schema the trace has (Foxglove's published JSON Schemas for
    theirs), messages that those schemas accept, and a time that advances with the run to its
    end; the run itself is ok and exact, and took about 4 s of wall time."""
    import jsonschema

    from common.views import schema_bytes

    from deploy.run.topology import free_port

    port, out = free_port(), tmp_path / "run"  # locked, outside the ephemeral range (topology's rule)
    proc = subprocess.Popen(TRISEEK + ["run", "paper-field1", "--duration", "60", "--live", "--live-port", str(port),
                                       "--pace", "15", "--out", str(out), "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = asyncio.run(_watch(port, 60.0))
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        kill_run(proc, out)
    assert proc.returncode == 0, stderr[-2000:]
    summary = json.loads(stdout)
    assert summary["status"] == "ok", summary["reasons"]
    assert 60 / 15 * 0.9 < summary["lockstep"]["lockstep_wall_s"] < 60 / 15 * 3, summary["lockstep"]
    from tests.test_lockstep import _assert_same_as_inproc

    _assert_same_as_inproc(out, tmp_path, summary)  # paced and watched, the run is the in-process run, bit for bit
    assert "time" in seen["info"]["capabilities"], seen["info"]
    for topic, schema in VIEWS.items():
        channel = seen["channels"].get(topic)
        assert channel is not None, (topic, sorted(seen["channels"]))
        assert channel["schemaName"] == schema and channel["encoding"] == "json", channel
        assert json.loads(channel["schema"]) == json.loads(schema_bytes(schema)), topic  # the shipped schema
        got = seen["messages"].get(topic, [])
        assert got, f"no message on {topic}"
        validator = jsonschema.Draft202012Validator(json.loads(channel["schema"]))
        for msg in got[:50]:
            validator.validate(msg)
    times = seen["times"]
    assert times == sorted(times) and times[-1] >= 59e9, times[-5:]  # the run's clock, to its end (60 s)
    steps = [m["step"] for m in seen["messages"]["/triseek/agent/0/plot"]]
    assert steps[-1] >= 590, steps[-3:]


def test_pace_is_for_lockstep_and_live_for_the_app_plane(capsys, tmp_path):
    from tests.conftest import triseek_main

    code, _out, err = triseek_main(capsys, "run", "--clock", "wall", "--pace", "2", "--out", str(tmp_path / "a"))
    assert code == 2 and "--pace" in err and not (tmp_path / "a").exists(), err
    code, _out, err = triseek_main(capsys, "run", "packet-lossy", "--live", "--out", str(tmp_path / "b"))
    assert code == 2 and "--live" in err and not (tmp_path / "b").exists(), err
