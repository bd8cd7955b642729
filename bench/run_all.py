"""Run every benchmark, print its output, and record the run in bench/README.md.

    .venv/bin/python bench/run_all.py [--quick] [--no-readme]

``--quick`` runs smaller sizes (a smoke run: the numbers are not recorded).  Otherwise
the section between the ``results`` markers of bench/README.md is replaced by this run's
output and the machine it ran on (nproc, CPU model, date, library versions).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from common import machine

HERE = Path(__file__).resolve().parent
BEGIN, END = "<!-- results -->", "<!-- /results -->"

FULL = [
    ["bench_clear.py", "--processes", "3"],
    ["bench_scaling.py"],
    ["bench_shaping.py"],
]
QUICK = [
    ["bench_clear.py", "--quick", "--processes", "2"],
    ["bench_scaling.py", "--quick"],
    ["bench_shaping.py", "--quick"],
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, nothing recorded")
    parser.add_argument("--no-readme", action="store_true", help="do not rewrite bench/README.md")
    args = parser.parse_args()
    info = machine()
    lines = [f"{k}: {v}" for k, v in info.items()]
    print("\n".join(lines))
    blocks = []
    for cmd in QUICK if args.quick else FULL:
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, str(HERE / cmd[0]), *cmd[1:]], check=True, capture_output=True, text=True)
        took = time.perf_counter() - t0
        text = out.stdout.rstrip() + f"\n({' '.join(cmd)}: {took:.0f} s wall)"
        print("\n" + text, flush=True)
        blocks.append(text)
    if args.quick or args.no_readme:
        return
    readme = HERE / "README.md"
    body = readme.read_text()
    record = "\n".join(
        [
            BEGIN,
            "",
            f"Latest run: {info['date']} on {info['nproc']} × {info['cpu']} "
            f"(Python {info['python']}, numpy {info['numpy']}, scipy {info['scipy']}, cvxpy {info['cvxpy']}, "
            f"Clarabel {info['clarabel']}; kernels {info['kernels']}, malloc {info['allocator']}).",
            "",
            "```",
            "\n\n".join(blocks),
            "```",
            "",
            END,
        ]
    )
    head, _, rest = body.partition(BEGIN)
    _, _, tail = rest.partition(END)
    readme.write_text(head + record + tail)
    print(f"\nrecorded in {readme}")


if __name__ == "__main__":
    main()
