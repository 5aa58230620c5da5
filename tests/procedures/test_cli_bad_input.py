"""`vstb campaign`, `wear-study` and `demo`: a bad --out, --can or --terrain exits 2 with one line naming the
option and the value, before any stack starts (Stack.start is made to fail here, so none can)."""

from __future__ import annotations

from pathlib import Path

import pytest

from vstb.cli import main as vstb_main


@pytest.fixture(autouse=True)
def no_stack(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(self: object) -> None:
        raise AssertionError("a stack was started for a bad argument")

    monkeypatch.setattr("gateway.stack.Stack.start", refuse)


@pytest.fixture
def a_file(tmp_path: Path) -> Path:
    path = tmp_path / "FILE"
    path.write_text("not a folder\n")
    return path


def _fails_with(capsys: pytest.CaptureFixture[str], argv: list[str], says: str) -> None:
    assert vstb_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vstb {argv[0]}: error: ") and says in err, err
    assert "Traceback" not in err and err.count("\n") == 1


def test_an_out_that_is_a_file_exits_2_naming_it(capsys: pytest.CaptureFixture[str], a_file: Path) -> None:
    _fails_with(capsys, ["campaign", "--plant", "kinematic", "--only", "T3.2", "--out", str(a_file)],
                f"--out {a_file}: is a file, not a folder")
    _fails_with(capsys, ["wear-study", "--plant", "kinematic", "--out", str(a_file)],
                f"--out {a_file}: is a file, not a folder")
    _fails_with(capsys, ["wear-study", "--plant", "kinematic", "--out", str(a_file / "wear")],
                f"--out {a_file / 'wear'}: {a_file} is a file, not a folder")
    _fails_with(capsys, ["demo", "--plant", "kinematic", "--out", str(a_file)],
                f"{a_file} is a file, not a folder")


def test_a_bus_spec_that_does_not_parse_exits_2_before_any_test(capsys: pytest.CaptureFixture[str],
                                                                 tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    argv = ["campaign", "--plant", "kinematic", "--only", "T3.2", "--can", "junk", "--out", str(out)]
    _fails_with(capsys, argv, "--can junk: bus spec 'junk': unknown transport 'junk'")
    assert not (out / "report.json").exists()


@pytest.mark.parametrize(
    ("terrain", "says"),
    [("lava", "unknown terrain 'lava'"), ("slope:90", "slope angle must be in"),
     ("slope:nan", "slope angle must be in")],
)
def test_a_terrain_the_emulator_refuses_exits_2_naming_it(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                          terrain: str, says: str) -> None:
    out = tmp_path / "wear"
    argv = ["wear-study", "--plant", "kinematic", "--terrain", "flat", terrain, "--out", str(out)]
    _fails_with(capsys, argv, f"--terrain {terrain}: {says}")
    assert not out.exists()
