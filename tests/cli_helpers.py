"""Running the real `fdir` command in tests, and what a refused input must look like."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

FDIR = str(Path(sys.executable).parent / "fdir")


def fdir(*args, timeout=120, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([FDIR, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kwargs)


def one_line_error(done, *words) -> str:
    """Exit 2, exactly one line on stderr, naming every one of `words`, and no traceback."""
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    assert len(lines) == 1, done.stderr
    assert "Traceback" not in done.stderr
    for word in words:
        assert str(word) in lines[0], (word, lines[0])
    return lines[0]
