"""A stand-in reader process that leaves its output half-written, then exits.

Run as ``python -m tests.half_writing_child READER PATH OUT_DIR``; the exit code and
which file is cut short come from the environment variable HALF_WRITE (``error:3``,
``error:2``, ``meta:0``, or ``points:0``: a complete ``meta.json`` and the points array
cut short in its header).
"""

import json
import os
import sys
from pathlib import Path

from tasks.c3d_child import ARRAY_FILES, META_FILE

if __name__ == "__main__":
    which, code = os.environ.get("HALF_WRITE", "error:3").split(":")
    out = Path(sys.argv[3])
    if which in ARRAY_FILES:
        (out / META_FILE).write_text(json.dumps({"reader": "half", "rate": 100.0, "first_frame": 1,
                                                 "analog_rate": 0.0, "parameters": {}}))
        (out / ARRAY_FILES[which]).write_bytes(b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order'")
    else:
        (out / f"{which}.json").write_text('{"type": "Mem')
    sys.exit(int(code))
