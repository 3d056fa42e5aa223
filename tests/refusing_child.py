"""A stand-in reader that refuses every file, as an older, stricter reader did; run as
``python -m tests.refusing_child READER PATH OUT_DIR``."""

import json
import sys
from pathlib import Path

if __name__ == "__main__":
    (Path(sys.argv[3]) / "error.json").write_text(json.dumps({"type": "ValueError", "message": "not supported"}))
    sys.exit(2)
