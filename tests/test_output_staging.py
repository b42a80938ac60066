"""Output folders: all-or-nothing, never destroying what needleplan did not write."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from needleplan.cli import app
from needleplan.errors import NeedleplanError, OutputError
from needleplan.output.staging import (
    MARKER_NAME,
    check_output_directory,
    clean_leftovers,
    staged_directory,
)

runner = CliRunner()
FAST = ["--quiet", "--set", "needle.depth_mm=5", "--set", "simulation.step_mm=5"]


def tree(path: Path) -> dict[str, bytes | None]:
    """Every entry below ``path`` with its content (None for folders)."""
    return {
        str(p.relative_to(path)): (None if p.is_dir() else p.read_bytes())
        for p in sorted(path.rglob("*"))
    }


def our_output(path: Path, files=("old.json",)) -> Path:
    path.mkdir()
    (path / MARKER_NAME).write_text("needleplan")
    for f in files:
        (path / f).write_text("previous run")
    return path


def test_success_replaces_our_output_whole(tmp_path):
    out = our_output(tmp_path / "out", ["stale.vtu"])
    with staged_directory(out) as stage:
        (stage / "result.json").write_text("{}")
        (stage / "sub").mkdir()
        (stage / "sub" / "a.txt").write_text("a")
    assert sorted(p.name for p in out.iterdir()) == [MARKER_NAME, "result.json", "sub"]
    assert (out / "sub" / "a.txt").read_text() == "a"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging or backup left


def test_an_empty_folder_is_used(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    with staged_directory(out) as stage:
        (stage / "r.json").write_text("{}")
    assert sorted(p.name for p in out.iterdir()) == [MARKER_NAME, "r.json"]


def test_outputs_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        res = runner.invoke(app, ["simulate", "--out", str(tmp_path / "o"), *FAST])
    finally:
        os.umask(old)
    assert res.exit_code == 0, res.output
    assert (tmp_path / "o").stat().st_mode & 0o777 == 0o750
    assert (tmp_path / "o" / "result.json").stat().st_mode & 0o777 == 0o640


def test_failure_leaves_the_previous_output_untouched(tmp_path):
    out = our_output(tmp_path / "out", ["keep.txt"])
    before = tree(out)
    with pytest.raises(RuntimeError), staged_directory(out) as stage:
        (stage / "half.json").write_text("{")
        raise RuntimeError("solver failed")
    assert tree(out) == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_a_folder_with_foreign_files_is_refused_and_kept(tmp_path):
    proj = tmp_path / "proj"
    proj.mkdir()
    (proj / "paper.tex").write_text("my thesis")
    (proj / "figs").mkdir()
    (proj / "figs" / "a.png").write_bytes(b"png")
    before = tree(proj)
    t0 = time.perf_counter()
    res = runner.invoke(app, ["simulate", "--out", str(proj), *FAST])
    assert res.exit_code == 2
    assert time.perf_counter() - t0 < 1.0  # refused before any computation
    msg = " ".join(res.output.split())
    assert "--out" in msg and "did not write" in msg and "paper.tex" in msg
    assert tree(proj) == before
    assert [p.name for p in tmp_path.iterdir()] == ["proj"]
    with pytest.raises(OutputError):
        check_output_directory(proj)


def test_output_folder_holding_the_scenario_is_refused(tmp_path):
    proj = tmp_path / "proj"
    proj.mkdir()
    sc = proj / "s.toml"
    sc.write_text("[needle]\ndepth_mm = 5.0\n")
    (proj / MARKER_NAME).write_text("")  # even a folder needleplan wrote
    before = tree(proj)
    res = runner.invoke(app, ["simulate", str(sc), "--out", str(proj), "--quiet"])
    assert res.exit_code == 2
    msg = " ".join(res.output.split())
    assert "--out" in msg and "s.toml" in msg and "delete" in msg
    assert tree(proj) == before


@pytest.mark.parametrize("bad", ["", ".", "/proc/needleplan-x", "FILE/below"])
def test_impossible_output_locations_fail_before_computing(tmp_path, monkeypatch, bad):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("user data")
    (tmp_path / "keep.txt").write_text("keep")
    before = tree(tmp_path)
    t0 = time.perf_counter()
    # the default depth and step: a real run would take seconds
    res = runner.invoke(app, ["simulate", "--out", bad, "--quiet"])
    elapsed = time.perf_counter() - t0
    assert res.exit_code == 2, res.output
    assert elapsed < 1.0
    msg = " ".join(res.output.split())
    assert msg.startswith("error: --out") and "default scenario" not in msg
    assert "staging" not in msg
    assert tree(tmp_path) == before


def test_an_existing_file_as_output_is_a_clear_error(tmp_path):
    target = tmp_path / "f1"
    target.write_text("not a directory")
    res = runner.invoke(app, ["simulate", "--out", str(target), *FAST])
    assert res.exit_code == 2
    assert "not a folder" in res.output and "f1" in res.output
    assert target.read_text() == "not a directory"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f1"]


def test_leftovers_of_killed_runs_are_cleaned_and_others_kept(tmp_path):
    dead = 2**22 + 12345  # above the default pid_max: no such process
    stale = tmp_path / f".out.needleplan-staging-{dead}-abc"
    our_output(stale, ["half.vtu"])
    foreign = tmp_path / f".out.needleplan-staging-{dead}-xyz"  # same pattern, not ours
    foreign.mkdir()
    (foreign / "data.txt").write_text("user")
    alive = tmp_path / f".out.needleplan-staging-{os.getpid()}-def"
    our_output(alive)
    with staged_directory(tmp_path / "out") as stage:
        (stage / "r.json").write_text("{}")
    names = sorted(p.name for p in tmp_path.iterdir())
    assert stale.name not in names
    assert foreign.name in names and (foreign / "data.txt").read_text() == "user"
    assert alive.name in names and "out" in names


def test_a_backup_left_by_a_killed_swap_is_put_back(tmp_path):
    dead = 2**22 + 12346
    backup = our_output(tmp_path / f".out.needleplan-old-{dead}-abc", ["previous.json"])
    clean_leftovers(tmp_path / "out")
    assert (tmp_path / "out" / "previous.json").read_text() == "previous run"
    assert not backup.exists()


def _staging(parent: Path):
    return [p for p in parent.iterdir() if ".needleplan-staging-" in p.name]


@pytest.mark.slow
def test_sigterm_mid_write_leaves_the_previous_output(tmp_path):
    out = our_output(tmp_path / "out", ["previous.json"])
    before = tree(out)
    cmd = [sys.executable, "-m", "needleplan", "simulate", "--out", str(out), "--quiet"]
    cmd += ["--set", "needle.depth_mm=40", "--set", "simulation.step_mm=0.25"]
    cmd += ["--set", "mesh.preset=uniform", "--set", "mesh.element_size_mm=18"]
    cmd += ["--set", 'material.element="linear_tet"']
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    seen = False
    while time.monotonic() < deadline and proc.poll() is None:
        stages = _staging(tmp_path)
        if stages and any(p.suffix == ".vtu" for p in stages[0].iterdir()):
            seen = True  # the time series is being written
            proc.send_signal(signal.SIGTERM)
            break
        time.sleep(0.005)
    _, err = proc.communicate(timeout=60)
    assert seen, f"the run ended before writing was seen: {proc.returncode} {err}"
    assert proc.returncode == 143, err
    assert "SIGTERM" in err and "Traceback" not in err
    assert tree(out) == before
    assert _staging(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_output_errors_are_needleplan_errors():
    assert issubclass(OutputError, NeedleplanError) and issubclass(OutputError, OSError)


def test_user_values_are_not_parsed_as_markup(tmp_path):
    res = runner.invoke(
        app, ["validate", "--set", "needle.yaw_deg=[/x]", str(tmp_path / "missing.toml")]
    )
    assert res.exit_code == 2 and "missing.toml" in res.output
    sc = tmp_path / "s.toml"
    sc.write_text("[needle]\nyaw_deg = '[red]'\n")
    res = runner.invoke(app, ["validate", str(sc)])
    assert res.exit_code == 2 and "'[red]'" in res.output


def test_swap_without_exchange_holds_signals_between_the_renames(tmp_path, monkeypatch):
    import needleplan.output.staging as staging

    out = our_output(tmp_path / "out", ["previous.json"])
    # Python's own Ctrl-C handler, whatever an earlier test (a Dask cluster, a CLI run) left
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    monkeypatch.setattr(staging, "_exchange", lambda a, b: False)
    real_replace = os.replace
    calls = []

    def replace(src, dst):
        real_replace(src, dst)
        calls.append(Path(dst).name)
        if len(calls) == 1:  # the old folder is aside, the new one not yet in place
            os.kill(os.getpid(), signal.SIGINT)
            assert not out.exists()

    monkeypatch.setattr(staging.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt), staged_directory(out) as stage:
        (stage / "new.json").write_text("new run")
    # the interrupt was held until both renames were done: --out is never missing
    signal.signal(signal.SIGINT, previous)
    assert len(calls) == 2 and (out / "new.json").read_text() == "new run"
    assert not (out / "previous.json").exists()


FOLDER = st.dictionaries(
    st.sampled_from(["a.tex", "b", MARKER_NAME, ".hidden", "result.json"]),
    st.sampled_from(["file", "dir"]),
    max_size=4,
)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(FOLDER)
def test_folder_contents_are_replaced_only_if_empty_or_ours(contents):
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        out.mkdir()
        for name, kind in contents.items():
            (out / name).mkdir() if kind == "dir" else (out / name).write_text(name)
        before = tree(out)
        ours = contents.get(MARKER_NAME) == "file"
        try:
            with staged_directory(out) as stage:
                (stage / "new.json").write_text("{}")
        except OutputError:
            assert not ours and contents
            assert tree(out) == before
        else:
            assert ours or not contents
            assert sorted(p.name for p in out.iterdir()) == [MARKER_NAME, "new.json"]
        assert sorted(p.name for p in Path(tmp).iterdir()) == ["out"]
