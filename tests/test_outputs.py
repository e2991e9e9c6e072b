"""What people look at: the MeshCat HTML in a real browser, the plots, the diagram picture."""

import os
import shutil
import signal
import subprocess

import numpy as np
import pytest
from matplotlib import image

from conftest import in_ci, run_in_process, run_script

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(html, png, tmp_path, attempts=3, seconds=90):
    """Chromium's headless screenshot of `html`. Headless Chromium now and then writes nothing
    and never exits (seen once in CI), so each try runs in its own process group, is killed
    after `seconds`, and a fresh profile tries again."""
    for attempt in range(attempts):
        png.unlink(missing_ok=True)
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader",
               "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
               "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / f'chromium-profile-{attempt}'}",
               "--window-size=800,600", "--virtual-time-budget=10000", f"--screenshot={png}", f"file://{html}"]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            proc.wait(timeout=seconds)
        except subprocess.TimeoutExpired:
            pass
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        try:
            return image.imread(png)[..., :3]
        except (OSError, SyntaxError, ValueError):  # none written, or cut short by the kill
            continue
    pytest.fail(f"Chromium wrote no screenshot of {html} in {attempts} tries of {seconds} s")


def test_meshcat_html_shows_the_scene(recorded, tmp_path):
    if CHROMIUM is None:
        if in_ci():
            pytest.fail("CI=true but Chromium is not installed (.ci/run installs the Debian package)")
        pytest.skip("Chromium not installed (apt-get install chromium); CI always runs this test")
    html = recorded["html"]
    assert html.stat().st_size > 100_000
    png = tmp_path / "shot.png"
    rgb = screenshot(html, png, tmp_path)
    assert rgb.shape[0] > 100
    # the wooden table top: reddish-brown pixels, well away from the grey background
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    table = (r - b > 0.15) & (r > g) & (g > b)
    assert table.mean() > 0.01, f"only {table.mean():.3%} table-coloured pixels"
    assert rgb.std() > 0.05


def test_plots_of_the_dataset(recorded, tmp_path):
    proc = run_script("plot_demonstrations.py", "--data", recorded["h5"], "--out", tmp_path, check=True)
    written = proc.stdout.split()
    assert {p.rsplit("/", 1)[-1] for p in written} == {"ee_paths_3d.png", "ee_pose.png", "joints.png", "gripper.png", "cameras.png"}
    for p in written:
        img = image.imread(p)
        assert img.shape[0] > 200 and np.std(img) > 0.02


def test_plot_bad_input(tmp_path):
    proc = run_in_process("plot_demonstrations.py", "--data", tmp_path / "none.h5")
    assert proc.returncode == 2 and "no such file" in proc.stderr
    bad = tmp_path / "bad.h5"
    bad.write_text("not hdf5")
    proc = run_in_process("plot_demonstrations.py", "--data", bad)
    assert proc.returncode == 2 and "not a readable HDF5" in proc.stderr and "Traceback" not in proc.stderr
    # --debug: the same line, last, after the traceback of what caused it (h5py's own error)
    proc = run_in_process("plot_demonstrations.py", "--data", bad, "--debug")
    assert proc.returncode == 2 and "Traceback" in proc.stderr and "h5py" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("plot_demonstrations.py: error: ") and "not a readable HDF5" in proc.stderr.strip().splitlines()[-1]


def test_diagram_pictures_are_regenerated(tmp_path):
    if shutil.which("dot") is None and not in_ci():
        pytest.skip("Graphviz not installed (apt-get install graphviz)")
    run_script("draw_diagrams.py", "--out-dir", tmp_path, check=True)
    svg = (tmp_path / "record_diagram.svg").read_text()
    for name in ("scripted_demonstrator", "demonstration_recorder", "task_monitor", "station"):
        assert name in svg
    assert "joint_command" in (tmp_path / "station_diagram.svg").read_text()


def test_replay_html_shows_the_scene(tiny_policy, tmp_path):
    if CHROMIUM is None:
        if in_ci():
            pytest.fail("CI=true but Chromium is not installed (.ci/run installs the Debian package)")
        pytest.skip("Chromium not installed (apt-get install chromium); CI always runs this test")
    html = tmp_path / "replay.html"
    proc = run_script("replay.py", "--policy", tiny_policy[0], "--seed", 100000, "--seconds", 0.5, "--html", html,
                      "--json", check=True)
    assert "MeshCat replay" in proc.stdout and html.stat().st_size > 100_000
    rgb = screenshot(html, tmp_path / "replay.png", tmp_path)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    table = (r - b > 0.15) & (r > g) & (g > b)
    assert table.mean() > 0.01, f"only {table.mean():.3%} table-coloured pixels"


def test_the_hmlfd_console_command_runs_every_command(recorded, tmp_path, monkeypatch, capsys):
    """pip's console command `hmlfd`: its list names every command, each command's --help is its
    own (the prog `hmlfd <command>`), and one runs for real with the same one-line errors as
    its script."""
    import sys

    from hmlfd import cli
    from hmlfd.commands import COMMANDS, main

    hmlfd = shutil.which("hmlfd", path=os.path.dirname(sys.executable))
    assert hmlfd, "the console command is not installed (pip install -e .)"
    listing = subprocess.run([hmlfd, "--help"], capture_output=True, text=True)
    assert listing.returncode == 0 and all(f"  {name} " in listing.stdout for name in COMMANDS)
    # every command's own --help, in this process (importing each in its own would take a minute)
    monkeypatch.setattr(sys, "argv", ["hmlfd"])
    monkeypatch.setitem(cli._COMMAND_NAME, "prog", None)
    term = signal.getsignal(signal.SIGTERM)
    try:
        for name in COMMANDS:
            with pytest.raises(SystemExit) as stop:
                main([name, "--help"])
            out = capsys.readouterr().out
            assert stop.value.code == 0 and out.startswith(f"usage: hmlfd {name} ") and "--debug" in out, name
    finally:
        signal.signal(signal.SIGTERM, term)
    proc = subprocess.run([hmlfd, "plot-demos", "--data", recorded["h5"], "--out", tmp_path], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0 and len(proc.stdout.split()) == 5
    proc = subprocess.run([hmlfd, "plot-demos", "--data", tmp_path / "none.h5"], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith("hmlfd plot-demos: error: ") and "no such file" in proc.stderr
    proc = subprocess.run([hmlfd, "fly"], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown command 'fly'" in proc.stderr and "Traceback" not in proc.stderr
