"""Running the experiment scripts from tests: one subprocess each, with their own flags."""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import diffshade as ds

REPO = Path(__file__).resolve().parent.parent
EXPERIMENTS = REPO / "experiments"


class Started:
    """``experiments/SCRIPT [--quick] --out OUT ARGS`` running in its own process (as a user
    runs it, with its own JAX and flags); :meth:`result` waits for it."""

    def __init__(self, script: str, out: Path, *args: str, quick: bool = True) -> None:
        env = dict(os.environ)
        # The script sets diffshade's own XLA flags. JAX_DISABLE_MOST_OPTIMIZATIONS goes
        # along (tests/conftest.py): without XLA's optimizations the quick runs of
        # model_selection, identifiability and speed_vs_accuracy took 20-23% less CPU,
        # stability's the same. So does the session's compilation cache: the runs share
        # programs with each other and with the tests (their CPU 120 s -> 105 s in the
        # whole suite; the tests check their findings, not their compile times).
        env.pop("XLA_FLAGS", None)
        command = [sys.executable, str(EXPERIMENTS / script), *(["--quick"] if quick else [])]
        self.script, self.out = script, out
        self.process = subprocess.Popen(
            [*command, "--out", str(out), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        self._result: subprocess.CompletedProcess | None = None

    def result(self, timeout: int = 1200) -> subprocess.CompletedProcess:
        """The finished run; fails the test on a non-zero exit or a timeout (20 minutes:
        a quick run takes about 2 alone, and measured 6 on this 2-core machine while
        other jobs kept it at a load of 10)."""
        if self._result is None:
            try:
                stdout, stderr = self.process.communicate(timeout=timeout)
            except subprocess.TimeoutExpired as e:
                self.process.kill()
                stdout, stderr = self.process.communicate()
                message = f"{self.script} ran past {timeout} s:\n{stdout}\n{stderr}"
                raise AssertionError(message) from e
            self._result = subprocess.CompletedProcess(
                self.process.args, self.process.returncode, stdout, stderr
            )
        r = self._result
        assert r.returncode == 0, f"{self.script} exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
        return r


def run_script(
    script: str, out: Path, *args: str, quick: bool = True, timeout: int = 1200
) -> subprocess.CompletedProcess:
    """Run ``experiments/SCRIPT [--quick] --out OUT ARGS`` to the end."""
    return Started(script, out, *args, quick=quick).result(timeout)


def import_script(name: str):
    """The experiment module ``name`` (for its constants and helpers)."""
    sys.path.insert(0, str(EXPERIMENTS))
    try:
        return __import__(name)
    finally:
        sys.path.remove(str(EXPERIMENTS))


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """A CSV file's header and rows."""
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def check_png(path: Path, min_size: tuple[int, int], max_bytes: int = 500_000) -> np.ndarray:
    """A chart: readable, at least ``min_size`` pixels, not blank, small enough to commit."""
    assert 0 < path.stat().st_size < max_bytes, path
    img = ds.read_image(path)
    assert img.ndim == 3 and img.shape[0] >= min_size[0] and img.shape[1] >= min_size[1]
    assert np.all(np.isfinite(img)) and float(img.std()) > 0.01  # not a blank canvas
    return img


def finite(value: str) -> float:
    """A CSV cell as a finite float."""
    x = float(value)
    assert math.isfinite(x), value
    return x
