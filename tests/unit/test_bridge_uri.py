"""Plant URIs: what each scheme means, and one clear PlantError for each bad one."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from agent.errors import PlantError
from bridge._mavlink_uri import parse_uri


def test_tcp_with_sysid() -> None:
    s = parse_uri("mavlink+tcp://127.0.0.1:5760?sysid=3")
    assert (s.transport, s.host, s.port, s.sysid) == ("tcp", "127.0.0.1", 5760, 3)
    assert (s.source_system, s.source_component) == (255, 191)


def test_udp_listens_by_default_and_sends_first_with_udpout() -> None:
    assert parse_uri("mavlink+udp://0.0.0.0:14540").transport == "udpin"
    out = parse_uri("mavlink+udp://127.0.0.1:5760?mode=udpout")
    assert (out.transport, out.port) == ("udpout", 5760)


def test_serial_device_and_baud() -> None:
    s = parse_uri("mavlink+serial:///dev/ttyACM0?baud=921600")
    assert (s.transport, s.device, s.baud) == ("serial", "/dev/ttyACM0", 921600)


def test_signing_key_file(tmp_path: Path) -> None:
    key = tmp_path / "key"
    key.write_text("a passphrase\n")
    s = parse_uri(f"mavlink+tcp://127.0.0.1:5760?key={key}")
    assert s.signing_key is not None and len(s.signing_key) == 32


@pytest.mark.parametrize(("uri", "message"), [
    ("mavlink+tcp://127.0.0.1", "expected HOST:PORT"),
    ("mavlink+tcp://127.0.0.1:0", "port 0"),
    ("mavlink+tcp://127.0.0.1:99999", "not a URI"),
    ("mavlink+tcp://127.0.0.1:5760?sysid=0", "sysid: expected 1..255, found 0"),
    ("mavlink+tcp://127.0.0.1:5760?sysid=two", "sysid: expected an integer"),
    ("mavlink+tcp://127.0.0.1:5760?sysd=1", "unknown parameter 'sysd'"),
    ("mavlink+tcp://127.0.0.1:5760?mode=udpin", "mode is for mavlink+udp"),
    ("mavlink+tcp://127.0.0.1:5760?baud=57600", "baud is for mavlink+serial"),
    ("mavlink+udp://127.0.0.1:14540?mode=in", "mode: expected udpin or udpout"),
    ("mavlink+serial://dev/ttyACM0", "expected mavlink+serial:///dev/DEVICE"),
    ("mavlink+serial:///dev/ttyACM0?baud=fast", "baud: expected an integer"),
    ("mavlink+tcp://127.0.0.1:5760?key=/nonexistent/key", "signing key /nonexistent/key"),
    ("mavlink://127.0.0.1:5760", "expected mavlink+tcp://"),
])
def test_bad_uris_are_one_line_errors(uri: str, message: str) -> None:
    with pytest.raises(PlantError, match=re.escape(message)) as info:
        parse_uri(uri)
    assert "\n" not in str(info.value) and uri in str(info.value)
