"""MCAP flight log: round trip through a Bus, schemas, NaN, metadata, and logs cut short by a crash."""

from __future__ import annotations

import dataclasses
import gc
import inspect
import json
import math
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
import typing
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from autopilot import msgs
from autopilot.bus import Bus
from autopilot.logging.flight_log import NOT_LOGGED, FlightLog
from autopilot.logging.reader import LogError, read_log

REPO = Path(__file__).resolve().parents[1]

MESSAGE_TYPES = [
    obj
    for obj in vars(msgs).values()
    if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == msgs.__name__
]
# Contract topics where DESIGN.md names one; every other message type gets a test topic.
TOPICS = {
    msgs.ReferenceHorizon: "/reference/horizon",
    msgs.ActivePlan: "/navigator/plan",
    msgs.Reference: "/reference",
    msgs.ControlInput: "/control/input",
    msgs.Power: "/power",
    msgs.SolverStatus: "/nmpc/status",
    msgs.MissionProgress: "/mission/current",
    msgs.Event: "/events",
}


LOGGED_TYPES = [cls for cls in MESSAGE_TYPES if TOPICS.get(cls) not in NOT_LOGGED]


def topics_of(cls: type) -> list[str]:
    if cls is msgs.VehicleState:  # two topics, one schema
        return ["/vehicle/truth", "/estimator/state"]
    return [TOPICS.get(cls, f"/test/{cls.__name__}")]


def sample_value(tp: typing.Any, i: int) -> typing.Any:
    """A value of annotation `tp` that varies with i and needs full float precision to round-trip."""
    if tp is float:
        return i / 3 - 1e-7 * i * i
    if tp is bool:
        return i % 2 == 0
    if tp is int:
        return i * 7 - 3
    if tp is str:
        return f"s{i} ü"  # non-ASCII survives
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:  # any length: take five
            args = (args[0],) * 5
        return tuple(sample_value(a, i + k) for k, a in enumerate(args))
    if dataclasses.is_dataclass(tp):  # a message field that is itself a record (MissionItem)
        hints = typing.get_type_hints(tp)
        return tp(**{f.name: sample_value(hints[f.name], i + k) for k, f in enumerate(dataclasses.fields(tp))})
    raise TypeError(f"no sample for {tp!r}")


def sample(cls: type, i: int, t: float) -> typing.Any:
    hints = typing.get_type_hints(cls)
    values = {f.name: sample_value(hints[f.name], i) for f in dataclasses.fields(cls)}
    values["t"] = t
    return cls(**values)


def as_json_values(msg: typing.Any) -> dict[str, typing.Any]:
    """What a message should decode to: tuples as lists, non-finite floats as None."""

    def conv(v: typing.Any) -> typing.Any:
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        return v

    return {f.name: conv(getattr(msg, f.name)) for f in dataclasses.fields(msg)}


def write_flight(path: Path, seconds: float, metadata: dict[str, str] | None = None) -> dict[str, list]:
    """Every message type on its topics at 100 Hz of sim time; returns what was published."""
    bus = Bus()
    published: dict[str, list] = {}
    with FlightLog(path, metadata or {"vehicle": "x500"}) as log:
        log.attach(bus)
        for k in range(round(seconds * 100)):
            for j, cls in enumerate(LOGGED_TYPES):
                for topic in topics_of(cls):
                    msg = sample(cls, k + j, k * 0.01)
                    bus.publish(topic, msg)
                    published.setdefault(topic, []).append(msg)
    return published


# --- a validator for the subset of JSON Schema that autopilot.logging.schema emits ------------------

_KEYWORDS = {"$schema", "title", "type", "properties", "required", "additionalProperties", "items",
             "prefixItems", "minItems", "maxItems", "minimum", "maximum", "oneOf", "const"}
# Annotations only: they never make a value invalid (Foxglove's schemas carry them)
_ANNOTATIONS = {"description", "$comment", "contentEncoding"}


def _is_type(v: typing.Any, kind: str) -> bool:
    if kind == "null":
        return v is None
    if kind == "boolean":
        return isinstance(v, bool)
    if isinstance(v, bool):  # bool is an int subclass but never a JSON number
        return False
    if kind == "integer":
        return isinstance(v, int) or (isinstance(v, float) and v.is_integer())
    if kind == "number":
        return isinstance(v, (int, float))
    return isinstance(v, {"string": str, "array": list, "object": dict}[kind])


def validate(value: typing.Any, schema: typing.Any, where: str = "$") -> None:
    """Raise AssertionError naming the offending path if `value` does not match `schema`."""
    if schema is True:
        return
    assert schema is not False, f"{where}: no value allowed here"
    unknown = set(schema) - _KEYWORDS - _ANNOTATIONS
    assert not unknown, f"{where}: validator does not implement {unknown}"  # never ignore a rule
    if "const" in schema:
        assert value == schema["const"] and type(value) is type(schema["const"]), f"{where}: {value!r} != const"
    if "oneOf" in schema:
        matches = 0
        for option in schema["oneOf"]:
            try:
                validate(value, option, where)
                matches += 1
            except AssertionError:
                pass
        assert matches == 1, f"{where}: {value!r} matches {matches} of oneOf"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        assert value >= schema.get("minimum", -math.inf), f"{where}: {value!r} below minimum"
        assert value <= schema.get("maximum", math.inf), f"{where}: {value!r} above maximum"
    if "type" in schema:
        kinds = [schema["type"]] if isinstance(schema["type"], str) else schema["type"]
        assert any(_is_type(value, k) for k in kinds), f"{where}: {value!r} is not {kinds}"
    if isinstance(value, dict):
        for name in schema.get("required", ()):
            assert name in value, f"{where}: missing {name!r}"
        props = schema.get("properties", {})
        for name, v in value.items():
            if name in props:
                validate(v, props[name], f"{where}.{name}")
            else:
                validate(v, schema.get("additionalProperties", True), f"{where}.{name}")
    if isinstance(value, list):
        assert len(value) >= schema.get("minItems", 0), f"{where}: fewer than minItems"
        assert len(value) <= schema.get("maxItems", math.inf), f"{where}: more than maxItems"
        prefix = schema.get("prefixItems", [])
        for i, item in enumerate(value):
            validate(item, prefix[i] if i < len(prefix) else schema.get("items", True), f"{where}[{i}]")


# --- round trip ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list]]:
    path = tmp_path_factory.mktemp("log") / "flight.mcap"
    return path, write_flight(path, 3.0, {"vehicle": "x500", "note": "héllo = 1; two words"})


def test_all_message_types_round_trip(flight: tuple[Path, dict[str, list]]) -> None:
    path, published = flight
    log = read_log(path)
    assert not log.truncated and log.error is None
    assert log.library.startswith("foxglove-sdk-python/")  # the writer (flight_log.py)
    assert set(log.topics) == set(published)
    for topic, sent in published.items():
        assert log.topics[topic] == [as_json_values(m) for m in sent], topic
        info = log.channels[topic]
        assert (info.message_encoding, info.schema_encoding) == ("json", "jsonschema")
        assert info.schema_name == type(sent[0]).__name__



def test_vehicle_status_is_logged_when_a_field_besides_its_time_changes(tmp_path: Path) -> None:
    """/vehicle/status comes every sensor step; a record is written only when armed, flying, state or
    mode differ from the last one written (going back to an earlier status is a change too)."""
    bus, path = Bus(), tmp_path / "status.mcap"
    steps = [(False, False, "idle", "READY")] * 3 + [(True, False, "idle", "READY")] * 2 + \
        [(True, True, "takeoff", "TAKEOFF"), (True, True, "takeoff", "TAKEOFF"), (True, True, "mission", "TAKEOFF"),
         (True, True, "mission", "MISSION"), (True, False, "idle", "READY"), (True, False, "idle", "READY")]
    with FlightLog(path) as log:
        log.attach(bus)
        for k, fields in enumerate(steps):
            bus.publish("/vehicle/status", msgs.VehicleStatus(k * 0.0025, *fields))
    logged = read_log(path).topics["/vehicle/status"]
    assert [r["t"] for r in logged] == [0.0, 3 * 0.0025, 5 * 0.0025, 7 * 0.0025, 8 * 0.0025, 9 * 0.0025]
    assert [(r["armed"], r["flying"], r["state"], r["mode"]) for r in logged] == \
        [steps[k] for k in (0, 3, 5, 7, 8, 9)]


def test_metadata_round_trip(flight: tuple[Path, dict[str, list]]) -> None:
    expected = {"quadpilot": {"vehicle": "x500", "note": "héllo = 1; two words"}}
    assert read_log(flight[0]).metadata == expected


def test_every_message_validates_against_its_channel_schema(
    flight: tuple[Path, dict[str, list]],
) -> None:
    log = read_log(flight[0])
    for topic, messages in log.topics.items():
        schema = log.channels[topic].schema
        assert schema is not None and schema["title"] == log.channels[topic].schema_name
        for m in messages:
            validate(m, schema, topic)


def test_validator_rejects_what_it_should() -> None:
    schema = {
        "type": "object",
        "properties": {"v": {"type": "array", "items": {"type": ["number", "null"]}, "minItems": 3,
                             "maxItems": 3}, "n": {"type": "integer"}},
        "required": ["v", "n"],
        "additionalProperties": False,
    }
    validate({"v": [1, None, 2.5], "n": 3}, schema)
    bad_values = [
        {"v": [1, 2], "n": 3},
        {"v": [1, 2, 3, 4], "n": 3},
        {"v": [1, "x", 3], "n": 3},
        {"v": [1, 2, 3], "n": True},
        {"v": [1, 2, 3]},
        {"v": [1, 2, 3], "n": 1, "extra": 0},
    ]
    enum = {"oneOf": [{"const": 0}, {"const": 1}], "type": "integer", "minimum": 0, "maximum": 1}
    validate(1, enum)
    for bad in (2, -1, 1.5, True, "1"):
        with pytest.raises(AssertionError):
            validate(bad, enum)
    for bad in bad_values:
        with pytest.raises(AssertionError):
            validate(bad, schema)


def test_schemas_are_valid_draft_2020_12_per_jsonschema(flight: tuple[Path, dict[str, list]]) -> None:
    import jsonschema  # in the test extra: the cross-check of the validator above always runs
    log = read_log(flight[0])
    for topic, messages in log.topics.items():
        validator = jsonschema.Draft202012Validator(log.channels[topic].schema)
        validator.check_schema(validator.schema)
        for m in messages[:20]:
            validator.validate(m)


def test_mcap_summary_and_times_for_standard_readers(flight: tuple[Path, dict[str, list]]) -> None:
    """The finished file has a summary (seekable, indexed) and log_time = publish_time = sim time ns."""
    with open(flight[0], "rb") as f:
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        assert header.profile == "" and header.library.startswith("foxglove-sdk-python/")
        assert summary is not None and summary.statistics is not None
        # One schema per message type, although VehicleState is on two topics
        names = sorted(s.name for s in summary.schemas.values())
        assert names == sorted(c.__name__ for c in LOGGED_TYPES)
        assert summary.statistics.message_count == sum(len(v) for v in flight[1].values())
        for _schema, channel, message in reader.iter_messages(topics=["/power"]):
            t = float(message.data.split(b'"t":', 1)[1].split(b",", 1)[0])
            assert message.log_time == message.publish_time == round(t * 1e9)


def test_nan_and_inf_become_null_and_array_nan(tmp_path: Path) -> None:
    path = tmp_path / "nan.mcap"
    with FlightLog(path, {}) as log:
        q, zero = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        bad = msgs.VehicleState(0.0, (math.nan, 1.0, 2.0), zero, q, (0.0, -math.inf, 0.0))
        log.write("/vehicle/truth", bad)
        log.write("/vehicle/truth", msgs.VehicleState(0.01, (0.5, 1.0, 2.0), zero, q, zero))
        log.write("/power", msgs.Power(0.0, math.nan, 1.0, math.inf, 2.0))
    out = read_log(path)
    truth = out.topics["/vehicle/truth"]
    assert truth[0]["position"] == [None, 1.0, 2.0] and truth[0]["angular_velocity"] == [0.0, None, 0.0]
    assert out.topics["/power"] == [{"t": 0.0, "power_eq8": None, "shaft_power_w": 1.0,
                                     "energy_eq8": None, "energy_j": 2.0}]
    pos = out.array("/vehicle/truth", "position")
    assert pos.shape == (2, 3) and np.isnan(pos[0, 0]) and pos[1, 0] == 0.5
    assert np.isnan(out.array("/power", "power_eq8")).all()
    for topic, messages in out.topics.items():
        for m in messages:
            validate(m, out.channels[topic].schema, topic)


def test_array_shapes_and_kinds(flight: tuple[Path, dict[str, list]]) -> None:
    log = read_log(flight[0])
    n = len(log.topics["/control/input"])
    assert log.array("/control/input", "t").shape == (n,)
    assert log.array("/control/input", "t").dtype == np.float64
    assert log.array("/control/input", "rotor_speed_rad_s").shape == (n, 4)
    assert log.array("/control/input", "controller").dtype.kind == "U"
    assert log.array("/test/ActuatorCommand", "armed").dtype == bool
    np.testing.assert_array_equal(log.array("/power", "t"), [m.t for m in flight[1]["/power"]])
    with pytest.raises(KeyError, match="no topic"):
        log.array("/nope", "t")
    with pytest.raises(KeyError, match="no field"):
        log.array("/power", "nope")


def test_array_is_a_new_array_each_call_and_follows_its_topic(flight: tuple[Path, dict[str, list]]) -> None:
    log = read_log(flight[0])
    first = log.array("/power", "t")
    first[:] = -1.0  # the caller's to change
    again = log.array("/power", "t")
    np.testing.assert_array_equal(again, [m.t for m in flight[1]["/power"]])
    log.topics["/power"].append({**log.topics["/power"][-1], "t": 99.0})
    assert log.array("/power", "t")[-1] == 99.0 and len(log.array("/power", "t")) == len(again) + 1
    log.topics["/power"] = log.topics["/power"][:2]
    assert len(log.array("/power", "t")) == 2


@pytest.mark.parametrize("enabled", [True, False])
def test_reading_leaves_the_garbage_collector_as_it_was(flight: tuple[Path, dict[str, list]], tmp_path: Path,
                                                         enabled: bool) -> None:
    was = gc.isenabled()
    (tmp_path / "bad.mcap").write_bytes(b"not MCAP")
    try:
        gc.enable() if enabled else gc.disable()
        assert read_log(flight[0]).topics["/power"]
        assert gc.isenabled() is enabled
        with pytest.raises(LogError):
            read_log(tmp_path / "bad.mcap")
        assert gc.isenabled() is enabled
    finally:
        gc.enable() if was else gc.disable()


def test_attachment_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "att.mcap"
    with FlightLog(path, {}) as log:
        log.write("/power", msgs.Power(2.5, 1.0, 1.0, 1.0, 1.0))
        log.add_attachment("mission.plan", b'{"items": []}', "application/json")
    (att,) = read_log(path).attachments
    assert (att.name, att.media_type, att.data, att.log_time_ns) == (
        "mission.plan", "application/json", b'{"items": []}', 2_500_000_000)


def test_close_is_idempotent_and_late_writes_are_dropped(tmp_path: Path) -> None:
    path = tmp_path / "close.mcap"
    log = FlightLog(path, {})
    log.write("/power", msgs.Power(0.0, 1.0, 1.0, 1.0, 1.0))
    log.close()
    log.close()
    log.write("/power", msgs.Power(0.1, 1.0, 1.0, 1.0, 1.0))  # e.g. a bus still publishing at shutdown
    assert log.closed
    out = read_log(path)
    assert not out.truncated and len(out.topics["/power"]) == 1


def _file_order(path: Path) -> tuple[list, list]:
    """The messages as they lie in the file (topic, log_time, bytes) and the chunks' time spans."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]
        chunks = [(c.message_start_time, c.message_end_time) for c in reader.get_summary().chunk_indexes]
    return messages, chunks


def test_a_drained_log_is_the_file_a_log_written_at_each_publication_would_be(tmp_path: Path) -> None:
    """Publications only queue; the loop's drain after each step encodes them and cuts the chunks
    (chunk due: after the first message at or past the period). The file is the same message for
    message and chunk for chunk as one whose caller never drains (its publications cut the chunks),
    including the Foxglove topics formatted at the drain and records written directly in between."""
    from autopilot.geometry import DEFAULT_HOME, LocalProjection
    from autopilot.logging import foxglove

    files = []
    for drained in (False, True):
        bus, path = Bus(), tmp_path / f"drained{drained}.mcap"
        with FlightLog(path, {}) as log:
            log.attach(bus)
            foxglove.FoxgloveAdapter(log, LocalProjection(*DEFAULT_HOME)).attach(bus)
            frames = log.json_channel("/frames", "foxglove.Log", foxglove.SCHEMAS["foxglove.Log"])
            for k in range(1300):  # 3.25 s of 400 Hz steps
                t = k * 0.0025
                log.write_encoded(frames, log.time_ns(t), b'{"k":%d}' % k)
                bus.publish("/vehicle/truth", state(t))
                bus.publish("/estimator/state", state(t))
                bus.publish("/vehicle/status", msgs.VehicleStatus(t, k > 600, k > 600, "idle", "READY"))
                if drained:
                    log.drain()
        files.append(_file_order(path))
    (messages, chunks), (drained_messages, drained_chunks) = files
    assert drained_messages == messages and drained_chunks == chunks
    assert len(chunks) >= 4 and {"/pose/truth", "/tf", "/pose/estimate", "/vehicle/status"} <= {m[0] for m in messages}


def test_one_message_on_two_topics_and_a_message_changed_between_drains(tmp_path: Path) -> None:
    """The drain encodes a message published on two topics once (the truth configuration's state on
    /vehicle/truth and /estimator/state): both records are its own. A message object changed after
    a drain (a mutable dataclass: nothing in autopilot.msgs) is encoded again at the next."""

    @dataclasses.dataclass
    class Mutable:
        t: float
        x: float

    bus, path = Bus(), tmp_path / "twice.mcap"
    with FlightLog(path, {}) as log:
        log.attach(bus)
        a, b = state(0.0), state(0.0025)
        for topic in ("/vehicle/truth", "/estimator/state"):
            bus.publish(topic, a)
        bus.publish("/vehicle/truth", b)
        bus.publish("/estimator/state", msgs.VehicleState(0.0025, (9.0, 9.0, 9.0), b.velocity, b.quaternion,
                                                          b.angular_velocity))
        m = Mutable(0.005, 1.0)
        bus.publish("/test/mutable", m)
        log.drain()
        m.t, m.x = 0.0075, 2.0
        bus.publish("/test/mutable", m)
        log.drain()
    out = read_log(path).topics
    assert [r["position"] for r in out["/vehicle/truth"]] == [list(a.position), list(b.position)]
    assert [r["position"] for r in out["/estimator/state"]] == [list(a.position), [9.0, 9.0, 9.0]]
    assert out["/test/mutable"] == [{"t": 0.005, "x": 1.0}, {"t": 0.0075, "x": 2.0}]


@pytest.mark.parametrize("value", [np.float64(0.1), np.float32(0.1), np.int64(3), np.bool_(True),
                                   np.array([0.1, np.nan]), np.array([1, 2], dtype=np.int32),
                                   (np.float64(1e-5), 2.0), [np.float32(1.5)], math.inf, 1e16, "ü"])
def test_json_without_options_first_is_the_same_json(value: typing.Any) -> None:
    """to_json_bytes tries orjson without its numpy options first: what only they encode raises
    there and takes them; everything else comes out the same either way."""
    import orjson

    from autopilot.logging.schema import _default, to_json_bytes

    @dataclasses.dataclass(frozen=True)
    class Holder:
        t: float
        v: typing.Any

    msg = Holder(0.5, value)
    assert to_json_bytes(msg) == orjson.dumps(msg, default=_default, option=orjson.OPT_SERIALIZE_NUMPY)


def test_a_publication_the_log_cannot_take_is_said_at_the_drain_after_the_rest(tmp_path: Path) -> None:
    bus, path = Bus(), tmp_path / "bad.mcap"
    log = FlightLog(path, {})
    log.attach(bus)
    bus.publish("/power", msgs.Power(0.0, 1.0, 1.0, 1.0, 1.0))
    log.drain()
    bus.publish("/power", msgs.Event(0.0025, "info", "not a Power"))  # a topic's type changed
    bus.publish("/vehicle/truth", state(0.0025))
    with pytest.raises(TypeError, match="/power"):
        log.drain()
    log.close()
    out = read_log(path)
    assert not out.truncated and len(out.topics["/power"]) == 1 and len(out.topics["/vehicle/truth"]) == 1


def test_a_topic_keeps_its_type(tmp_path: Path) -> None:
    with FlightLog(tmp_path / "type.mcap", {}) as log:
        log.write("/power", msgs.Power(0.0, 1.0, 1.0, 1.0, 1.0))
        with pytest.raises(TypeError, match="/power"):
            log.write("/power", msgs.Event(0.0, "info", "x"))


# --- files that are not (whole) logs ---------------------------------------------------------------


def test_not_mcap_raises_one_line_log_error(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_bytes(b"this is not an MCAP file\n" * 10)
    with pytest.raises(LogError) as err:
        read_log(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("size", [0, 5])
def test_file_cut_inside_the_magic_is_truncated_not_an_error(tmp_path: Path, size: int) -> None:
    path = tmp_path / "tiny.mcap"
    path.write_bytes(b"\x89MCAP0\r\n"[:size])
    out = read_log(path)
    assert out.truncated and out.topics == {}


def test_log_cut_at_60_percent(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    published = write_flight(full, 10.0)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    log = read_log(cut)
    assert log.truncated and log.error
    assert log.metadata == {"quadpilot": {"vehicle": "x500"}}
    for topic, got in log.topics.items():  # each topic: an unbroken prefix of what was published
        assert got == [as_json_values(m) for m in published[topic][: len(got)]], topic
    # Chunks are cut every sim second, so at most about a second is lost beyond the cut itself
    assert log.topics["/power"][-1]["t"] >= 0.6 * 10.0 - 1.5


def test_log_cut_anywhere_never_raises(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    published = write_flight(full, 2.5)
    expected = {topic: [as_json_values(m) for m in sent] for topic, sent in published.items()}
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    last = -1
    # ~200 cuts spread over the file, and every cut in the footer and closing magic
    sizes = {*range(0, len(data), max(1, len(data) // 200)), *range(len(data) - 40, len(data))}
    for size in sorted(sizes):
        cut.write_bytes(data[:size])
        log = read_log(cut)
        assert log.truncated, size
        n = len(log.topics.get("/power", []))
        assert n >= last, size  # more bytes never give fewer messages
        last = n
        for topic, got in log.topics.items():
            assert got == expected[topic][: len(got)], (size, topic)
    assert last == len(expected["/power"])  # data section complete once only the summary is missing


# --- crash safety ------------------------------------------------------------------------------------


def state(t: float) -> msgs.VehicleState:
    return msgs.VehicleState(t, (t, 2 * t, 3.0), (1.0, 2.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.1))


def test_sim_time_flush_puts_chunks_on_disk(tmp_path: Path) -> None:
    """Writing 30 s of sim time in a fraction of a wall second: the open file already holds all but
    the last sim second."""
    path = tmp_path / "open.mcap"
    with FlightLog(path, {}) as log:
        for k in range(3000):
            log.write("/vehicle/truth", state(k * 0.01))
        on_disk = read_log(path)  # read while the writer is still open
        assert on_disk.truncated
        assert on_disk.topics["/vehicle/truth"][-1]["t"] >= 29.99 - 1.0


def test_wall_clock_flush_while_nothing_is_published(tmp_path: Path) -> None:
    """A loop that stalls (sim time stops) still gets its last messages on disk within a period."""
    path = tmp_path / "stall.mcap"
    with FlightLog(path, {}, flush_period_s=0.2) as log:
        for k in range(10):
            log.write("/vehicle/truth", state(k * 0.01))  # 0.09 s of sim time: no sim-time flush
        time.sleep(0.5)
        assert len(read_log(path).topics["/vehicle/truth"]) == 10


CHILD = textwrap.dedent(
    """
    import sys, time
    from autopilot import msgs
    from autopilot.bus import Bus
    from autopilot.logging.flight_log import FlightLog

    bus = Bus()
    log = FlightLog(sys.argv[1], {"run": "sigkill"})
    log.attach(bus)
    print("ready", flush=True)
    start = time.perf_counter()
    k = 0
    while True:
        t = k * 0.01  # 100 Hz of sim time
        bus.publish("/vehicle/truth", msgs.VehicleState(t, (t, 0.0, 1.0), (1.0, 0.0, 0.0),
                                                        (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
        bus.publish("/power", msgs.Power(t, 1.0, 2.0, t, 2.0 * t))
        print(k, flush=True)  # the step whose messages FlightLog.write has returned from
        k += 1
        time.sleep(max(0.0, start + k * 0.001 - time.perf_counter()))  # sim time runs 10x wall
    """
)


def test_sigkill_while_writing(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready and proc.stdout.readline() == "ready\n", proc.stderr.read() if proc.poll() else ""
        time.sleep(2.0)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=10)
    steps = [int(line) for line in out.splitlines(keepends=True) if line.endswith("\n")]
    t_kill = steps[-1] * 0.01
    assert t_kill > 5.0, f"child barely ran: {err}"

    log = read_log(path)
    assert log.truncated
    assert log.metadata == {"quadpilot": {"run": "sigkill"}}
    t = log.array("/vehicle/truth", "t")
    np.testing.assert_allclose(t, np.arange(len(t)) * 0.01)  # no gaps
    assert t[-1] >= t_kill - 1.0, (t[-1], t_kill)


# --- cost ----------------------------------------------------------------------------------------------


def test_write_cost(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A 65 s flight: five topics at 100 Hz and the IMU at 500 Hz. Prints the cost; asserts nothing
    about time (machines differ), only that it all arrived."""
    bus = Bus()
    per_tick = [
        ("/vehicle/truth", state(0.0)),
        ("/estimator/state", state(0.0)),
        ("/reference", msgs.Reference(0.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), 0.7)),
        ("/control/input",
         msgs.ControlInput(0.0, 14.7, (0.01, -0.02, 0.003), (812.3, 809.1, 815.9, 811.0), "nmpc",
                           (3.3, 3.27, 3.33, 3.29), (3.3, 3.27, 3.33, 3.29), (False,) * 4)),
        ("/power", msgs.Power(0.0, 3012.5, 245.1, 1000.25, 81.3)),
    ]
    imu = msgs.ImuSample(0.0, (0.12, -0.03, 9.79), (0.001, -0.002, 0.0005))
    # Build messages first so that only publish + log is timed
    schedule = []
    for k in range(65 * 500):
        t = k * 0.002
        schedule.append(("/imu", dataclasses.replace(imu, t=t)))
        if k % 5 == 0:
            schedule += [(topic, dataclasses.replace(m, t=t)) for topic, m in per_tick]
    path = tmp_path / "bench.mcap"
    with FlightLog(path, {}) as log:
        log.attach(bus)
        start = time.perf_counter()
        for topic, m in schedule:
            bus.publish(topic, m)
        elapsed = time.perf_counter() - start
    per_msg_us = elapsed / len(schedule) * 1e6
    core_pct = elapsed / 65.0 * 100  # share of one core if the flight ran in real time
    with capsys.disabled():
        print(
            f"\nFlightLog.write: {len(schedule)} msgs, {per_msg_us:.1f} us/msg, "
            f"{core_pct:.2f}% of a core at real time, {os.path.getsize(path) / 1e6:.2f} MB"
        )
    log = read_log(path)
    assert sum(len(v) for v in log.topics.values()) == len(schedule)


# --- Foxglove topics, raw MAVLink, recovery ------------------------------------------------------------

from dataclasses import dataclass  # noqa: E402

from autopilot.geometry import DEFAULT_HOME, LocalProjection  # noqa: E402
from autopilot.logging import foxglove  # noqa: E402
from autopilot.logging.mavlink_log import MavlinkRecorder  # noqa: E402
from autopilot.logging.recover import recover  # noqa: E402
from autopilot.mavlink.ports import ports  # noqa: E402
from autopilot.navigator import Plan, Segment  # noqa: E402


@dataclass(frozen=True)
class Prediction:  # what the lead may publish on /nmpc/prediction: a flat positions array
    t: float
    positions: tuple[float, ...]


def two_leg_plan() -> Plan:
    return Plan([Segment(0.0, 2.0, (0.0, 0.0, 0.0), (0.0, 0.0, 2.0), 0.0, 0, "takeoff"),
                 Segment(2.0, 4.0, (0.0, 0.0, 2.0), (2.0, 0.0, 2.0), 0.0, 1, "mission")],
                {0: 2.0, 1: 4.0}, 0.0, (0.0, 0.0, 0.0), 0.0)


class FakeMavlink:
    """Just what MavlinkRecorder reads of a pymavlink message."""

    def __init__(self, name: str, seq: int, text: bytes = b"", severity: int = 6) -> None:
        self.name, self.seq, self.text, self.severity = name, seq, text, severity

    def get_type(self) -> str:
        return self.name

    def get_msgId(self) -> int:  # noqa: N802 (pymavlink's name)
        return 253 if self.name == "STATUSTEXT" else 107

    def get_srcSystem(self) -> int:  # noqa: N802
        return 1

    def get_srcComponent(self) -> int:  # noqa: N802
        return 200

    def get_seq(self) -> int:
        return self.seq


def fly_synthetic(path: Path, seconds: float = 3.0) -> None:
    """A bus with the autopilot's topics at their rates, the Foxglove adapter and a MAVLink tap."""
    bus = Bus()
    plan = two_leg_plan()
    clock = {"t": 0.0}
    with FlightLog(path, {"run": "synthetic"}) as log:
        log.attach(bus)
        adapter = foxglove.FoxgloveAdapter(log, LocalProjection(*DEFAULT_HOME))
        adapter.attach(bus)
        tap = MavlinkRecorder(log, "sim", lambda: clock["t"], adapter.statustext)
        bus.publish("/mission/current", msgs.MissionProgress(0.0, 0, 2, "takeoff"))
        bus.publish("/navigator/path", plan.path(0.0))
        for k in range(round(seconds * 400)):
            t = clock["t"] = k * 0.0025
            tap("rx", FakeMavlink("HIL_SENSOR", k % 256), b"\xfd" + bytes(20), ports(0).sim_address)
            s = state(t) if k != 10 else msgs.VehicleState(t, (math.nan, 0.0, 0.0), (0.0,) * 3,
                                                           (1.0, 0.0, 0.0, 0.0), (0.0,) * 3)
            bus.publish("/vehicle/truth", s)
            bus.publish("/estimator/state", s)
            if k % 8 == 0:
                bus.publish("/reference", plan.reference(t))
                bus.publish("/nmpc/prediction", Prediction(t, tuple(float(i) for i in range(63))))
        tap("rx", FakeMavlink("STATUSTEXT", 0, b"Low battery\x00\x00", severity=4), b"\xfd", ("127.0.0.1", 1))
        tap("rx", None, b"garbage" * 100, ("127.0.0.1", 9))
        bus.publish("/sensors/gnss", msgs.GnssFix(t, 47.0, 8.0, 500.0, (0.0, 0.0, 0.0), 3))
        bus.publish("/events", msgs.Event(t, "warning", "NMPC diverged"))


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("fox") / "fox.mcap"
    fly_synthetic(path)
    return path


def test_foxglove_topics_use_the_well_known_schema_names(synthetic: Path) -> None:
    log = read_log(synthetic)
    for topic, name in foxglove.TOPICS.items():
        assert log.channels[topic].schema_name == name, topic
        assert log.channels[topic].schema == foxglove.SCHEMAS[name]
    assert len(log.topics["/tf_static"]) == 1
    # Decimated to 50 Hz from 400 Hz truth, less the one NaN pose that is not drawn
    assert 145 <= len(log.topics["/tf"]) <= 150 and len(log.topics["/tf"]) == len(log.topics["/pose/truth"])
    tf = log.topics["/tf"][5]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("map", "base_link")
    assert tf["translation"]["x"] == pytest.approx(5 * 0.02) and tf["rotation"]["w"] == 1.0
    (path_update,) = log.topics["/mission/path"]
    (entity,) = path_update["entities"]
    assert [(p["x"], p["z"]) for p in entity["lines"][0]["points"]] == [(0.0, 0.0), (0.0, 2.0), (2.0, 2.0)]
    assert len(entity["spheres"]) == 2
    horizon = log.topics["/nmpc/horizon"][0]["entities"][0]["lines"][0]["points"]
    assert len(horizon) == 21 and horizon[1] == {"x": 3.0, "y": 4.0, "z": 5.0}
    assert log.topics["/gnss"][0]["latitude"] == 47.0
    assert log.topics["/location"][0]["latitude"] == pytest.approx(DEFAULT_HOME[0])
    levels = {(m["name"], m["message"], m["level"]) for m in log.topics["/log"]}
    assert levels == {("autopilot", "NMPC diverged", 3), ("sim:1/200", "Low battery", 3)}


def test_every_message_validates_and_timestamps_equal_log_time(synthetic: Path) -> None:
    log = read_log(synthetic)
    for topic, messages in log.topics.items():
        for m in messages:
            validate(m, log.channels[topic].schema, topic)
    with open(synthetic, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            body = json.loads(message.data)
            stamp = body.get("timestamp") or (body.get("entities") or [{}])[0].get("timestamp")
            if stamp is not None:
                assert stamp["sec"] * 10**9 + stamp["nsec"] == message.log_time, channel.topic
            else:
                assert round(body["t"] * 1e9) == message.log_time, channel.topic


@pytest.mark.parametrize("x", [0.1, -0.0, 1e-05, 1e16, 5e-324, 123456.789, -2.5e-300, 47.397742])
def test_foxglove_formats_are_the_json_of_their_messages(x: float) -> None:
    """The poses, the location fix and the horizon are %-formatted: the very text json gives for
    the message as a dict (the schema's field order, floats as json writes them)."""
    enc, t_ns = foxglove._encode, 12_345_678_901
    stamp = {"sec": 12, "nsec": 345_678_901}
    v = (x, -x, x / 3, 0.5, -0.5, x, 1.0)
    pose = {"position": dict(zip("xyz", v[:3])), "orientation": dict(zip("xyzw", v[3:]))}
    assert foxglove._pose_in_frame((t_ns, v)) == [
        enc({"timestamp": stamp, "frame_id": "map", "pose": pose}).encode()]
    assert foxglove._frame_transform((t_ns, v)) == [
        enc({"timestamp": stamp, "parent_frame_id": "map", "child_frame_id": "base_link",
             "translation": pose["position"], "rotation": pose["orientation"]}).encode()]
    assert foxglove._location_fix((t_ns, x, -x, np.float64(x / 7))) == [
        enc({"timestamp": stamp, "frame_id": "base_link", "latitude": x, "longitude": -x, "altitude": x / 7,
             "position_covariance": [0.0] * 9, "position_covariance_type": 0, "metadata": []}).encode()]
    flat = (x, 1, -x, 2.0, x * 3, np.float64(0.25))
    entity = foxglove._entity(t_ns, "nmpc_horizon", 300_000_000,
                              [foxglove._line(foxglove._points(flat), foxglove.HORIZON_COLOR, 3.0)])
    xyz = foxglove._finite_xyz(flat)
    assert foxglove._horizon_update((foxglove._horizon_format(300_000_000), t_ns, xyz)) == [
        enc({"deletions": [], "entities": [entity]}).encode()]
    assert foxglove._finite_xyz((x, math.nan, 0.0)) is None and foxglove._finite_xyz((math.inf, 0.0, 0.0)) is None


def test_raw_mavlink_frames_round_trip(synthetic: Path) -> None:
    import base64

    frames = read_log(synthetic).topics["/mavlink/sim"]
    assert len(frames) == 1200 + 2
    assert frames[3]["seq"] == 3 and frames[3]["name"] == "HIL_SENSOR" and frames[3]["compid"] == 200
    assert base64.b64decode(frames[0]["frame"]) == b"\xfd" + bytes(20)
    bad = frames[-1]
    assert (bad["name"], bad["msgid"]) == ("BAD_DATA", -1) and len(base64.b64decode(bad["frame"])) == 280


def test_a_sent_frame_is_recorded_from_its_bytes_as_it_was_sent(tmp_path: Path) -> None:
    """A frame the links send (one whole unsigned MAVLink 2 frame) is recorded from its bytes: the
    record the message's header gave when it was sent, also for a message packed again (a reply said
    again) before the drain. Other frames (signed, MAVLink 1, a fake) are recorded from the message."""
    import base64

    from pymavlink.dialects.v20 import common

    from autopilot.mavlink.link import pack

    packer = common.MAVLink(None, srcSystem=1, srcComponent=1)
    reply = common.MAVLink_hil_actuator_controls_message(5, [0.5] * 16, 1, 0)
    heartbeat = common.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
    path, peer = tmp_path / "tx.mcap", ("127.0.0.1", 4560)
    sent = []
    with FlightLog(path, {}) as log:
        tap = MavlinkRecorder(log, "sim", lambda: 0.25)
        for msg in (reply, heartbeat, reply):
            frame = pack(msg, packer)
            tap("tx", msg, frame, peer)
            sent.append((msg.get_type(), msg.get_msgId(), msg.get_seq(), frame))
        tap("tx", FakeMavlink("HIL_SENSOR", 7), b"\xfd" + bytes(20), peer)
        log.drain()
    records = read_log(path).topics["/mavlink/sim"]
    assert [(r["name"], r["msgid"], r["seq"], base64.b64decode(r["frame"])) for r in records[:3]] == sent
    assert [r["seq"] for r in records[:3]] == [0, 1, 2]
    assert all((r["t"], r["direction"], r["peer"], r["sysid"], r["compid"]) == (0.25, "tx", "127.0.0.1:4560", 1, 1)
               for r in records[:3])
    assert (records[3]["name"], records[3]["seq"], records[3]["compid"]) == ("HIL_SENSOR", 7, 200)


def test_recover_a_cut_log_gives_a_complete_indexed_file(synthetic: Path, tmp_path: Path) -> None:
    data = synthetic.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    before = read_log(cut)
    assert before.truncated
    out = tmp_path / "recovered.mcap"
    result = recover(cut, out)
    assert result.truncated and result.messages == sum(len(v) for v in before.topics.values())
    after = read_log(out)
    assert not after.truncated
    assert after.topics == before.topics and after.metadata == before.metadata
    assert {t: c.schema_name for t, c in after.channels.items()} == {t: c.schema_name for t, c in before.channels.items()}
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == result.messages
    # A complete file recovers to the same content
    again = tmp_path / "again.mcap"
    assert not recover(synthetic, again).truncated
    assert read_log(again).topics == read_log(synthetic).topics
    with pytest.raises(LogError, match="different output"):
        recover(out, out)


def test_json_channel_and_write_keep_their_topics_apart(tmp_path: Path) -> None:
    with FlightLog(tmp_path / "mixed.mcap", {}) as log:
        ch = log.json_channel("/x", "foxglove.Log", foxglove.SCHEMAS["foxglove.Log"])
        assert log.json_channel("/x", "foxglove.Log", {}) is ch
        with pytest.raises(TypeError):
            log.write("/x", msgs.Event(0.0, "info", "x"))
        log.write("/power", msgs.Power(0.0, 1.0, 1.0, 1.0, 1.0))
        with pytest.raises(TypeError):
            log.json_channel("/power", "foxglove.Log", {})
    assert log.time_ns(math.nan) is None and log.time_ns(-1.0) is None and log.time_ns(1.5) == 1_500_000_000


def test_adapter_and_tap_cost(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Per-message cost of what this issue adds to a flight's logging: the Foxglove adapter on
    400 Hz truth/estimate and 50 Hz reference, and the MAVLink tap for ~1,200 frames per second.
    Prints the figures; asserts only that everything arrived."""
    seconds = 10.0
    n = round(seconds * 400)
    bus = Bus()
    states = [state(k * 0.0025) for k in range(n)]
    refs = [msgs.Reference(k * 0.0025, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), 0.5) for k in range(n)]
    sensor = FakeMavlink("HIL_SENSOR", 0)
    frame = bytes(74)
    clock = {"t": 0.0}
    with FlightLog(tmp_path / "cost.mcap", {}) as log:
        adapter = foxglove.FoxgloveAdapter(log, LocalProjection(*DEFAULT_HOME))
        adapter.attach(bus)
        start = time.perf_counter()
        for k in range(n):
            bus.publish("/vehicle/truth", states[k])
            bus.publish("/estimator/state", states[k])
            if k % 8 == 0:
                bus.publish("/reference", refs[k])
        fox = time.perf_counter() - start
        tap = MavlinkRecorder(log, "sim", lambda: clock["t"])
        start = time.perf_counter()
        for k in range(3 * n):
            clock["t"] = k * 0.0025 / 3
            tap("rx", sensor, frame, ports(0).sim_address)
        raw = time.perf_counter() - start
    written = {t: len(v) for t, v in read_log(tmp_path / "cost.mcap").topics.items()}
    assert written["/mavlink/sim"] == 3 * n and written["/pose/reference"] == n // 8
    with capsys.disabled():
        print(f"\nFoxglove adapter: {fox / seconds * 1e3:.2f} ms per sim second "
              f"({fox / (2 * n + n // 8) * 1e6:.2f} us per bus message in, "
              f"{sum(v for t, v in written.items() if not t.startswith('/mavlink')) / seconds:.0f} msgs/s out); "
              f"MAVLink tap: {raw / (3 * n) * 1e6:.2f} us per frame, {raw / seconds * 1e3:.2f} ms per sim second")


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_a_messages_fast_init_is_dataclasss(cls):
    """msgs.frozen replaces dataclass's frozen __init__ by one that sets the slots through their
    descriptors: the same signature (names, order, defaults) as dataclass's own, every field set from
    positions or keywords, and the instance still frozen, comparable and replaceable."""
    fields = dataclasses.fields(cls)
    reference = dataclasses.make_dataclass(
        cls.__name__, [(f.name, f.type) if f.default is dataclasses.MISSING else
                       (f.name, f.type, dataclasses.field(default=f.default)) for f in fields], frozen=True)
    def parameters(c):
        return [(p.name, p.kind, repr(p.default)) for p in inspect.signature(c).parameters.values()]
    assert parameters(cls) == parameters(reference)
    values = [object() for _ in fields]
    by_position, by_keyword = cls(*values), cls(**{f.name: v for f, v in zip(fields, values)})
    assert [getattr(by_position, f.name) for f in fields] == values and by_keyword == by_position
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(by_position, fields[0].name, None)
    assert getattr(dataclasses.replace(by_position, **{fields[0].name: 1.5}), fields[0].name) == 1.5
    required = [f for f in fields if f.default is dataclasses.MISSING]
    short = cls(*values[:len(required)])  # the defaults are dataclass's (repr: NaN defaults compare)
    assert repr([getattr(short, f.name) for f in fields[len(required):]]) == repr(
        [f.default for f in fields[len(required):]])
