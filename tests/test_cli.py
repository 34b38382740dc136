"""`rt-balance run`, `view` and `library info`: the summary, the recording, one-sentence errors."""

import subprocess
import sys

import pytest
from rerun.chunk import RrdReader

import rt_balance.cli as cli
from rt_balance.cli import main


def one_sentence(err: str) -> None:
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1, err
    assert lines[0].startswith("rt-balance: ") and lines[0].endswith(".")
    assert "Traceback" not in err


def test_run_prints_the_summary_and_writes_the_recording(tmp_path, capsys):
    out = tmp_path / "lqr.rrd"
    code = main(
        [
            "run",
            "--controller",
            "lqr",
            "--truth",
            "--push",
            "20",
            "--duration",
            "1",
            "--output",
            str(out),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "balanced for 1.00 s (100 steps)" in text
    assert "final push estimate 20.00 N at 0.653 m" in text
    assert "total cost (eq. 1)" in text and "p99" in text and "missed deadlines 0" in text
    assert f"recording {out}" in text
    steps = set()
    for chunk in RrdReader(str(out)).stream().to_chunks():
        if chunk.entity_path == "/torques/applied" and not chunk.is_static:
            steps |= set(chunk.to_record_batch().column("step").to_pylist())
    assert steps == set(range(100))


def test_run_reports_a_fall(tmp_path, capsys):
    code = main(
        ["run", "--controller", "lqr", "--truth", "--push", "45", "--duration", "3", "--no-record"]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "fell at" in text and ("foot" in text or "angle" in text)
    assert "recording off" in text


def test_run_with_a_force_offset_reports_its_estimate(capsys):
    """The default controller finds the sensor's offset of f_z and the summary says it."""
    code = main(["run", "--force-offset=0,2", "--duration", "0.5", "--no-record"])
    assert code == 0
    text = capsys.readouterr().out
    assert "balanced for 0.50 s" in text
    offset = float(text.split("f_z offset ")[1].split(" N")[0])
    assert offset == pytest.approx(2.0, abs=0.1)


def test_run_profiles_and_the_realtime_clock(capsys):
    for extra in (
        ["--profile", "pulse", "--push", "30", "--pulse", "0.2"],
        ["--profile", "sequence", "--sequence", "5,10", "--hold", "0.1"],
        ["--profile", "impulse", "--velocity=-0.2,0"],
        ["--force-offset=0.5,-2"],
    ):
        code = main(
            ["run", "--controller", "lqr", "--truth", "--duration", "0.3", "--no-record", *extra]
        )
        assert code == 0, extra
        assert "balanced for 0.30 s" in capsys.readouterr().out
    code = main(
        [
            "run",
            "--controller",
            "lqr",
            "--truth",
            "--push",
            "10",
            "--duration",
            "0.3",
            "--no-record",
            "--realtime",
        ]
    )
    assert code == 0
    assert "(realtime clock)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, words",
    [
        (["run", "--no-such-option"], "unrecognized arguments"),
        (["run", "--push", "900"], "out of range"),
        (["run", "--push", "10", "--location", "2.0"], "off the torso"),
        (["run", "--library", "/no/such/library.npz"], "library file not found"),
        (["run", "--controller", "lqr", "--output", "/proc/none/run.rrd"], "cannot write"),
        (["run", "--controller", "lqr", "--output", "run.txt"], ".rrd"),
        (["run", "--duration", "-1"], "duration"),
        (["run", "--controller", "fancy"], "invalid choice"),
        (["run", "--profile", "impulse", "--velocity", "1,2,3"], "needs 2 joint velocities"),
        (["run", "--sequence", "1,x"], "not a comma-separated list"),
        (["run", "--force-offset", "2"], "needs 2 forces"),
        (["view", "/no/such/run.rrd"], "recording not found"),
        (["library", "build", "--held-plans"], "needs --file"),
        ([], "required"),
    ],
)
def test_bad_input_is_one_sentence_and_exit_code_2(argv, words, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    one_sentence(err)
    assert words in err


def test_a_damaged_library_file_is_refused(tmp_path, capsys):
    bad = tmp_path / "lib.npz"
    bad.write_bytes(b"not a library")
    assert main(["run", "--library", str(bad), "--no-record"]) == 2
    one_sentence(capsys.readouterr().err)


def test_view_spawns_the_viewer(tmp_path, monkeypatch, capsys):
    rrd = tmp_path / "run.rrd"
    rrd.write_bytes(b"")
    spawned = []
    monkeypatch.setattr(cli.shutil, "which", lambda name: f"/usr/bin/{name}")
    monkeypatch.setattr(cli.subprocess, "Popen", lambda cmd, **kw: spawned.append(cmd))
    assert main(["view", str(rrd)]) == 0
    assert spawned == [["/usr/bin/rerun", str(rrd)]]
    monkeypatch.setattr(cli.shutil, "which", lambda name: None)
    assert main(["view", str(rrd)]) == 2
    one_sentence(capsys.readouterr().err.splitlines()[-1])


def test_the_entry_point_runs_as_a_program():
    res = subprocess.run(
        [sys.executable, "-m", "rt_balance.cli", "run", "--push", "1000"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 2
    one_sentence(res.stderr)


@pytest.mark.parametrize(
    "extra, label",
    [
        (["--estimator", "ekf"], "(EKF)"),
        (["--law", "nearest"], "(IMM estimator)"),
        ([], "(IMM estimator)"),
    ],
)
def test_run_takes_the_estimator_and_the_law(extra, label, capsys):
    code = main(["run", "--duration", "0.3", "--push", "10", "--no-record", *extra])
    assert code == 0
    out = capsys.readouterr().out
    assert label in out and "balanced for 0.30 s" in out


def test_library_info_says_when_the_plans_are_held(tmp_path, capsys):
    """`library info` prints the regions, and says so of a library built with held plans."""
    import rt_balance as rb
    from rt_balance.library.build import BuildSettings, build_library

    robot = rb.Robot.paper()
    settings = BuildSettings(horizon=100, r_grid=(0.653,), p_max=10.0, impulse_velocities=())
    for held in (False, True):
        path = tmp_path / f"held-{held}.npz"
        library = build_library(
            robot,
            BuildSettings(**{**settings.__dict__, "held_plans": held}),
            work_dir=tmp_path / str(held),
        )
        library.save(path)
        assert main(["library", "info", str(path)]) == 0
        out = capsys.readouterr().out
        assert f"library {path}: {library.size} trajectories" in out
        assert "r = 0.653 m: [" in out
        assert ("held plans" in out) is held
