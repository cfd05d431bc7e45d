"""Fail CI when a real-OpenGL oracle did not run: any test of tests/test_parity.py, or of
the lecture program, skipped (or none run), read from pytest's JUnit XML report."""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET

ORACLES = ("tests.test_parity", "tests.test_experiments_forward.test_lecture_example")


def main(report: str) -> int:
    cases = ET.parse(report).getroot().iter("testcase")
    ran, skipped = 0, []
    for case in cases:
        name = f"{case.get('classname')}.{case.get('name')}"
        if not name.startswith(ORACLES):
            continue
        skip = case.find("skipped")
        if skip is not None:
            skipped.append(f"{name}: {skip.get('message', '')}")
        else:
            ran += 1
    if skipped or not ran:
        print(f"check_oracles: {len(skipped)} oracle tests skipped, {ran} ran", file=sys.stderr)
        for line in skipped:
            print(f"  {line}", file=sys.stderr)
        return 1
    print(f"check_oracles: all {ran} real-OpenGL oracle tests ran")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
