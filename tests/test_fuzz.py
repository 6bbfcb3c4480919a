"""Seeded, time-bounded mutation fuzzing of every reader (tests/fuzz_readers.py), under a memory limit.

Fails on any exception other than rotorreg's own errors, on a Python warning, on an input that takes
more than 10 s (a hang), or on memory beyond the limit (MemoryError). A longer run for development:
``.venv/bin/python tests/fuzz_readers.py --seconds 600 --seed N``.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).with_name("fuzz_readers.py")
SECONDS = float(os.environ.get("ROTORREG_FUZZ_SECONDS", "40"))
MEMORY = 3 << 30            # address space: numpy, plyfile, trimesh and the inputs, with room, and no more


def _limit():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY, MEMORY))


@pytest.mark.skipif(not hasattr(resource, "RLIMIT_AS"), reason="needs RLIMIT_AS")
def test_every_reader_survives_mutated_files(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--seconds", str(SECONDS), "--seed", "20261215",
                           "--keep", str(tmp_path)], capture_output=True, text=True, timeout=SECONDS + 120,
                          preexec_fn=_limit)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "0 failures" in proc.stdout and "inputs over" in proc.stdout
    count = int(proc.stdout.split("fuzz: ")[1].split()[0])
    assert count > 1000, proc.stdout              # the run really exercised the readers
