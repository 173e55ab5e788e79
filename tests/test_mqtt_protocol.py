"""mission.mqtt_protocol: URLs, command schemas, payloads, backoff and the outbox (no broker)."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission.mqtt_protocol import (
    Backoff,
    CommandError,
    Outbox,
    Publication,
    Topics,
    encode,
    offline_payload,
    parse_broker_url,
    parse_cancel_command,
    parse_reject_command,
    parse_survey_command,
    redecision_payload,
    result_payload,
    status_payload,
    survey_request,
    trajectory_summary,
    zones_from_report,
)
from mission.state_machine import MAX_DURATION_S, SurveyMachine, SurveyRequest, SurveyState
from perception.errors import ConfigError, InputError

# ---------------------------------------------------------------------------------------------- URLs


def test_broker_url_plain_and_credentials():
    s = parse_broker_url("mqtt://dz:p%40ss%3Aw@broker.local:1884")
    assert (s.host, s.port, s.username, s.password, s.tls) == ("broker.local", 1884, "dz", "p@ss:w", False)
    assert "p@ss" not in repr(s) and "p@ss" not in s.redacted and s.redacted == "mqtt://dz:***@broker.local:1884"
    d = parse_broker_url("mqtt://10.0.0.2")
    assert (d.port, d.username, d.password) == (1883, None, None)


def test_broker_url_tls(tmp_path):
    s = parse_broker_url("mqtts://gs@h", ca_file=tmp_path / "ca.pem", cert_file="c.pem", key_file="k.pem")
    assert s.tls and s.port == 8883 and s.ca_file == tmp_path / "ca.pem" and s.cert_file == Path("c.pem")


@pytest.mark.parametrize("url, why", [
    ("http://h:1", "scheme"), ("mqtt://", "no host"), ("mqtt://h:99999", "out of range"),
    ("mqtt://h/topic", "path"), ("mqtt://h?x=1", "query"), ("", "non-empty"), ("mqtt://u:secret@h:abc", "(?i)port"),
])
def test_broker_url_errors(url, why):
    with pytest.raises(ConfigError, match=why) as e:
        parse_broker_url(url)
    assert "secret" not in str(e.value)


def test_tls_files_need_mqtts():
    with pytest.raises(ConfigError, match="mqtts"):
        parse_broker_url("mqtt://h", ca_file="ca.pem")
    with pytest.raises(ConfigError, match="key_file"):
        parse_broker_url("mqtts://h", key_file="k.pem")


def test_topics_and_vehicle_ids():
    t = Topics.for_vehicle("uav-7")
    assert t.cmd_survey == "dropzone/uav-7/cmd/survey" and t.status == "dropzone/uav-7/status"
    assert t.commands == ("dropzone/uav-7/cmd/survey", "dropzone/uav-7/cmd/cancel", "dropzone/uav-7/cmd/reject")
    for bad in ("+", "#", "a/b", "", "x" * 33, "uav 1"):
        with pytest.raises(ConfigError, match="vehicle id"):
            Topics.for_vehicle(bad)


# ---------------------------------------------------------------------------------------------- commands


def test_survey_command_valid_and_request():
    c = parse_survey_command(b'{"duration_s": 12, "max_frames": 300, "auto_start": true, "request_id": "a-1"}')
    assert (c.duration_s, c.max_frames, c.upload, c.auto_start) == (12.0, 300, False, True)
    r = survey_request(c)
    assert r == SurveyRequest(12.0, 300, upload=True, start=True, origin="mqtt", requester="mqtt:a-1")
    assert survey_request(parse_survey_command(b'{"duration_s": 1.5}')).upload is False


@pytest.mark.parametrize("payload, why", [
    (b'{"duration_s": 0}', "greater than 0"),
    (f'{{"duration_s": {MAX_DURATION_S + 1}}}'.encode(), "less than or equal"),
    (b'{"duration_s": Infinity}', "not a JSON number"),
    (b'{"duration_s": true}', "valid number"),
    (b'{"duration_s": 1, "max_frames": -1}', "greater than or equal to 0"),
    (b'{"duration_s": 1, "max_frames": "3"}', "valid integer"),
    (b'{"duration_s": 1, "upload": 1}', "valid boolean"),
    (b'{"duration_s": 1, "mode": 2}', "mode: Extra inputs"),
    (b'{"max_frames": 3}', "duration_s: Field required"),
    (b'{"duration_s": 1, "duration_s": 2}', "duplicate key"),
    (b'"{}"', "got a string"),
    (b"{" * 100, "not valid JSON"),
    (b"\xc3\x28", "not UTF-8"),
])
def test_survey_command_invalid(payload, why):
    with pytest.raises(CommandError, match=why):
        parse_survey_command(payload)


def test_payload_size_limit_checked_before_parsing():
    big = json.dumps({"duration_s": 5, "pad": " " * 100}).encode()
    with pytest.raises(CommandError, match=f"{len(big)} bytes exceeds the limit of 64 bytes"):
        parse_survey_command(big, max_bytes=64)
    assert parse_survey_command(big[:0] + b'{"duration_s": 5}', max_bytes=64).duration_s == 5
    with pytest.raises(CommandError, match="must be bytes"):
        parse_survey_command("{}")  # type: ignore[arg-type]


def test_cancel_command():
    assert parse_cancel_command(b"").reason == "" and parse_cancel_command(b"  \n").request_id is None
    c = parse_cancel_command(b'{"reason": "wind", "request_id": "c1"}')
    assert (c.reason, c.request_id) == ("wind", "c1")
    with pytest.raises(CommandError, match="reason"):
        parse_cancel_command(json.dumps({"reason": "x" * 500}).encode())


def test_reject_command():
    assert parse_reject_command(b"").rank == 0                       # empty: the zone being approached
    c = parse_reject_command(b'{"rank": 2, "reason": "people on it", "request_id": "r1"}')
    assert (c.rank, c.reason, c.request_id) == (2, "people on it", "r1")
    for bad, field in ((b'{"rank": -1}', "rank"), (b'{"rank": 1.5}', "rank"), (b'{"rank": "1"}', "rank"),
                       (b'{"zone": 1}', "zone")):
        with pytest.raises(CommandError, match=field):
            parse_reject_command(bad)


def test_redecision_status_payload():
    m = SurveyMachine()
    step = {"kind": "switched", "text": "zone 1 rejected; mission to zone 2 verified", "rejected_rank": 1,
            "zone_rank": 2, "source": "branch", "elapsed_s": 0.4, "by": "mqtt:r1", "ignored": "x"}
    body = json.loads(encode(redecision_payload(m.status, step, "uav1")))
    assert body["message"] == step["text"] and body["online"] is True and body["vehicle"] == "uav1"
    assert body["redecision"] == {k: v for k, v in step.items() if k != "ignored"}


@settings(max_examples=400, deadline=None)
@given(st.one_of(st.binary(max_size=300),
                 st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=20),
                              lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=12), ch, max_size=4),
                              max_leaves=12).map(lambda v: json.dumps(v).encode())))
def test_any_payload_is_either_a_valid_command_or_a_command_error(payload):
    """Hostile bytes never raise anything but CommandError, and an accepted command is in range."""
    for parse in (parse_survey_command, parse_cancel_command, parse_reject_command):
        try:
            cmd = parse(payload)
        except CommandError as exc:
            assert isinstance(exc, InputError) and len(str(exc)) < 400
            continue
        if parse is parse_survey_command:
            assert 0 < cmd.duration_s <= MAX_DURATION_S
            survey_request(cmd)  # the state machine accepts whatever the schema accepts


# ---------------------------------------------------------------------------------------------- payloads


def _finished_machine():
    m = SurveyMachine()
    m.submit(SurveyRequest(2.0, 0, upload=True, origin="mqtt", requester="mqtt:x"))
    m.progress(0.5, "capture 50%")
    m.advance(SurveyState.PROCESSING)
    m.advance(SurveyState.PLANNING)
    m.advance(SurveyState.UPLOADING)
    m.finish({"out": "/tmp/o", "capture": {"frames": 9}, "mission": {"items": 4}, "upload": {"ok": True},
              "elapsed_s": 3.2, "report": {"scale": {"s": 2.0}}}, "uploaded")
    return m


def test_status_and_offline_payloads():
    m = SurveyMachine()
    m.submit(SurveyRequest(2.0, 0, origin="mavlink", requester="255/190"))
    m.progress(0.5)
    d = status_payload(m.status, "uav1")
    assert d["state"] == "CAPTURING" and d["online"] and d["survey_id"] == 1 and d["progress"] == 0.15
    assert (d["origin"], d["requester"]) == ("mavlink", "255/190")
    assert json.loads(encode(d)) == d
    assert offline_payload("uav1") == {"vehicle": "uav1", "online": False, "state": "OFFLINE"}


def test_result_payload_summarises_report():
    st_done = _finished_machine().status
    pos = [[0, 0, 20], [3, 4, 20], [3, 4, 8]]
    report = {"scale": {"s": 1.1}, "selected_zone": 1, "timings_s": {"zones": 0.2},
              "zones": [{"rank": 0, "xyz": [1, 2, 3], "lat": 47.0, "lon": 8.0, "alt": 400.0, "T": 0.8,
                         "ugv_path_xy": [[0, 0]] * 50},
                        {"rank": 1, "xyz": [4, 5, 6], "lat": None, "lon": None, "alt": None, "T": float("nan")}],
              "trajectory": {"pos": pos, "vel": [[0, 0, 0], [3, 4, 0], [0, 0, -1]], "duration_s": 9.0,
                             "zone_rank": 1, "waypoints": [{}, {}]}}
    r = result_payload(st_done, report, "uav1")
    assert r["ok"] and r["survey_id"] == 1 and r["scale"] == {"s": 1.1} and r["selected_zone"] == 1
    assert r["zones"][0]["lat"] == 47.0 and "ugv_path_xy" not in r["zones"][0]
    assert r["trajectory"]["length_m"] == pytest.approx(5.0 + 12.0) and r["trajectory"]["max_speed_m_s"] == 5.0
    assert r["trajectory"]["waypoints"] == 2 and r["trajectory"]["end_enu_m"] == [3.0, 4.0, 8.0]
    assert r["upload"] == {"ok": True} and r["mission"] == {"items": 4} and r["capture"] == {"frames": 9}
    decoded = json.loads(encode(r))  # strict JSON: the NaN T became null
    assert decoded["zones"][1]["T"] is None
    # without a report (pipeline never ran) the daemon's own summary still fills in
    bare = result_payload(st_done, None, "uav1")
    assert bare["scale"] == {"s": 2.0} and bare["zones"] == [] and bare["trajectory"] is None


def test_zones_from_report_and_trajectory_edge_cases():
    z = zones_from_report({"selected_zone": 0, "zones": [{"rank": 0, "lat": 1.0, "lon": 2.0, "alt": 3.0},
                                                         {"rank": 1, "lat": None, "lon": None}]})
    assert z["type"] == "FeatureCollection" and len(z["features"]) == 1
    assert z["features"][0]["geometry"]["coordinates"] == [2.0, 1.0, 3.0]
    assert z["features"][0]["properties"]["selected"] is True
    assert zones_from_report({"zones": []}) is None and zones_from_report(None) is None
    assert trajectory_summary(None) is None
    assert trajectory_summary({"pos": [[1, 2]], "vel": [["a"]]})["note"] == "trajectory samples malformed"


def test_encode_is_strict_json():
    out = json.loads(encode({"a": float("inf"), "b": (1, 2), "c": Path("/x"), "d": [float("nan")]}))
    assert out == {"a": None, "b": [1, 2], "c": "/x", "d": [None]}


# ---------------------------------------------------------------------------------------------- backoff


def test_backoff_grows_caps_and_jitters():
    b = Backoff(0.5, 8.0, 2.0, 0.5)
    assert [b.delay(k, 0.0) for k in range(6)] == [0.5, 1.0, 2.0, 4.0, 8.0, 8.0]
    assert b.delay(3, 0.999999) == pytest.approx(2.0, rel=1e-5)  # at most half taken off
    rng = random.Random(3)
    ds = [b.delay(10, rng.random()) for _ in range(200)]
    assert 4.0 < min(ds) and max(ds) <= 8.0 and len(set(ds)) > 100  # jitter spreads reconnects out
    assert b.delay(10**9, 0.0) == 8.0
    with pytest.raises(ConfigError):
        Backoff(2.0, 1.0)
    with pytest.raises(ConfigError):
        Backoff(jitter=1.0)


# ---------------------------------------------------------------------------------------------- outbox


def _pub(topic, kind, n, retain=True):
    return Publication(topic, str(n).encode(), 1, retain, kind)


def test_outbox_keeps_every_transition_and_only_latest_progress():
    o = Outbox()
    t = _pub("s", "transition", 1)
    o.put(t)
    for k in range(50):
        o.put(_pub("s", "progress", k))
    o.put(_pub("r", "reply", 0, retain=False))
    o.put(_pub("s", "progress", 99))
    assert [(p.kind, p.payload) for p in o] == [("transition", b"1"), ("reply", b"0"), ("progress", b"99")]
    o.put(_pub("s", "transition", 2))  # supersedes the queued progress
    assert [p.payload for p in o] == [b"1", b"0", b"2"]
    head = o.peek()
    o.done(head)
    o.done(head)  # idempotent
    assert [p.payload for p in o] == [b"0", b"2"]


def test_outbox_compact_keeps_newest_per_retained_topic():
    o = Outbox()
    for p in (_pub("s", "transition", 1), _pub("res", "result", 1), _pub("rep", "reply", 1, False),
              _pub("s", "transition", 2), _pub("rep", "reply", 2, False), _pub("s", "transition", 3)):
        o.put(p)
    o.compact()
    assert [(p.topic, p.payload) for p in o] == [("res", b"1"), ("rep", b"1"), ("rep", b"2"), ("s", b"3")]


def test_outbox_bounded():
    o = Outbox(max_items=10)
    for k in range(25):
        o.put(_pub("r", "reply", k, False))
    assert len(o) == 10 and o.dropped == 15 and o.peek().payload == b"15"
