"""Results on disk and the command line: round trips, interruption, errors and exit codes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import lecture_scene, small_scene

import clothsim
from clothsim.cli import main
from clothsim.results import load_result
from clothsim.scene import SolverName


def test_run_streams_every_frame_and_round_trips(tmp_out):
    scene = lecture_scene(12, duration=0.2)
    sim = clothsim.Simulation(scene)
    seen = []
    sim.run(tmp_out, on_frame=lambda done, total: seen.append(sim.positions))
    result = load_result(tmp_out)
    assert result.status == "complete"
    assert result.positions.shape == (scene.simulation.frame_count + 1, 144, 3)
    assert isinstance(result.positions, np.memmap)
    np.testing.assert_array_equal(result.positions[1:], np.stack(seen))
    np.testing.assert_allclose(result.times, np.arange(result.frame_count) / 30.0)
    np.testing.assert_array_equal(result.faces, sim.faces)
    assert result.scene.to_dict() == scene.to_dict()
    # the final frame as OBJ, re-read with the mesh library
    import trimesh

    mesh = trimesh.load(tmp_out / "final.obj", process=False, maintain_order=True)
    np.testing.assert_allclose(mesh.vertices, result.positions[-1], atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, result.faces)


def test_interrupted_run_leaves_finished_frames_readable(tmp_out):
    sim = clothsim.Simulation(lecture_scene(12, duration=1.0))

    def stop(done, total):
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sim.run(tmp_out, on_frame=stop)
    result = load_result(tmp_out)
    assert result.status == "interrupted"
    assert result.frame_count == 4  # the initial frame and three simulated ones
    assert np.isfinite(result.positions).all()


def test_killed_run_leaves_finished_frames_readable(tmp_path):
    """kill -9 in the middle of a run: the frames already written load; a partial frame is ignored."""
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "clothsim.cli",
            "run",
            "sphere",
            "--resolution",
            "24",
            "--duration",
            "60",
            "--out",
            str(out),
            "--quiet",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            if (out / "times.bin").exists() and (out / "times.bin").stat().st_size >= 8 * 5:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the run wrote no frames")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    result = load_result(out)
    assert result.status == "running"  # never closed
    assert result.frame_count >= 5
    assert np.isfinite(result.positions).all()
    assert result.positions[0, :, 1].max() == pytest.approx(0.6)


def run_cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "clothsim.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def test_cli_run_writes_a_result_and_a_summary(tmp_path):
    proc = run_cli(
        "run", "sphere", "--resolution", "16", "--frames", "6", "--out", str(tmp_path / "r"), "--quiet"
    )
    assert proc.returncode == 0, proc.stderr
    assert "6 frames" in proc.stdout and "real time" in proc.stdout and str(tmp_path / "r") in proc.stdout
    result = load_result(tmp_path / "r")
    assert result.frame_count == 7 and result.positions.shape[1] == 256


def test_a_folder_named_like_a_bundled_scene_does_not_hide_it(tmp_path, monkeypatch):
    """`clothsim run sphere --out sphere` leaves a folder named sphere; `run sphere` there must
    still mean the bundled scene, while a file of that name is the scene it names."""
    from clothsim.cli import _resolve_scene_argument, bundled_scene_path

    monkeypatch.chdir(tmp_path)
    (tmp_path / "sphere").mkdir()
    assert _resolve_scene_argument("sphere") == bundled_scene_path("sphere")
    (tmp_path / "hanging").write_text("[simulation]\n", encoding="utf-8")
    assert _resolve_scene_argument("hanging") == Path("hanging")
    assert _resolve_scene_argument("mine.toml") == Path("mine.toml")  # not found: load_scene says so


def test_summary_says_when_the_first_frame_compiled_the_kernels():
    """A first run spends most of its first frame compiling the kernels: the summary says so and
    gives the real-time factor of the frames after it; a warm run's summary does not."""
    from clothsim.cli import summary_line

    cold = summary_line(60, 2.0, 101.0, 100.0, "out/sphere")
    assert cold.startswith("clothsim: 60 frames (2.00 s simulated) in 101.00 s, 0.02x real time")
    assert "100.0 s of it in the first frame, compiling the kernels" in cold
    assert "2x real time after it" in cold  # 59 frames (1.967 s) in 1 s
    assert cold.endswith("-> out/sphere")
    warm = summary_line(60, 2.0, 1.0, 0.02, "out/sphere")
    assert warm == "clothsim: 60 frames (2.00 s simulated) in 1.00 s, 2x real time -> out/sphere"
    assert "compiling" not in summary_line(60, 2.0, 1.5, 0.9, "out")  # slow, but under a second
    assert "compiling" not in summary_line(1, 1 / 30, 90.0, 90.0, "out")  # no other frame to compare


def test_summary_gives_the_simulations_own_speed_when_a_video_is_rendered():
    """`--video` and the demo render every frame as it is simulated: the summary's wall time and
    real-time factor are the whole command's, and it says how much of it the rendering took and
    how fast the simulation alone ran (also after a first frame that compiled the kernels)."""
    from clothsim.cli import summary_line

    line = summary_line(60, 2.0, 3.0, 0.02, "out/sphere", rendering=2.0)
    assert line == (
        "clothsim: 60 frames (2.00 s simulated) in 3.00 s, 0.67x real time"
        " (2.0 s of it rendering the video, the simulation alone 2x real time) -> out/sphere"
    )
    cold = summary_line(60, 2.0, 103.0, 100.0, "out/sphere", rendering=2.0)
    assert "2.0 s of it rendering the video, the simulation alone 0.02x real time; " in cold
    # 59 frames (1.967 s) in 103 - 2 - 100 = 1 s
    assert "100.0 s of it in the first frame, compiling the kernels" in cold
    assert "2x real time after it, not counting the rendering)" in cold


def test_cli_overrides_reach_the_result(tmp_path):
    proc = run_cli(
        "run",
        "hanging",
        "--resolution",
        "8",
        "6",
        "--duration",
        "0.1",
        "--solver",
        "mass-spring",
        "--substeps",
        "400",
        "--no-self-collision",
        "--out",
        str(tmp_path / "r"),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    result = load_result(tmp_path / "r")
    scene = result.scene
    assert scene.cloth.resolution == (8, 6)
    assert scene.simulation.solver is SolverName.MASS_SPRING and scene.simulation.substeps == 400
    assert scene.cloth.self_collision is False  # on by default
    assert result.frame_count == 4


@pytest.mark.parametrize(
    "args,words",
    [
        (["run", "no-such-scene.toml"], ["no-such-scene.toml", "not found"]),
        (["run", "sphere", "--resolution", "1"], ["resolution", "integers >= 2"]),
        (["run", "sphere", "--frames", "0"], ["--frames", ">= 1"]),
        (["run", "sphere", "--solver", "euler"], ["--solver", "euler"]),
        (["run", "sphere", "--duration", "nan"], ["--duration"]),
        (["frobnicate"], ["frobnicate"]),
    ],
)
def test_cli_bad_input_exits_2_without_traceback_or_output(tmp_path, args, words):
    proc = run_cli(*args, "--out", str(tmp_path / "r")) if args[0] == "run" else run_cli(*args)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    for word in words:
        assert word in proc.stderr
    assert not (tmp_path / "r").exists()


def test_cli_bad_scene_file_exits_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[colliders]]\nshape = 'sphere'\nradius = -0.3\n")
    proc = run_cli("run", str(bad), "--out", str(tmp_path / "r"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert (
        f"{bad}: [[colliders]] #1" in proc.stderr and "radius = -0.3" in proc.stderr and "> 0" in proc.stderr
    )
    assert not (tmp_path / "r").exists()


def test_cli_refuses_to_overwrite_a_foreign_directory(tmp_path):
    target = tmp_path / "mine"
    target.mkdir()
    (target / "thesis.tex").write_text("precious")
    assert main(["run", "sphere", "--resolution", "8", "--frames", "1", "--out", str(target), "--quiet"]) == 2
    assert (target / "thesis.tex").read_text() == "precious"
    assert sorted(p.name for p in target.iterdir()) == ["thesis.tex"]


def test_cli_blow_up_exits_1_and_keeps_earlier_frames(tmp_path, capsys):
    scene = tmp_path / "unstable.toml"
    scene.write_text(
        '[simulation]\nsolver = "mass-spring"\nsubsteps = 1\nduration = 2.0\n[cloth]\nresolution = [16, 16]\n'
    )
    code = main(["run", str(scene), "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and "unstable" in err and "more substeps" in err
    result = load_result(tmp_path / "r")
    assert result.status == "failed"
    assert result.frame_count >= 1 and np.isfinite(result.positions).all()


def test_python_api_matches_design(tmp_out):
    scene = clothsim.load_scene(clothsim.cli.bundled_scene_path("sphere"))
    sim = clothsim.Simulation(small_scene(resolution=6, duration=0.1))
    sim.step_frame()
    assert sim.positions.shape == (36, 3) and sim.velocities.shape == (36, 3)
    assert sim.faces.shape == (50, 3) and sim.time == pytest.approx(1 / 30)
    assert scene.cloth.resolution == (64, 64)
    out = sim.run(out=tmp_out)
    assert clothsim.load_result(out).frame_count == 4  # frame 1 (already simulated) + 3 more


@pytest.mark.parametrize("quiet", [False, True])
def test_run_prints_the_librarys_notice_of_a_first_compile(tmp_path, capsys, monkeypatch, quiet):
    """A first compile of the kernels logs a notice (`clothsim.kernel_cache.compile_kernel`, here
    logged by a stand-in during the first frame): `clothsim run` prints it as a line of its own
    on stderr, not with --quiet, and leaves the logger as it found it."""
    import logging

    scene = tmp_path / "small.toml"
    scene.write_text("[simulation]\nduration = 0.1\n[cloth]\nresolution = [8, 8]\n")
    step_frame = clothsim.Simulation.step_frame

    def first_frame_compiles(self):
        if self.frame == 0:
            logging.getLogger("clothsim.kernel_cache").info("compiling the kernels (stand-in)")
        step_frame(self)

    monkeypatch.setattr(clothsim.Simulation, "step_frame", first_frame_compiles)
    logger = logging.getLogger("clothsim")
    handlers, level = list(logger.handlers), logger.level
    args = ["run", str(scene), "--out", str(tmp_path / "r")] + (["--quiet"] if quiet else [])
    assert main(args) == 0
    lines = capsys.readouterr().err.splitlines()
    assert ("clothsim: compiling the kernels (stand-in)" in lines) != quiet
    assert logger.handlers == handlers and logger.level == level
