"""`vstb gateway` startup errors: named; exit status 2 for a bad option, 1 for what the machine refused."""

from __future__ import annotations

import pytest

from vstb.cli import main as vstb_main
from wire.ports import free_port
from wire.zenoh_config import open_session


def test_a_second_gateway_on_a_taken_port_exits_1_naming_it(tmp_path, capsys):
    port = free_port()
    holder = open_session(listen_port=port)
    try:
        code = vstb_main(["gateway", "--can", "virtual:taken", "--imu", f"udp:127.0.0.1:{free_port()}",
                          "--zenoh", str(port), "--log", str(tmp_path)])
    finally:
        holder.close()
    assert code == 1
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port}" in err and "choose another --zenoh port" in err
    assert list(tmp_path.rglob("*.mcap")) == [], "a gateway that did not come up leaves no MCAP"
    assert vstb_main(["gateway", "--imu", "tcp:1.2.3.4:5", "--zenoh", "1", "--log", str(tmp_path)]) == 2
    assert "expected udp:127.0.0.1:PORT" in capsys.readouterr().err


@pytest.mark.parametrize("option", ["--authority-timeout", "--silence", "--imu-wait"])
@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0"])
def test_a_non_finite_or_non_positive_time_option_exits_2_naming_it(tmp_path, capsys, option, value):
    argv = ["gateway", "--can", "virtual:times", "--imu", f"udp:127.0.0.1:{free_port()}",
            "--zenoh", str(free_port()), "--log", str(tmp_path), option, value]
    if value in ("nan", "inf"):  # refused by the option's type (firmware_model.errors.finite_number)
        with pytest.raises(SystemExit) as exited:
            vstb_main(argv)
        assert exited.value.code == 2
        assert f"argument {option}: must be a finite number, got '{value}'" in capsys.readouterr().err
    else:
        assert vstb_main(argv) == 2
        assert f"{option} {float(value)}: must be a finite number of seconds > 0" in capsys.readouterr().err
    assert list(tmp_path.rglob("*.mcap")) == []


def test_a_mavlink_forward_beyond_loopback_or_onto_the_imu_port_exits_2_naming_it(tmp_path, capsys):
    imu = f"udp:127.0.0.1:{free_port()}"
    base = ["gateway", "--can", "virtual:fwd", "--imu", imu, "--zenoh", str(free_port()),
            "--log", str(tmp_path)]
    assert vstb_main([*base, "--mavlink-forward", "udp:192.168.1.5:14550"]) == 2
    assert "--mavlink-forward 'udp:192.168.1.5:14550': expected udp:127.0.0.1:PORT" in capsys.readouterr().err
    assert vstb_main([*base, "--mavlink-forward", imu]) == 2
    assert "that is the IMU link's own port" in capsys.readouterr().err


def test_an_adapter_that_cannot_be_opened_exits_1_and_a_malformed_spec_2(tmp_path, capsys):
    def gateway(can: str, log: str) -> int:
        (tmp_path / log).mkdir()
        return vstb_main(["gateway", "--can", can, "--imu", f"udp:127.0.0.1:{free_port()}",
                          "--zenoh", str(free_port()), "--log", str(tmp_path / log)])

    assert gateway("can:nosuchadapter:0", "missing") == 1
    assert "bus spec 'can:nosuchadapter:0': python-can could not open" in capsys.readouterr().err
    assert gateway("can:pcan", "malformed") == 2
    assert "--can: bus spec 'can:pcan': no channel" in capsys.readouterr().err
    assert not list((tmp_path / "malformed").iterdir()), "a malformed spec is refused before the log opens"


def test_bad_zenoh_options_exit_2_naming_them(tmp_path, capsys):
    users = tmp_path / "users.txt"
    users.write_text("tc:pw:admin\n", encoding="utf-8")
    bad_config = tmp_path / "bad.json5"
    bad_config.write_text("{ mode: ", encoding="utf-8")
    imu = ["--imu", f"udp:127.0.0.1:{free_port()}"]
    cases = [
        (["--zenoh", "7447", "--rig", "a/b"], "rig name 'a/b' must be"),
        (["--zenoh", "7447", "--auth", str(users)], "role 'admin' is not one of"),
        (["--zenoh-config", str(bad_config)], "not a usable zenoh config"),
        (["--zenoh-config", str(tmp_path / "absent.json5")], "no such file"),
        (["--zenoh", "7447", "--zenoh-config", str(bad_config)], "give --zenoh PORT"),
        ([], "give --zenoh PORT"),
    ]
    for i, (options, needle) in enumerate(cases):
        log = tmp_path / f"log{i}"
        log.mkdir()
        code = vstb_main(["gateway", "--can", "virtual:zenoh-options", *imu, *options, "--log", str(log)])
        assert code == 2, options
        assert needle in capsys.readouterr().err, options
        assert not list(log.iterdir()), "a bad option is refused before the log opens"


@pytest.mark.parametrize(
    ("log", "says"),
    [("FILE", "--log {tmp}/FILE: is a file, not a folder"),
     ("FILE/run.mcap", "--log {tmp}/FILE/run.mcap: {tmp}/FILE is a file, not a folder"),
     ("DIR/run.mcap", "--log {tmp}/DIR/run.mcap: is a folder, not a file")],
)
def test_a_log_path_that_cannot_be_written_exits_2_naming_it_before_anything_opens(tmp_path, capsys, log,
                                                                                  says):
    (tmp_path / "FILE").write_text("a file, not a folder\n")
    (tmp_path / "DIR" / "run.mcap").mkdir(parents=True)
    code = vstb_main(["gateway", "--can", "virtual:log-path", "--imu", f"udp:127.0.0.1:{free_port()}",
                      "--zenoh", str(free_port()), "--log", str(tmp_path / log)])
    assert code == 2
    assert capsys.readouterr().err == f"vstb gateway: error: {says.format(tmp=tmp_path)}\n"
