"""MAVLink 2 signing on the GCS link: the real `quadpilot autopilot` process and pymavlink clients with
the right key, a wrong key and none; replayed frames; the key file's mode and its survival of a restart."""

from __future__ import annotations

import os
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from autopilot.mavlink.link import mavlink, parse_datagram  # noqa: E402
from autopilot.mavlink.ports import ports  # noqa: E402
from autopilot.mavlink.signing import KEY_FILE_NAME, Signing, load_key, save_key, wall_timestamp  # noqa: E402
from sitl.ground.station import param_value  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PARAM = b"MPC_XY_CRUISE"


def packer(key: bytes | None, link_id: int = 0) -> mavlink.MAVLink:
    """A ground station's MAVLink packer (system 255), signing with `key` from the wall clock."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.link_id, mav.signing.timestamp = link_id, wall_timestamp()
    return mav


def param_set(value: float) -> mavlink.MAVLink_param_set_message:
    return mavlink.MAVLink_param_set_message(1, 1, PARAM, value, mavlink.MAV_PARAM_TYPE_REAL32)


def received(frame: bytes):
    (msg,) = parse_datagram(frame)  # as the autopilot's link parses it
    return msg


# -- the gate itself, with real pymavlink frames ------------------------------------------------

def test_only_frames_signed_with_the_key_and_new_timestamps_pass(tmp_path):
    key = os.urandom(32)
    said = []
    gate = Signing(mavlink.MAVLink(None, 1, 1), tmp_path / KEY_FILE_NAME, lambda level, text: said.append(text))
    assert gate.accept(received(param_set(1.0).pack(packer(None))))  # no key yet: everything passes
    gate.setup(received(mavlink.MAVLink_setup_signing_message(1, 1, list(key), wall_timestamp()).pack(packer(None))),
               armed=False)
    assert gate.active
    good = packer(key)
    first = param_set(2.0).pack(good)
    assert gate.accept(received(first))
    assert gate.accept(received(param_set(3.0).pack(good)))
    assert not gate.accept(received(first))  # replayed
    assert not gate.accept(received(param_set(4.0).pack(packer(None))))  # unsigned
    wrong = packer(os.urandom(32))
    wrong.signing.timestamp += 10**9  # a forgery from the future must not lock the real stream out
    assert not gate.accept(received(param_set(5.0).pack(wrong)))
    assert gate.accept(received(param_set(6.0).pack(good)))
    # PX4's allowlist passes unsigned
    assert gate.accept(received(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(packer(None))))
    assert gate.accept(received(mavlink.MAVLink_radio_status_message(200, 190, 90, 10, 12, 0, 0).pack(packer(None))))
    assert gate.dropped == {"unsigned": 1, "bad_signature": 1, "replayed": 1}
    assert any("1 message replayed" in text for text in said), said


def test_setup_signing_unsigned_only_without_a_key_and_never_armed(tmp_path):
    path = tmp_path / "keys" / KEY_FILE_NAME
    key, other = os.urandom(32), os.urandom(32)
    gate = Signing(mavlink.MAVLink(None, 1, 1), path)

    def setup(new_key, mav, armed=False):
        timestamp = wall_timestamp() if any(new_key) else 0  # all zero, key and timestamp: signing off
        msg = received(mavlink.MAVLink_setup_signing_message(1, 1, list(new_key), timestamp).pack(mav))
        if gate.accept(msg):  # as GcsLink.poll: only what passes the gate is handled
            gate.setup(msg, armed)

    setup(key, packer(None), armed=True)
    assert not gate.active and not path.exists()
    setup(key, packer(None))
    assert gate.active and load_key(path)[0] == key
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    setup(other, packer(None))  # unsigned: dropped
    setup(other, packer(key), armed=True)  # signed, but armed
    assert load_key(path)[0] == key
    setup(other, packer(key))  # signed with the current key: rotated
    assert load_key(path)[0] == other
    setup(bytes(32), packer(other))
    assert not gate.active and load_key(path) is None


def test_a_bad_key_file_is_refused_with_one_line(tmp_path):
    bad = tmp_path / "key.bin"
    bad.write_bytes(b"short")
    result = subprocess.run([sys.executable, "-m", "sitl.cli", "gcs", "status", "--signing-key", str(bad)],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "5 bytes, not 40" in result.stderr, result.stderr


# -- the real autopilot process ---------------------------------------------------------------

def start(instance: int, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sitl.cli", "autopilot", "--instance", str(instance),
                             "--controller", "nmpc", "--gcs-targets", f"127.0.0.1:{ports(instance).api}", *args],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    out, _ = proc.communicate(timeout=20)
    return out


class Client:
    """pymavlink on the telemetry port (mavutil, signing with `key`), and a raw socket to send
    prepared frames to the autopilot's GCS port."""

    def __init__(self, instance: int, key: bytes | None):
        self.instance = instance
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{ports(instance).api}", source_system=255,
                                               source_component=190)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.texts: list[str] = []

    def heartbeat(self) -> None:
        hb = self.conn.wait_heartbeat(timeout=120)
        assert hb is not None, "no heartbeat from the autopilot"
        self.conn.target_system, self.conn.target_component = hb.get_srcSystem(), 1

    def send_raw(self, frame: bytes) -> None:
        self.raw.sendto(frame, ports(self.instance).gcs_bind_address)

    def value(self) -> float:
        """The parameter as the autopilot reads it back (PARAM_REQUEST_READ, signed by mavutil)."""
        while (msg := self.conn.recv_match(blocking=False)) is not None:  # older answers: not this one
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
        for _ in range(3):
            self.conn.mav.param_request_read_send(1, 1, PARAM, -1)
            deadline = time.monotonic() + 2
            while time.monotonic() < deadline:
                msg = self.conn.recv_match(type=["PARAM_VALUE", "STATUSTEXT"], blocking=True, timeout=0.5)
                if msg is not None and msg.get_type() == "STATUSTEXT":
                    self.texts.append(msg.text)
                elif msg is not None and msg.param_id == PARAM.decode():
                    return param_value(msg)
        raise AssertionError("no PARAM_VALUE")

    def settle(self) -> None:
        """Give the autopilot time to act on what was sent (or not)."""
        time.sleep(0.5)

    def close(self) -> None:
        self.conn.close()
        self.raw.close()


def test_the_autopilot_obeys_only_its_key_rejects_replays_and_keeps_the_key_across_a_restart(claim, tmp_path):
    instance = claim(40)
    key_path = tmp_path / "vehicle" / "signing.key"
    proc = start(instance, "--signing-key", str(key_path), "--params", str(tmp_path / "params.json"))
    client = None
    try:
        time.sleep(0.2)
        deadline = time.monotonic() + 60
        while not key_path.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
        key = load_key(key_path)[0]
        client = Client(instance, key)
        client.heartbeat()
        default = client.value()

        # The right key: obeyed (mavutil signs), and a frame captured on the way is kept for later.
        captured = param_set(default + 1.0).pack(packer(key, link_id=7))
        client.send_raw(captured)
        client.settle()
        assert client.value() == default + 1.0
        client.conn.mav.param_set_send(1, 1, PARAM, default + 2.0, mavlink.MAV_PARAM_TYPE_REAL32)
        client.settle()
        assert client.value() == default + 2.0

        # Unsigned, a wrong key, the captured frame replayed: none of them changes the parameter.
        client.send_raw(param_set(default + 3.0).pack(packer(None)))
        client.send_raw(param_set(default + 4.0).pack(packer(os.urandom(32))))
        client.send_raw(captured)
        client.settle()
        assert client.value() == default + 2.0
        texts = "".join(client.texts)  # long texts come in 50-character chunks
        for reason in ("unsigned", "with a wrong signature", "replayed"):
            assert f"1 message {reason}" in texts, texts
        # Nor does an unsigned SETUP_SIGNING with a new key: the old key still works.
        client.send_raw(mavlink.MAVLink_setup_signing_message(1, 1, list(os.urandom(32)),
                                                              wall_timestamp()).pack(packer(None)))
        client.settle()
        assert load_key(key_path)[0] == key
    finally:
        out = stop(proc)
        if client is not None:
            client.close()
    assert "signing on" in out, out

    # A restart: the same key from the file, the parameter kept; the captured frame is still refused.
    stored_timestamp = load_key(key_path)[1]
    assert stored_timestamp >= int.from_bytes(captured[-12:-6], "little")
    proc = start(instance, "--signing-key", str(key_path), "--params", str(tmp_path / "params.json"))
    client = Client(instance, key)
    try:
        client.heartbeat()
        assert client.value() == default + 2.0
        client.send_raw(captured)
        client.settle()
        assert client.value() == default + 2.0
        client.conn.mav.param_set_send(1, 1, PARAM, default + 5.0, mavlink.MAV_PARAM_TYPE_REAL32)
        client.settle()
        assert client.value() == default + 5.0
        assert "1 message replayed" in "".join(client.texts), client.texts
    finally:
        stop(proc)
        client.close()
    assert stat.S_IMODE(key_path.stat().st_mode) == 0o600


def test_setup_signing_sets_a_key_beside_the_parameter_file(claim, tmp_path):
    instance = claim(40)
    params = tmp_path / "params.json"
    proc = start(instance, "--params", str(params))
    client = Client(instance, None)
    key = os.urandom(32)
    try:
        client.heartbeat()
        default = client.value()
        client.send_raw(mavlink.MAVLink_setup_signing_message(1, 1, list(key), wall_timestamp()).pack(packer(None)))
        client.settle()
        key_path = tmp_path / KEY_FILE_NAME
        assert load_key(key_path)[0] == key and stat.S_IMODE(key_path.stat().st_mode) == 0o600
        client.send_raw(param_set(default + 1.0).pack(packer(None)))
        client.settle()
        client.conn.setup_signing(key, sign_outgoing=True)  # from now on this client signs
        assert client.value() == default  # the unsigned set was dropped
        client.conn.mav.param_set_send(1, 1, PARAM, default + 2.0, mavlink.MAV_PARAM_TYPE_REAL32)
        client.settle()
        assert client.value() == default + 2.0
    finally:
        stop(proc)
        client.close()


def test_save_key_makes_an_existing_file_private(tmp_path):
    path = tmp_path / "key.bin"
    path.write_bytes(b"x")
    path.chmod(0o644)
    save_key(path, b"k" * 32, 5)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and load_key(path) == (b"k" * 32, 5)


def test_an_all_zero_key_file_means_signing_off(tmp_path):
    path = tmp_path / "key.bin"
    path.write_bytes(bytes(40))
    assert load_key(path) is None and not Signing(mavlink.MAVLink(None, 1, 1), path).active
