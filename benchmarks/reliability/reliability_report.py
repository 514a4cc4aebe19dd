"""The reliability table of docs/reliability.md, from the fault-injection suite itself.

Runs ``tests/test_reliability.py`` (slow tests included) with every repeatable fault injected
``--repeats`` times (``RICOL_FAULT_REPEATS``; seeds differ between repeats), collects what each
test noted (``RICOL_FAULT_REPORT``: a "tried" line when a faulty run starts, a "survived" line with
the rows lost when every check of it passed) and prints the table: fault, how injected, runs
tried, survived, rows lost. Writes docs/benchmarks/reliability.json and, with ``--write-doc``,
replaces the table between the markers in docs/reliability.md.

    python benchmarks/reliability/reliability_report.py --repeats 3 --write-doc   # ~25 minutes on 2 cores
    python benchmarks/reliability/reliability_report.py --repeats 3 -k "power_loss" --write-doc   # only those tests

With ``-k`` only the selected tests run (pytest's ``-k``); their rows replace the same faults'
rows of the existing JSON and new faults are added after them, the other rows are kept as they
were, and the JSON lists every run that contributed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "reliability.md"
BEGIN, END = "<!-- reliability-table:begin -->", "<!-- reliability-table:end -->"


def table(entries: list[dict]) -> list[dict]:
    faults: dict[str, dict] = {}
    for entry in entries:
        row = faults.setdefault(entry["fault"], {"fault": entry["fault"], "how": "", "tried": 0, "survived": 0, "rows_lost": 0})
        if entry["event"] == "tried":
            row["tried"] += 1
            row["how"] = entry["how"]
        else:
            row["survived"] += 1
            row["rows_lost"] += entry["rows_lost"]
    return list(faults.values())


def markdown(rows: list[dict]) -> str:
    lines = ["| fault | how injected | runs tried | survived | rows lost |", "|---|---|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['fault']} | {r['how']} | {r['tried']} | {r['survived']} | {r['rows_lost']} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--write-doc", action="store_true")
    parser.add_argument("-k", dest="select", default=None, help="pytest -k expression: rerun only these tests")
    parser.add_argument("--out", default=str(ROOT / "docs" / "benchmarks" / "reliability.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        report = Path(folder) / "faults.jsonl"
        env = dict(os.environ, RICOL_FAULT_REPEATS=str(args.repeats), RICOL_FAULT_REPORT=str(report),
                   HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
        started = time.perf_counter()
        command = [sys.executable, "-m", "pytest", "tests/test_reliability.py", "-q", "-p", "no:cacheprovider"]
        if args.select:
            command += ["-k", args.select]
        result = subprocess.run(command, cwd=str(ROOT), env=env, capture_output=True, text=True)
        seconds = time.perf_counter() - started
        entries = [json.loads(line) for line in report.read_text().splitlines()] if report.exists() else []
    summary = result.stdout.strip().splitlines()[-1] if result.stdout.strip() else result.stderr[-500:]
    rows = table(entries)
    run = {"command": "python benchmarks/reliability/reliability_report.py --repeats " + str(args.repeats)
           + (f" -k {args.select!r}" if args.select else ""), "repeats": args.repeats, "pytest": summary,
           "seconds": round(seconds)}
    runs = [run]
    if args.select and Path(args.out).exists():   # merge: the faults rerun replace their rows
        previous = json.loads(Path(args.out).read_text())
        fresh = {r["fault"]: r for r in rows}
        rows = [fresh.pop(r["fault"], r) for r in previous["faults"]] + list(fresh.values())
        runs = previous.get("runs") or [{k: previous[k] for k in ("repeats", "pytest", "seconds") if k in previous}]
        runs = runs + [run]
    Path(args.out).write_text(json.dumps({"runs": runs, "faults": rows}, indent=2))
    text = markdown(rows)
    print(text)
    print(f"\npytest: {summary} ({seconds:.0f} s)")
    if args.write_doc:
        doc = DOC.read_text()
        start, end = doc.index(BEGIN) + len(BEGIN), doc.index(END)
        DOC.write_text(doc[:start] + "\n" + text + "\n" + doc[end:])
    sys.exit(result.returncode)


if __name__ == "__main__":
    main()
