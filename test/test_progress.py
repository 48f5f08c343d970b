"""Progress bars: on a terminal's stderr for simulate (EF) and build-surrogate; none with --json
or when stderr is not a terminal (a pipe, a log file)."""

from __future__ import annotations

import fcntl
import os
import pty
import re
import struct
import subprocess
import sys
import termios
from pathlib import Path

import yaml

EXE = str(Path(sys.executable).parent / "knee-contact")
SMALL = {
    "contact": {"regions": {
        "medial": {"x_mm": [-26.0, 26.0], "z_mm": [-34.0, -8.0], "cells": [40, 20]},
        "lateral": {"x_mm": [-26.0, 26.0], "z_mm": [8.0, 34.0], "cells": [40, 20]}}},
    # a small design (this file tests the bars; the builds' results have their own tests): the 30 points a fit
    # needs, 3 loads
    "surrogate": {"points": 30, "loads_n": [10.0, 1510.0, 3010.0], "holdout_poses": 4,
                  "workers": 1, "kriging": {"starts": 1}},
}


def _run_on_tty(args: list[str], cwd: Path) -> tuple[int, str, str]:
    """Run the CLI with stderr on a pseudo-terminal; (status, stdout, what the terminal got)."""
    master, slave = pty.openpty()
    # A new pty is 0 columns wide, and tqdm draws a bar to the terminal's width: give it one.
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "COLUMNS": "100"}
    proc = subprocess.Popen([EXE, *args], stdout=subprocess.PIPE, stderr=slave, cwd=cwd, env=env, text=True)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    out = proc.stdout.read()
    proc.wait(timeout=120)
    os.close(master)
    return proc.returncode, out, b"".join(chunks).decode(errors="replace")


def test_simulate_ef_shows_a_bar_on_a_terminal_only(tmp_path):
    # A coarser grid, a quarter-second cycle and no scene: the bar follows the cycle's simulated time,
    # whatever the model and the cycle cost.
    cfg = tmp_path / "coarse.yaml"
    cfg.write_text(yaml.safe_dump({"contact": {"regions": {
        "medial": {"x_mm": [-26.0, 26.0], "z_mm": [-34.0, -8.0], "cells": [52, 26]},
        "lateral": {"x_mm": [-26.0, 26.0], "z_mm": [8.0, 34.0], "cells": [52, 26]}}},
        "dynamics": {"cycle_s": 0.25}}))
    run = ["simulate", "--backend", "ef", "--config", str(cfg), "--no-scene"]
    code, out, tty = _run_on_tty([*run, "--out", str(tmp_path / "a")], tmp_path)
    assert code == 0, tty
    assert re.search(r"ef cycle:\s+\d+%\|.*simulated time", tty), tty
    assert "ef cycle" not in out  # the bar is on stderr, the result on stdout
    code, out, tty = _run_on_tty([*run, "--json", "--out", str(tmp_path / "b")], tmp_path)
    assert code == 0 and tty.strip() == "" and out.lstrip().startswith("{")
    r = subprocess.run([EXE, *run, "--out", str(tmp_path / "c")], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0 and "%|" not in r.stderr  # stderr a pipe: quiet


def test_build_surrogate_shows_a_bar_on_a_terminal_not_with_json(tmp_path):
    cfg = tmp_path / "small.yaml"
    cfg.write_text(yaml.safe_dump(SMALL))
    code, _, tty = _run_on_tty(["build-surrogate", "--config", str(cfg), "--out", str(tmp_path / "m")], tmp_path)
    assert code == 0, tty
    assert re.search(r"static analyses:\s+\d+%\|", tty) and re.search(r"hold-out:\s+\d+%\|", tty), tty
    code, out, tty = _run_on_tty(["build-surrogate", "--config", str(cfg), "--rebuild", "--json", "--out",
                                  str(tmp_path / "m")], tmp_path)
    assert code == 0 and tty.strip() == "" and out.lstrip().startswith("{")
