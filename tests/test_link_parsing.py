"""The links' parsing and packing (autopilot/mavlink/link.py) against pymavlink's own: the same messages,
field for field and byte for byte, for every frame a lockstep link carries, and garbage contained; and
how a lockstep peer waits (Waiter)."""

from __future__ import annotations

import math
import socket
import time

import pytest

from autopilot.mavlink.link import Encoder, View, Waiter, mavlink, pack, parse_datagram

NAN = math.nan


def _messages():
    return [
        mavlink.MAVLink_hil_state_quaternion_message(123456, [0.9, 0.1, -0.2, 0.3], 0.1, -0.2, 0.3, 473977418,
                                                     85455939, 488123, -12, 34, -56, 0, 0, 1, -2, 1003),
        mavlink.MAVLink_odometry_message(2500, 1, 1, 1.5, -2.25, -3.0, [1.0, 0.0, 0.0, 0.0], 0.5, 0.25, -0.125,
                                         0.01, 0.02, 0.03, [NAN] * 21, [NAN] * 21, 0, 0, 100),
        mavlink.MAVLink_hil_gps_message(99999, 6, 473977418, 85455939, 488000, 2, 3, 150, 120, -80, 5, 12000, 16),
        mavlink.MAVLink_vision_position_estimate_message(5000, 1.0, 2.0, -3.0, 0.0, 0.0, 1.5,
                                                         [0.01] + [NAN] * 20, 0),
        mavlink.MAVLink_hil_sensor_message(2500, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0.21, 0.015, 0.43,
                                           1013.25, 0.0, 0.0, 20.0, 0x3F, 0),
        mavlink.MAVLink_hil_actuator_controls_message(2500, [0.5, 0.6, 0.7, 0.8] + [0.0] * 12, 0, 0),
        mavlink.MAVLink_statustext_message(4, b"hello there", 0, 0),  # a string field, cut at its NULs
        mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),  # trailing zero bytes truncated on the wire
    ]


def _frames():
    packer = mavlink.MAVLink(None, srcSystem=7, srcComponent=3)
    frames = []
    for msg in _messages():
        frames.append(bytes(msg.pack(packer)))
        packer.seq = (packer.seq + 1) % 256
    return frames


def _reference(data: bytes):
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return [m for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def _same(a, b) -> None:
    """a is b as pymavlink decoded it: the same object, or a View of the same fields."""
    if isinstance(a, View):
        assert (a.get_type(), a.get_msgId(), a.get_fieldnames()) == (b.get_type(), b.get_msgId(), b.get_fieldnames())
    else:
        assert type(a) is type(b)
        assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
        assert (a.get_seq(), a.get_srcSystem(), a.get_srcComponent(), a.get_msgId()) == \
               (b.get_seq(), b.get_srcSystem(), b.get_srcComponent(), b.get_msgId())
    for name in b.get_fieldnames():
        va, vb = getattr(a, name), getattr(b, name)
        assert repr(va) == repr(vb), name  # repr: NaN equals NaN, a list stays a list


@pytest.mark.parametrize("views", [False, True])
def test_one_step_in_one_datagram_parses_as_pymavlink_does(views):
    frames = _frames()
    data = b"".join(frames)
    got, want = parse_datagram(data, views), _reference(data)
    assert len(got) == len(want) == len(frames)
    for a, b in zip(got, want):
        _same(a, b)
    # Views for the messages without text, pymavlink's STATUSTEXT
    assert [isinstance(m, View) for m in got] == [views and m.get_type() != "STATUSTEXT" for m in want]


@pytest.mark.parametrize("views", [False, True])
@pytest.mark.parametrize("damage", ["crc", "cut", "garbage_between", "v1_frame"])
def test_damaged_datagrams_lose_only_what_pymavlink_loses(damage, views):
    frames = _frames()
    if damage == "crc":  # a flipped byte inside the third frame's payload
        bad = bytearray(frames[2])
        bad[15] ^= 0xFF
        frames[2] = bytes(bad)
    elif damage == "cut":
        frames[-1] = frames[-1][:-5]
    elif damage == "garbage_between":
        frames.insert(3, b"\x00\x01garbage\xfd\x05")
    else:
        v1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        v1.WIRE_PROTOCOL_VERSION = "1.0"
        frames.insert(1, bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(v1, force_mavlink1=True)))
    data = b"".join(frames)
    got, want = parse_datagram(data, views), _reference(data)
    assert [m.get_type() for m in got] == [m.get_type() for m in want]
    for a, b in zip(got, want):
        _same(a, b)
    if damage == "crc":
        assert "HIL_GPS" not in [m.get_type() for m in got]


def test_garbage_gives_what_pymavlink_gives():
    for data in (b"\xfd" + bytes(range(200)), bytes(range(256)) * 3, b"\xfd\x09\x00", b""):
        for views in (False, True):
            assert [m.get_type() for m in parse_datagram(data, views)] == [m.get_type() for m in _reference(data)]


def test_frames_packed_with_the_layouts_are_pymavlinks_byte_for_byte():
    mine, theirs = mavlink.MAVLink(None, srcSystem=7, srcComponent=3), mavlink.MAVLink(None, srcSystem=7, srcComponent=3)
    for _ in range(60):  # 480 frames: the sequence number wraps as MAVLink.send() wraps it
        for msg in _messages():
            frame = pack(msg, mine)
            # the message afterwards as pymavlink's pack() leaves it
            assert (msg.get_seq(), msg.get_srcSystem(), bytes(msg.get_msgbuf())) == (theirs.seq, 7, frame)
            assert frame == bytes(msg.pack(theirs))
            theirs.seq = (theirs.seq + 1) % 256
            assert mine.seq == theirs.seq
    assert parse_datagram(frame)[0].get_type() == "HEARTBEAT"


_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
           "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
           "uint64_t": (0, 2**64 - 1)}


def _random_args(cls, rng, zeros: bool):
    """Constructor arguments of cls: random values of each field's type, or zeros (a payload that is all
    trailing zeros, the case MAVLink 2 cuts to one byte)."""
    def value(kind):
        if kind in ("float", "double"):
            return 0.0 if zeros else rng.choice([rng.uniform(-1e6, 1e6), NAN, -0.0, 1.5])
        low, high = _RANGES[kind]
        return 0 if zeros else rng.randint(low, high)
    args = []
    for name, kind, n in zip(cls.fieldnames, cls.fieldtypes, (cls.lengths[o] for o in cls.orders)):
        args.append(value(kind) if n == 1 else [value(kind) for _ in range(n)])
    return args


def test_encoder_frames_are_pymavlinks_for_every_message_without_text():
    """Encoder (what the simulator sends every step with) against the message objects' pack(): every
    message type of the dialect without text fields, random and all-zero values, the sequence number
    wrapping, extension fields left to their defaults, and a signing packer (pymavlink signs)."""
    import inspect
    import random

    rng = random.Random(15)
    mine, theirs = mavlink.MAVLink(None, srcSystem=9, srcComponent=4), mavlink.MAVLink(None, srcSystem=9, srcComponent=4)
    count = 0
    for cls in mavlink.mavlink_map.values():
        if any("char" in kind for kind in cls.fieldtypes):
            with pytest.raises(ValueError, match="text"):
                Encoder(cls)
            continue
        encoder = Encoder(cls)
        for zeros in (False, True, False):
            args = _random_args(cls, rng, zeros)
            frame = encoder.frame(encoder.payload(*args), mine)
            assert frame == bytes(cls(*args).pack(theirs)), cls.__name__
            theirs.seq = (theirs.seq + 1) % 256
            assert mine.seq == theirs.seq
            count += 1
        required = [p for p in inspect.signature(cls.__init__).parameters.values() if p.default is p.empty][1:]
        assert encoder.payload(*args[:len(required)]) == bytes(cls(*args[:len(required)]).pack(theirs))[10:-2]
    assert count > 400

    signer = mavlink.MAVLink(None, srcSystem=9, srcComponent=4)
    signer.signing.secret_key, signer.signing.sign_outgoing, signer.signing.timestamp = bytes(range(32)), True, 1
    sensor = Encoder(mavlink.MAVLink_hil_sensor_message)
    args = _random_args(mavlink.MAVLink_hil_sensor_message, rng, False)
    frame = sensor.frame(sensor.payload(*args), signer)
    verify = mavlink.MAVLink(None)
    verify.signing.secret_key = bytes(range(32))
    (msg,) = verify.parse_buffer(frame)
    assert msg._signed and msg.get_type() == "HIL_SENSOR" and msg.xacc == pytest.approx(args[1], nan_ok=True, rel=1e-7)


def test_views_read_as_pymavlinks_messages_for_every_message_without_text():
    """A View (what SimLink reads the step's frames as) against pymavlink's decoding of the same frame:
    every message type of the dialect without text, random and all-zero values (trailing zeros cut
    on the wire), signed frames left to pymavlink."""
    import random

    rng = random.Random(16)
    packer = mavlink.MAVLink(None, srcSystem=9, srcComponent=4)
    count = 0
    for cls in mavlink.mavlink_map.values():
        if any("char" in kind for kind in cls.fieldtypes):
            continue
        for zeros in (False, True):
            frame = bytes(cls(*_random_args(cls, rng, zeros)).pack(packer))
            (got,), (want,) = parse_datagram(frame, views=True), _reference(frame)
            assert isinstance(got, View) and isinstance(got, tuple), cls.__name__
            _same(got, want)
            count += 1
    assert count > 300
    signer = mavlink.MAVLink(None, srcSystem=9, srcComponent=4)
    signer.signing.secret_key, signer.signing.sign_outgoing, signer.signing.timestamp = bytes(range(32)), True, 1
    frame = bytes(_messages()[4].pack(signer))
    (got,) = parse_datagram(frame, views=True)
    assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED and not isinstance(got, View) and got.get_type() == "HIL_SENSOR"


def _step(packer, t: int, fields_updated: int = 0x1FFF, heartbeat_version: int = 3) -> bytes:
    """A simulator step's datagram, its frames' lengths set by the fields: HIL_SENSOR cut by 3 bytes on
    the wire with fields_updated 0x1FFF, by 2 with 0x10FFFF; HEARTBEAT by 1 with mavlink_version 0."""
    msgs = [mavlink.MAVLink_hil_state_quaternion_message(t, [0.9, 0.1, -0.2, 0.3], 0.1, -0.2, 0.3, 473977418,
                                                         85455939, 488123, -12, 34, -56, 0, 0, 1, -2, 1003),
            mavlink.MAVLink_hil_sensor_message(t, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0.21, 0.015, 0.43,
                                               1013.25, 0.0, 0.0, 20.0, fields_updated, 0),
            mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, heartbeat_version)]
    return b"".join(pack(msg, packer) for msg in msgs)


def _reframed(frame: bytes, msgid: int | None = None, incompat: int | None = None) -> bytes:
    """frame with another message id or incompat flags, its CRC made valid for them."""
    from autopilot.mavlink.link import _crc16

    head = bytearray(frame[:-2])
    if msgid is not None:
        head[7:10] = msgid.to_bytes(3, "little")
    if incompat is not None:
        head[2] = incompat
    extra = mavlink.mavlink_map[int.from_bytes(head[7:10], "little")].crc_extra
    return bytes(head) + _crc16(bytes(head[1:]) + bytes((extra,))).to_bytes(2, "little")


def test_a_datagram_of_a_shape_seen_decodes_as_pymavlink_and_anything_else_is_checked_frame_by_frame():
    """The datagram shapes a link remembers (_Shape): a later datagram of the same length decodes
    through one only when every frame's magic, length, flags, id and CRC hold. Each variant of the
    same length below comes out as pymavlink's parser gives it (a flipped byte: that frame lost; the
    magic byte and the flags, which no CRC covers: what pymavlink makes of them)."""
    from autopilot.mavlink.link import SHAPES_MAX

    packer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    first = _step(packer, 2500)
    shapes: dict = {}
    parse_datagram(first, views=True, shapes=shapes)
    assert list(shapes) == [len(first)]
    same = _step(packer, 5000)  # the shape again: other values, sequence numbers
    frames = [same[:76], same[76:76 + 74], same[76 + 74:]]
    assert [len(f) for f in frames] == [76, 74, 21]
    flipped = bytearray(same)
    flipped[76 + 20] ^= 0x10  # in HIL_SENSOR's payload: its CRC fails
    crc_flipped = bytearray(same)
    crc_flipped[-1] ^= 0x01  # HEARTBEAT's CRC itself
    variants = {
        "same": same,
        "payload byte flipped": bytes(flipped),
        "crc byte flipped": bytes(crc_flipped),
        "lengths moved": _step(packer, 7500, fields_updated=0x10FFFF, heartbeat_version=0),  # 75 + 20 bytes
        "another message id": frames[0] + _reframed(frames[1], msgid=mavlink.MAVLINK_MSG_ID_HIGHRES_IMU) + frames[2],
        "signed flag": frames[0] + frames[1] + _reframed(frames[2], incompat=mavlink.MAVLINK_IFLAG_SIGNED),
        "no magic": frames[0] + b"\xfe" + frames[1][1:] + frames[2],
    }
    for name, data in variants.items():
        assert len(data) == len(first), name
        got, want = parse_datagram(data, views=True, shapes=shapes), _reference(data)
        assert [m.get_type() for m in got] == [m.get_type() for m in want], name
        for a, b in zip(got, want):
            _same(a, b)
        # only the same shape passes the shape's checks (the others' frames were decoded one by one)
        assert (shapes[len(first)].views(data) is not None) == (name == "same"), name
    assert list(shapes) == [len(first)]  # the first shape of a length stays

    # a stream of datagrams of new lengths (a hostile sender's) fills SHAPES_MAX shapes at most
    for n in range(1, 3 * SHAPES_MAX):
        data = first[:76] * n
        got = parse_datagram(data, views=True, shapes=shapes)
        assert [m.get_type() for m in got] == ["HIL_STATE_QUATERNION"] * n
    assert len(shapes) == SHAPES_MAX


def test_links_remember_the_shape_of_a_step_and_still_check_every_frame():
    """UdpLink and TcpLink read a step's frames through the shape of the step before (_Shape), and
    a damaged frame in a datagram of that shape is lost as pymavlink loses it, not read."""
    from autopilot.mavlink.link import TcpLink, UdpLink

    packer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    steps = [_step(packer, 2500 * k) for k in range(1, 4)]
    damaged = bytearray(steps[2])
    damaged[76 + 20] ^= 0x10
    steps[2] = bytes(damaged)
    receiver, sender = UdpLink(("127.0.0.1", 0)), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server = TcpLink(("127.0.0.1", 0), listen=True)
    client = socket.create_connection(server.address)
    try:
        assert server.accept(timeout=2.0)
        for link, send in ((receiver, lambda d: sender.sendto(d, receiver.address)), (server, client.sendall)):
            for data in steps:
                send(data)
                got = []
                deadline = time.monotonic() + 2.0
                while not got and time.monotonic() < deadline:
                    time.sleep(0.005)
                    got = [m for m, _ in link.receive(views=True)]
                want = _reference(data)
                assert [m.get_type() for m in got] == [m.get_type() for m in want]
                for a, b in zip(got, want):
                    _same(a, b)
            assert list(link._shapes) == [len(steps[0])]
        assert [m.get_type() for m in want] == ["HIL_STATE_QUATERNION", "HEARTBEAT"]
    finally:
        for link in (receiver, server):
            link.close()
        sender.close()
        client.close()


def test_send_payloads_sends_what_send_all_sends_on_both_links():
    """A simulator step sent as Encoder payloads arrives as the message objects sent with send_all would,
    over UDP and TCP, with the sequence numbers running on."""
    from autopilot.mavlink.link import TcpLink, UdpLink

    msgs = [m for m in _messages() if m.get_type() not in ("STATUSTEXT",)]
    payloads = [(Encoder(type(m)), Encoder(type(m)).payload(*[getattr(m, n) for n in m.get_fieldnames()]))
                for m in msgs]
    receiver, sender = UdpLink(("127.0.0.1", 0)), UdpLink(("127.0.0.1", 0))
    server = TcpLink(("127.0.0.1", 0), listen=True)
    client = TcpLink(server.address)
    try:
        assert client.maintain() and server.accept(timeout=2.0)
        for link, to, peer in ((sender, receiver, receiver.address), (client, server, None)):
            link.send_all(msgs, peer)
            link.send_payloads(payloads, peer)
            got = []
            deadline = time.monotonic() + 2.0
            while len(got) < 2 * len(msgs) and time.monotonic() < deadline:
                time.sleep(0.01)
                got += [m for m, _ in to.receive()]
            assert [m.get_seq() for m in got] == list(range(2 * len(msgs)))
            for a, b in zip(got[:len(msgs)], got[len(msgs):]):
                assert bytes(a.get_msgbuf())[10:-2] == bytes(b.get_msgbuf())[10:-2] and a.get_type() == b.get_type()
    finally:
        for link in (receiver, sender, client, server):
            link.close()


def test_udp_send_all_puts_whole_frames_in_datagrams_of_at_most_an_ethernet_frame():
    from autopilot.mavlink.link import SEND_DATAGRAM_MAX, UdpLink

    receiver, sender = UdpLink(("127.0.0.1", 0)), UdpLink(("127.0.0.1", 0))
    try:
        msgs = _messages() * 12  # 96 frames, several kB
        sender.send_all(msgs, receiver.address)
        datagrams = []
        deadline = time.monotonic() + 2.0
        while sum(len(parse_datagram(d)) for d in datagrams) < len(msgs) and time.monotonic() < deadline:
            try:
                datagrams.append(receiver.sock.recv(65535))
            except BlockingIOError:
                time.sleep(0.01)
        assert all(len(d) <= SEND_DATAGRAM_MAX for d in datagrams) and len(datagrams) >= 2
        # each datagram as full as the next frame lets it be
        for d, after in zip(datagrams, datagrams[1:]):
            assert len(d) + len(parse_datagram(after)[0].get_msgbuf()) > SEND_DATAGRAM_MAX
        got = [m for d in datagrams for m in parse_datagram(d)]
        assert [m.get_type() for m in got] == [m.get_type() for m in msgs]
        assert [m.get_seq() for m in got] == list(range(len(msgs)))
    finally:
        receiver.close()
        sender.close()


@pytest.mark.parametrize("views", [False, True])
def test_a_tcp_stream_cut_anywhere_gives_what_pymavlinks_stream_parser_gives(views):
    """Whole steps take the layouts, a frame split across reads or garbage hands the stream to pymavlink's
    parser until its buffer is empty: the messages are pymavlink's (or Views of them) either way, in order."""
    from autopilot.mavlink.link import TcpLink

    frames = _frames()
    stream = b"".join(frames) * 2 + b"\x00garbage\xfd\x03" + b"".join(frames)
    step = len(b"".join(frames))
    cuts = [step, step + 7, 2 * step + 3, 2 * step + 20, len(stream) - 4]  # a whole step, then mid-frame cuts
    server = TcpLink(("127.0.0.1", 0), listen=True)
    client = socket.create_connection(server.address)
    try:
        assert server.accept(timeout=2.0)
        got = []
        for a, b in zip([0] + cuts, cuts + [len(stream)]):
            client.sendall(stream[a:b])
            time.sleep(0.05)  # each piece read on its own
            got += server.receive(views)
        want = _reference(stream)
        deadline = time.monotonic() + 2.0
        while len(got) < len(want) and time.monotonic() < deadline:
            time.sleep(0.01)
            got += server.receive(views)
        assert [m.get_type() for m, _ in got] == [m.get_type() for m in want]
        for (a, _), b in zip(got, want):
            _same(a, b)
    finally:
        client.close()
        server.close()


def test_a_tcp_link_acknowledges_at_once_only_a_peer_that_writes_a_step_in_pieces():
    """QUICKACK (each read acknowledged at once) from a peer's second read before the answer: a lockstep
    peer that writes its step at once never needs it, nor does one that re-sends an unanswered step
    after QUICKACK_GAP_S; one that writes a step in pieces (RotorPy: its frames one write each, Nagle on)
    has it from its second piece on, for the rest of the connection."""
    from autopilot.mavlink.link import QUICKACK_GAP_S, TcpLink

    frames = _frames()
    server = TcpLink(("127.0.0.1", 0), listen=True)
    answer = _messages()[5]

    def read(client, data):
        client.sendall(data)
        time.sleep(0.02)
        assert server.receive()

    try:
        client = socket.create_connection(server.address)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        assert server.accept(timeout=2.0)
        for _ in range(3):  # lockstep: a step, its answer
            read(client, b"".join(frames))
            server.send(answer)
        read(client, b"".join(frames))  # unanswered (held), re-sent later
        time.sleep(QUICKACK_GAP_S)
        read(client, b"".join(frames))
        assert not server.quickack
        server.send(answer)
        read(client, frames[0])  # a step in pieces
        assert not server.quickack
        read(client, frames[1])
        assert server.quickack
        server.send(answer)
        read(client, b"".join(frames))
        assert server.quickack
        client.close()
        time.sleep(0.02)
        server.receive()  # the peer's close
        client = socket.create_connection(server.address)
        assert server.accept(timeout=2.0) and not server.quickack  # a new peer is judged again
        client.close()
    finally:
        server.close()


def _cpu_while_waiting(waiter: Waiter, sources, timeout: float, poll: bool = True) -> tuple[list, float]:
    start = time.thread_time()
    ready = waiter.wait(sources, timeout, poll=poll)
    return ready, time.thread_time() - start


def test_a_waiter_polls_for_a_quick_peer_and_sleeps_once_it_is_slow():
    # The mode from `polling`; that a polling wait really polls, from its thread CPU: more than a
    # sleeping wait's (not a fixed figure: on a loaded machine each sched_yield may give the core away).
    a, b = socket.socketpair()
    with a, b:
        waiter = Waiter(spin_s=0.05)
        b.send(b"x")
        assert waiter.polling and waiter.wait([a], 1.0) == [a]  # readable: returned at once
        a.recv(16)
        ready, spun = _cpu_while_waiting(waiter, [a], 0.1)  # quick so far: polls its 50 ms, then sleeps
        assert ready == [] and not waiter.polling
        ready, slept = _cpu_while_waiting(waiter, [a], 0.1)  # the last wait outlasted 50 ms: sleeps at once
        assert ready == [] and slept < spun
        b.send(b"x")
        assert waiter.wait([a], 1.0) == [a] and waiter.polling  # a quick answer again: the next wait polls
        a.recv(16)
        ready, spun = _cpu_while_waiting(waiter, [a], 0.1)
        assert ready == [] and spun > slept
    assert not Waiter(spin_s=0.0).polling and Waiter(spin_s=0.0).wait([], 0.01) == []  # spin_s 0: never polls, a plain select()


def test_a_wait_told_its_peer_is_paced_sleeps_even_when_the_peer_was_quick():
    # The autopilot's loop while a simulator paces it (--realtime, --idle-realtime while disarmed): no
    # poll between two bursts of steps, though each burst's answers are quick.
    a, b = socket.socketpair()
    with a, b:
        waiter = Waiter(spin_s=0.05)

        def quick_then_silent(poll: bool) -> float:
            b.send(b"x")
            assert waiter.wait([a], 1.0, poll=False) == [a] and waiter.polling  # answered at once: quick
            a.recv(16)
            ready, cpu = _cpu_while_waiting(waiter, [a], 0.04, poll=poll)  # then nothing within spin_s
            assert ready == [] and not waiter.polling
            return cpu

        assert quick_then_silent(poll=False) < quick_then_silent(poll=True)


@pytest.mark.parametrize("views", [False, True])
def test_the_raw_frame_tap_logs_every_frame_of_a_read_as_it_crossed_the_link(tmp_path, views):
    """A TcpLink with the flight log's MavlinkRecorder: each frame of a read, a datagram of garbage and a
    sent frame become one /mavlink/sim record each, with pymavlink's header fields and the exact bytes;
    a STATUSTEXT received is told to the log's /log adapter. A read without one is recorded at the
    log's drain, in its place: a frame split across reads, then a step, the same."""
    import base64

    from autopilot.logging.flight_log import FlightLog
    from autopilot.logging.mavlink_log import MavlinkRecorder
    from autopilot.logging.reader import read_log
    from autopilot.mavlink.link import TcpLink

    frames = _frames()
    step = [f for f, m in zip(frames, _messages()) if m.get_type() != "STATUSTEXT"]
    split = len(step[0]) + 9  # inside the second frame
    server = TcpLink(("127.0.0.1", 0), listen=True)
    client = socket.create_connection(server.address)
    said, clock = [], [0.5]
    try:
        assert server.accept(timeout=2.0)
        with FlightLog(tmp_path / "tap.mcap") as log:
            server.tap = MavlinkRecorder(log, "sim", lambda: clock[0], lambda *a: said.append(a))
            got = []
            for chunk in (b"".join(frames), b"\x00garbage\x01", b"".join(step)[:split], b"".join(step)[split:],
                          b"".join(step)):
                client.sendall(chunk)
                time.sleep(0.05)
                got += server.receive(views)
                clock[0] += 0.25  # the records keep the time they were received at, not the drain's
            server.send(_messages()[5])  # HIL_ACTUATOR_CONTROLS, sent: after the reads' records
            actuators = _messages()[5]  # and again from its values (the autopilot's answer), recorded at the drain
            encoder = Encoder(type(actuators))
            server.send_payloads([(encoder, encoder.payload(*[getattr(actuators, n) for n in actuators.get_fieldnames()]))])
        records = read_log(tmp_path / "tap.mcap").topics["/mavlink/sim"]
    finally:
        client.close()
        server.close()
    want = _reference(b"".join(frames) + b"".join(step) * 2)
    sent_frames = frames + step * 2
    assert len(got) == len(want) == len(sent_frames) and len(records) == len(sent_frames) + 3
    times = [0.5] * len(frames) + [1.0] + [1.25] * (len(step) - 1) + [1.5] * len(step)
    rx = records[:len(frames)] + records[len(frames) + 1:-2]
    for record, msg, frame, t in zip(rx, want, sent_frames, times, strict=True):
        assert (record["direction"], record["name"], record["msgid"], record["sysid"], record["compid"], record["seq"]) == \
               ("rx", msg.get_type(), msg.get_msgId(), 7, 3, msg.get_seq())
        assert base64.b64decode(record["frame"]) == frame and record["t"] == t
    bad, sent, packed = records[len(frames)], records[-2], records[-1]
    assert (bad["name"], bad["msgid"], base64.b64decode(bad["frame"]), bad["t"]) == ("BAD_DATA", -1, b"\x00garbage\x01", 0.75)
    assert (sent["direction"], sent["name"], sent["seq"], sent["t"]) == ("tx", "HIL_ACTUATOR_CONTROLS", 0, 1.75)
    assert packed == dict(sent, seq=1, frame=packed["frame"])
    assert base64.b64decode(packed["frame"])[10:-2] == base64.b64decode(sent["frame"])[10:-2]  # the same payload
    assert said == [(0.5, 4, "hello there", "sim:7/3")]
