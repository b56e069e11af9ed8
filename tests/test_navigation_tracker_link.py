"""The tracker link's own checks: device names and addresses, CRC, PLUS's invalid-transform
metadata, other message types, back-off, the PLUS config the README shows, CLI mistakes."""

from __future__ import annotations

import ipaddress
import socket

import numpy as np
import pyigtl
import pytest
from test_navigation_tracker import _free_port, _Plus

from kneenav.cli import main
from kneenav.errors import KneenavError
from kneenav.navigation.igtl import FEMUR_MARKER, STYLUS
from kneenav.navigation.tracker import (
    STYLUS_MARKER,
    TrackerClient,
    check_device_name,
    device_map,
    parse_address,
)


def _retyped(msg, mtype: bytes) -> bytes:
    """A packed message under another type name (e.g. PLUS's RTS_ / STT_ messages)."""
    b = bytearray(msg.pack())
    b[2:14] = mtype.ljust(12, b"\0")
    return bytes(b)


class _Sink:
    def __init__(self):
        self.got = []

    def feed(self, message):
        self.got.append((message.device_name, np.asarray(message.matrix)))


def test_renamed_devices_crc_invalid_status_and_other_types():
    """PLUS names of the user's choice; a bad CRC, an out-of-view tool (header v2
    TransformStatus), NaN, other types and devices are dropped; the good ones pass."""
    listener = socket.create_server(("127.0.0.1", 0))
    sink = _Sink()
    link = TrackerClient(sink, "127.0.0.1", listener.getsockname()[1],
                         stylus_device="PointerTipToFemur", reference_device="FemurToCamera",
                         min_backoff_s=0.02, max_backoff_s=0.05).start()
    try:
        conn, _ = listener.accept()
        tip = np.eye(4)
        tip[:3, 3] = [1.5, -2.0, 30.0]
        good = pyigtl.TransformMessage(tip, device_name="PointerTipToFemur").pack()
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF  # body changed, CRC not
        v2 = pyigtl.TransformMessage(tip, device_name="PointerTipToFemur")
        v2.header_version, v2.metadata = 2, {"TransformStatus": "INVALID"}
        v2_ok = pyigtl.TransformMessage(2 * np.eye(4), device_name="FemurToCamera")
        v2_ok.header_version, v2_ok.metadata = 2, {"TransformStatus": "OK"}
        v2_hidden = pyigtl.TransformMessage(tip, device_name="FemurToCamera")
        v2_hidden.header_version, v2_hidden.metadata = 2, {"TransformValid": "false"}
        nan = np.eye(4)
        nan[0, 3] = np.nan
        conn.sendall(bytes(bad_crc) + v2.pack() + v2_hidden.pack()
                     + pyigtl.TransformMessage(nan, device_name="PointerTipToFemur").pack()
                     + pyigtl.StringMessage("hello", device_name="PointerTipToFemur").pack()
                     + pyigtl.ImageMessage(np.zeros((2, 3, 4), np.uint8),
                                           device_name="Video").pack()
                     + pyigtl.TransformMessage(tip, device_name=STYLUS).pack()  # not renamed
                     + _retyped(pyigtl.TransformMessage(tip, device_name="PointerTipToFemur"),
                                b"RTS_POLYDATA")
                     + good + v2_ok.pack())
        assert link.wait_for(lambda s: s.transforms == 2), link.status()
        st = link.status()
        assert (st.rejected, st.ignored) == (1, 7), st
        assert [d for d, _ in sink.got] == [STYLUS, FEMUR_MARKER]
        np.testing.assert_allclose(sink.got[0][1], tip)
        np.testing.assert_allclose(sink.got[1][1], np.diag([2, 2, 2, 1]))
        # a stalled or closed connection is a drop, and the link comes back
        conn.close()
        assert link.wait_for(lambda s: s.drops == 1)
        conn, _ = listener.accept()
        conn.sendall(good)
        assert link.wait_for(lambda s: s.transforms == 3 and s.connections == 2)
        conn.sendall(b"HTTP/1.1 400 Bad Request\r\n" * 4)  # --tracker at the wrong port
        assert link.wait_for(lambda s: s.drops == 2), link.status()
        assert "not OpenIGTLink" in link.status().last_error
        conn.close()
    finally:
        link.stop()
        listener.close()


def test_stylus_marker_for_kneenav_calibration_replaces_the_tip():
    """With --stylus-marker-device the stylus marker's pose is fed (for 'stylus-pivot') and a
    PLUS tip transform is not: one stylus source, or each touch would count twice."""
    assert device_map() == {STYLUS: STYLUS, FEMUR_MARKER: FEMUR_MARKER}
    with pytest.raises(KneenavError, match="not both"):
        device_map("PointerTip", stylus_marker_device="Pointer")
    listener = socket.create_server(("127.0.0.1", 0))
    sink = _Sink()
    link = TrackerClient(sink, "127.0.0.1", listener.getsockname()[1],
                         stylus_marker_device="PointerToFemur").start()
    try:
        conn, _ = listener.accept()
        pose = np.eye(4)
        pose[:3, 3] = [5.0, 6.0, 7.0]
        conn.sendall(pyigtl.TransformMessage(pose, device_name=STYLUS).pack()
                     + pyigtl.TransformMessage(pose, device_name="PointerToFemur").pack())
        assert link.wait_for(lambda s: s.transforms == 1 and s.ignored == 1), link.status()
        assert [d for d, _ in sink.got] == [STYLUS_MARKER]
        conn.close()
    finally:
        link.stop()
        listener.close()


def test_back_off_while_plus_is_not_up_yet():
    port = _free_port()
    lines: list[str] = []
    link = TrackerClient(_Sink(), "127.0.0.1", port, min_backoff_s=0.01, max_backoff_s=0.08,
                         log=lines.append).start()
    try:
        assert link.wait_for(lambda s: s.state == "waiting" and s.retry_s == 0.08)
        assert len(lines) == 1 and "cannot reach 127.0.0.1" in lines[0], lines  # said once
        plus = _Plus(port)
        try:
            assert link.wait_for(lambda s: s.state == "connected")
        finally:
            plus.stop()
    finally:
        link.stop()
    assert "connected to" in lines[-1] or any("connected to" in x for x in lines)


def test_addresses_and_device_names_are_checked():
    assert parse_address("localhost:18945") == ("localhost", 18945)
    assert parse_address("18945") == ("127.0.0.1", 18945)
    assert parse_address("[::1]:18945") == ("::1", 18945)
    for bad in ("localhost", "host:0", "host:70000", ":18945", "host:x"):
        with pytest.raises(KneenavError, match="HOST:PORT"):
            parse_address(bad)
    for bad in ("", "x" * 21, "Stylus\u00e9", "a\nb"):
        with pytest.raises(KneenavError, match="1-20 printable ASCII"):
            check_device_name(bad, "--stylus-device")
    with pytest.raises(KneenavError, match="both"):
        TrackerClient(_Sink(), "h", 1, stylus_device="A", reference_device="A")
    with pytest.raises(KneenavError, match="NavigationServer"):
        TrackerClient(object(), "h", 1)


def test_the_plus_config_sends_what_kneenav_takes():
    """The PlusServer config the README shows (tests/igtl_cpp/PlusDeviceSet_Server_kneenav.xml):
    the two transforms kneenav takes, from the two tools, on a port that is not kneenav's."""
    import xml.etree.ElementTree as ET
    from pathlib import Path

    from kneenav.navigation.igtl import DEFAULT_PORT

    root = ET.parse(Path(__file__).parent / "igtl_cpp" / "PlusDeviceSet_Server_kneenav.xml")
    srv = root.find("PlusOpenIGTLinkServer")
    assert int(srv.get("ListeningPort")) != DEFAULT_PORT
    assert srv.get("SendValidTransformsOnly").lower() == "true"
    names = {t.get("Name") for t in srv.iter("Transform")}
    assert names == {STYLUS, FEMUR_MARKER}
    tools = {d.get("Id") for d in root.iter("DataSource") if d.get("Type") == "Tool"}
    assert tools == {"Stylus", "Reference"}  # StylusTip -> Stylus -> Tracker <- Reference
    channel = srv.get("OutputChannelId")
    assert channel in {c.get("Id") for c in root.iter("OutputChannel")}
    tip = root.find("CoordinateDefinitions/Transform")
    assert (tip.get("From"), tip.get("To")) == ("StylusTip", "Stylus")


def test_cli_refuses_tracker_mistakes(capsys):
    assert main(["serve", "--stylus-device", "PointerTipToFemur"]) == 2
    assert "give --tracker HOST:PORT" in capsys.readouterr().err
    assert main(["serve", "--tracker", "plus-host"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err
    assert main(["serve", "--port", "18950", "--tracker", "localhost:18950"]) == 2
    assert "this server's own port" in capsys.readouterr().err
    assert main(["serve", "--tracker", "h:1", "--reference-device", "x" * 21]) == 2
    assert "--reference-device must be a device name" in capsys.readouterr().err
    assert main(["serve", "--tracker", "h:1", "--stylus-device", "A",
                 "--stylus-marker-device", "B"]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["serve", "--tracker", "h:1", "--stylus-device", "A",
                 "--reference-device", "A"]) == 2
    assert "name the two PLUS transforms" in capsys.readouterr().err


def test_cli_refuses_its_own_port_by_address_not_by_name(capsys):
    from argparse import Namespace

    from kneenav.cli.serve import _tracker_options
    from kneenav.navigation.tracker import _bindable, is_this_machine

    me = socket.gethostname()  # resolves to this machine, spelled neither localhost nor 127.*
    assert is_this_machine(me) and is_this_machine("::1") and is_this_machine("0.0.0.0")
    assert main(["serve", "--port", "18950", "--tracker", f"{me}:18950"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "this server's own port" in err
    foreign = "203.0.113.77"  # TEST-NET-3 (documentation range): not an address of this host
    if not _bindable(ipaddress.ip_address(foreign)):
        assert is_this_machine(foreign) is False
    # a host that does not resolve at startup is accepted (PLUS's machine may come up later)
    assert is_this_machine("no-such-host.invalid") is None
    args = Namespace(port=18950, host="127.0.0.1", tracker="no-such-host.invalid:18950")
    assert _tracker_options(args) == ("no-such-host.invalid", 18950, {})
    # another port of this machine is PlusServer's: accepted
    args = Namespace(port=18950, host="127.0.0.1", tracker=f"{me}:18945")
    assert _tracker_options(args) == (me, 18945, {})


def test_cli_serve_refuses_a_session_file_in_a_missing_folder(tmp_path, capsys):
    missing = tmp_path / "nonexist"
    assert main(["serve", "--port", "0", "--session", str(missing / "s.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "does not exist" in err and err.count("\n") == 1
    assert not missing.exists()  # nothing created
