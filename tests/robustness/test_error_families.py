"""Every deliberate error of the infrastructure layers is a VstbError through its layer's family and
still the builtin it was, so callers may catch by family or as before."""

from __future__ import annotations

import pytest

from benchmarks.run import BenchError
from firmware_model.errors import VstbError
from gateway.cli import GatewayArgError
from gateway.errors import GatewayError, GatewayInputError
from gateway.ground import Authority, AuthorityError
from gateway.stack import StackError
from logs.errors import LogError, LogInputError
from logs.recorder import Recorder
from logs.review import ReviewError, read_log
from vstb_sim.cli import SimArgError
from vstb_sim.errors import SimError, SimInputError
from vstb_sim.faults import parse_fault
from wire.codec import Codec, DbcError, EncodeError
from wire.errors import WireError
from wire.imu_link import ImuLinkError
from wire.loopback import LoopbackError, run_loopback
from wire.netns import NetnsError
from wire.request import RequestError
from wire.transport import BusSpecError, open_bus
from wire.zenoh_config import ZenohConfigError

FAMILIES = [
    (DbcError, WireError, RuntimeError), (EncodeError, WireError, ValueError),
    (BusSpecError, WireError, ValueError), (NetnsError, WireError, RuntimeError),
    (ImuLinkError, WireError, OSError), (ZenohConfigError, WireError, RuntimeError),
    (LoopbackError, WireError, RuntimeError), (RequestError, WireError, ValueError),
    (SimArgError, SimError, ValueError), (SimInputError, SimError, ValueError),
    (GatewayArgError, GatewayError, ValueError), (AuthorityError, GatewayError, ValueError),
    (GatewayInputError, GatewayError, ValueError), (StackError, GatewayError, RuntimeError),
    (ReviewError, LogError, RuntimeError), (LogInputError, LogError, ValueError),
    (BenchError, VstbError, RuntimeError),
]


@pytest.mark.parametrize(("error", "family", "builtin"), FAMILIES, ids=lambda c: c.__name__)
def test_each_error_is_in_its_family_and_keeps_its_builtin_base(error, family, builtin) -> None:
    assert issubclass(error, family) and issubclass(family, VstbError) and issubclass(error, builtin)


def test_refusals_are_caught_by_family(tmp_path) -> None:
    with pytest.raises(WireError, match="serial"):
        open_bus("serial:/dev/ttyS0")
    with pytest.raises(WireError, match="DRIVE_CMD_LF.RATE_CMD"):
        Codec().encode("DRIVE_CMD_LF", {"RATE_CMD": 9.0, "ENABLE": 1, "TICK": 0})
    with pytest.raises(WireError, match="rate 0 frames/s: must be above 0"):
        run_loopback("virtual:x", rate_fps=0.0)
    with pytest.raises(GatewayError, match="unknown authority action"):
        Authority().request("tc", "steal")
    with pytest.raises(LogError, match="missing.mcap"):
        read_log(tmp_path / "missing.mcap")
    with pytest.raises(LogError, match="chunk_size 10 B is too small"):
        Recorder(tmp_path / "r.mcap", chunk_size=10)
    with pytest.raises(SimError, match="unknown fault kind 'melt'"):
        parse_fault("melt@3")
