"""Write ``tests/slow.txt``: the tests that took ``--seconds`` or more (default 2) in a
full run's JUnit report, less the oracles the fast suite keeps (``KEEP``).

    pytest --junitxml=report.xml && python tests/mark_slow.py report.xml

``pytest -m "not slow"`` then runs the rest (``conftest.py`` marks the listed tests).
A test not in the report (a new one) is fast until it is listed; listed tests that the
report does not hold stay listed.
"""

from __future__ import annotations

import argparse
import xml.etree.ElementTree as ET
from pathlib import Path

LIST = Path(__file__).resolve().parent / "slow.txt"

# Independent oracles the fast suite holds even where they take a few seconds.
KEEP = (
    "tests/test_gradients.py::test_lighting_gradients_random_points[directional-blinn]",
    "tests/test_fit.py::test_recovers_the_lecture_material[auto-lm]",
    "tests/test_kink_values.py::test_n_dot_l_n_dot_h_and_the_clamp",
    "tests/test_reduce.py::test_reduced_residuals_have_the_pixels_normal_equations[flat]",
)


def read(path: Path) -> list[str]:
    """The test ids in a list file (comments and blank lines left out)."""
    if not path.exists():
        return []
    lines = (line.strip() for line in path.read_text().splitlines())
    return [line for line in lines if line and not line.startswith("#")]


def node_id(case: ET.Element) -> str:
    module, name = case.get("classname", ""), case.get("name", "")
    return f"{module.replace('.', '/')}.py::{name}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("report", help="a full run's JUnit XML report")
    p.add_argument("--seconds", type=float, default=2.0)
    args = p.parse_args(argv)
    cases = list(ET.parse(args.report).getroot().iter("testcase"))
    seen = {node_id(case) for case in cases}
    slow = {
        node_id(case)
        for case in cases
        if float(case.get("time", 0)) >= args.seconds and node_id(case) not in KEEP
    }
    # Listed tests the report does not hold (run apart, or deselected) stay listed.
    slow |= {t for t in read(LIST) if t not in seen}
    slow = sorted(slow)
    header = (
        "# tests marked slow: each took --seconds or more in a run that tests/mark_slow.py\n"
        "# read (2 s in a full run, 2 to 3 s in runs of the fast suite); listed tests stay\n"
        "# listed\n"
    )
    LIST.write_text(header + "".join(f"{t}\n" for t in slow))
    print(f"{len(slow)} slow tests written to {LIST}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
