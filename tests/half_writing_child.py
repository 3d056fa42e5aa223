"""A stand-in reader process that leaves its output half-written, then exits.

Run as ``python -m tests.half_writing_child READER PATH OUT_DIR``; the exit code and
which file is cut short come from the environment variable HALF_WRITE (``error:3``,
``error:2`` or ``meta:0``).
"""

import os
import sys
from pathlib import Path

if __name__ == "__main__":
    which, code = os.environ.get("HALF_WRITE", "error:3").split(":")
    out = Path(sys.argv[3])
    (out / f"{which}.json").write_text('{"type": "Mem')
    sys.exit(int(code))
