"""`vstb gateway` startup errors: named, exit status 2, nothing left behind."""

from __future__ import annotations

import pytest

from vstb.cli import main as vstb_main
from wire.ports import free_port
from wire.zenoh_config import open_session


def test_a_second_gateway_on_a_taken_port_exits_2_naming_it(tmp_path, capsys):
    port = free_port()
    holder = open_session(listen_port=port)
    try:
        code = vstb_main(["gateway", "--can", "virtual:taken", "--imu", f"udp:127.0.0.1:{free_port()}",
                          "--zenoh", str(port), "--log", str(tmp_path)])
    finally:
        holder.close()
    assert code == 2
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port}" in err and "choose another --zenoh port" in err
    assert list(tmp_path.rglob("*.mcap")) == [], "a gateway that did not come up leaves no MCAP"
    assert vstb_main(["gateway", "--imu", "tcp:1.2.3.4:5", "--zenoh", "1", "--log", str(tmp_path)]) == 2
    assert "expected udp:127.0.0.1:PORT" in capsys.readouterr().err


@pytest.mark.parametrize("option", ["--authority-timeout", "--silence", "--imu-wait"])
@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0"])
def test_a_non_finite_or_non_positive_time_option_exits_2_naming_it(tmp_path, capsys, option, value):
    code = vstb_main(["gateway", "--can", "virtual:times", "--imu", f"udp:127.0.0.1:{free_port()}",
                      "--zenoh", str(free_port()), "--log", str(tmp_path), option, value])
    assert code == 2
    assert f"{option} {float(value)}: must be a finite number of seconds > 0" in capsys.readouterr().err
    assert list(tmp_path.rglob("*.mcap")) == []
