"""All-or-nothing output directories."""

import pytest
from typer.testing import CliRunner

from needleplan.cli import app
from needleplan.output.staging import staged_directory

runner = CliRunner()


def test_success_replaces_the_directory_whole(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.vtu").write_text("old run")
    with staged_directory(out) as stage:
        (stage / "result.json").write_text("{}")
        (stage / "sub").mkdir()
        (stage / "sub" / "a.txt").write_text("a")
    assert sorted(p.name for p in out.iterdir()) == ["result.json", "sub"]
    assert (out / "sub" / "a.txt").read_text() == "a"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging or backup left


def test_failure_leaves_the_previous_output_untouched(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("previous")
    with pytest.raises(RuntimeError), staged_directory(out) as stage:
        (stage / "half.json").write_text("{")
        raise RuntimeError("solver failed")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_an_existing_file_as_output_is_a_clear_error(tmp_path):
    target = tmp_path / "f1"
    target.write_text("not a directory")
    res = runner.invoke(
        app, ["simulate", "--out", str(target), "--quiet", "--set", "needle.depth_mm=5"]
    )
    assert res.exit_code == 2
    assert "not a directory" in res.output and "f1" in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f1"]


def test_user_values_are_not_parsed_as_markup(tmp_path):
    res = runner.invoke(
        app, ["validate", "--set", "needle.yaw_deg=[/x]", str(tmp_path / "missing.toml")]
    )
    assert res.exit_code == 2 and "missing.toml" in res.output
    sc = tmp_path / "s.toml"
    sc.write_text("[needle]\nyaw_deg = '[red]'\n")
    res = runner.invoke(app, ["validate", str(sc)])
    assert res.exit_code == 2 and "'[red]'" in res.output
