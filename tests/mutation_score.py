"""The mutation score per module from a finished ``mutmut run`` (tests/mutation_report.md).

Reads mutmut's results (``mutants/diffshade/*.meta``) and the survivors judged equivalent
(the mutant names in backquotes in the "Equivalent survivors" section of
``tests/mutation_report.md``), and prints, per module: mutants, killed (a test failed),
timed out, survived and judged equivalent, survived and not equivalent (a gap in the
tests), and the score: (killed + timed out) / (mutants - equivalent). Lists every
survivor not judged equivalent, and every mutant named as equivalent that was killed
(so the list stays honest). Exit status 1 if a module scores below 90%.

    python tests/mutation_score.py [--markdown]
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
REPORT = ROOT / "tests" / "mutation_report.md"
MODULES = ("_lighting", "_raster", "_report", "_separable")
KILLED = {1, 3}  # a test failed (3: pytest's internal error, e.g. the mutant broke an import)
TIMEOUT = {36, -24, 24, 152, 255}


def equivalent_names(text: str) -> set[str]:
    section = text.split("## Equivalent survivors", 1)[-1].split("\n## ", 1)[0]
    return set(re.findall(r"`(diffshade\.[\w.]+__mutmut_\d+)`", section))


def main(argv: list[str]) -> int:
    equivalent = equivalent_names(REPORT.read_text()) if REPORT.exists() else set()
    rows, gaps, wrong = [], [], []
    ok = True
    for module in MODULES:
        meta = ROOT / "mutants" / "diffshade" / f"{module}.py.meta"
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        total = len(codes)
        killed = sum(c in KILLED for c in codes.values())
        timeout = sum(c in TIMEOUT for c in codes.values())
        survived = [k for k, c in codes.items() if c == 0]
        other = {k: c for k, c in codes.items() if c not in KILLED | TIMEOUT | {0}}
        eq = [k for k in survived if k in equivalent]
        gaps += [k for k in survived if k not in equivalent]
        wrong += [k for k in codes if k in equivalent and codes[k] != 0]
        score = (killed + timeout) / max(total - len(eq), 1)
        ok &= score >= 0.9
        rows.append((module, total, killed, timeout, len(eq), len(survived) - len(eq), score))
        if other:
            print(f"{module}: {len(other)} mutants not run or not judged: {sorted(other)[:5]} ...")
    if "--markdown" in argv:
        print("| module | mutants | killed | timed out | equivalent | survived | score |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for m, t, k, to, e, s, sc in rows:
            print(f"| `diffshade/{m}.py` | {t} | {k} | {to} | {e} | {s} | {100 * sc:.1f}% |")
    else:
        for m, t, k, to, e, s, sc in rows:
            print(f"{m:12s} mutants {t:4d} killed {k:4d} timeout {to:3d} equivalent {e:3d} "
                  f"survived {s:3d} score {100 * sc:5.1f}%")  # fmt: skip
    for k in gaps:
        print("survived, not judged equivalent:", k)
    for k in wrong:
        print("named equivalent but not a survivor:", k)
    return 0 if ok and not wrong else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
