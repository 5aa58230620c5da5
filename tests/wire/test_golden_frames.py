"""Every DBC message against bytes worked out by hand (tests/wire/golden.py), through the codec both the
gateway and the emulator use: a scale, start bit, length or byte-order error in the DBC or in the codec
changes these bytes, even though encode and decode would still agree with each other."""

from __future__ import annotations

import can
import pytest

from tests.wire.golden import GOLDEN, LAYOUT, family, pack
from wire.codec import Codec

CODEC = Codec()
CASES = [(name, g) for name in CODEC.message_names for g in GOLDEN if g.family == family(name)]


def test_every_dbc_message_has_at_least_two_golden_frames() -> None:
    per_message = {name: sum(1 for n, _ in CASES if n == name) for name in CODEC.message_names}
    assert len(per_message) == 38 and min(per_message.values()) >= 2, per_message
    for name in CODEC.message_names:
        assert set(LAYOUT[family(name)]) == set(CODEC.database.get_message_by_name(name).signal_tree), name


@pytest.mark.parametrize("golden", GOLDEN, ids=lambda g: f"{g.family}-{g.data.hex()}")
def test_the_hand_derivation_packs_to_the_golden_bytes(golden) -> None:
    """The comments' arithmetic, redone by the test's own packer: raw = round(value / scale)."""
    layout = LAYOUT[golden.family]
    fields = [(start, length, round(golden.signals[s] / scale)) for s, (start, length, _signed, scale)
              in layout.items()]
    assert pack(len(golden.data), fields) == golden.data


@pytest.mark.parametrize(("name", "golden"), CASES, ids=[f"{n}-{g.data.hex()}" for n, g in CASES])
def test_the_codec_encodes_and_decodes_the_golden_bytes(name, golden) -> None:
    msg = CODEC.encode(name, dict(golden.signals))
    assert bytes(msg.data) == golden.data, f"{name}: {bytes(msg.data).hex(' ')} != {golden.data.hex(' ')}"
    assert msg.dlc == len(golden.data) and not msg.is_extended_id
    decoded = CODEC.decode(can.Message(arbitration_id=CODEC.frame_id(name), data=golden.data,
                                       is_extended_id=False))
    assert decoded is not None and decoded.name == name
    assert decoded.signals == pytest.approx(golden.signals, abs=1e-9)
