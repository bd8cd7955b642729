"""solver.retain_freed_memory: repeated clearings in one process stop taking page faults."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import solver

HERE = Path(__file__).parent

# four clearings of one 100-agent market of two shapes (N = 96) in a fresh process; prints the
# minor page faults each clearing took
_PROBE = """
import json, resource, sys
sys.path.insert(0, {here!r})
import solver
retained = solver.retain_freed_memory() if {retain} else None
from markets import random_market
market = random_market(3, n=100, N=96, shapes=((3, 2), (6, 4)))
solver.warm_kernels()
faults = []
for _ in range(4):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    solver.clear(market)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({{"retained": retained, "faults": faults}}))
"""


def _faults(retain: bool) -> dict[str, object]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE.format(here=str(HERE), retain=retain)],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    result: dict[str, object] = json.loads(out.stdout)
    return result


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_clearings_after_the_first_reuse_freed_memory() -> None:
    """With freed memory retained, the clearings after the first take at least four times fewer
    page faults than with glibc's defaults, where each one's arrays are fresh pages again (measured
    alone: 0–10 against ~1700 per clearing; once, in a loaded test run, 339 in the fourth)."""
    kept = _faults(retain=True)
    default = _faults(retain=False)
    assert kept["retained"] is True
    kept_faults, default_faults = kept["faults"], default["faults"]
    assert isinstance(kept_faults, list) and isinstance(default_faults, list)
    assert 4 * sum(kept_faults[1:]) <= sum(default_faults[1:]), (kept_faults, default_faults)


def test_thresholds_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive"):
        solver.retain_freed_memory(mmap_threshold=0)
