"""Archives one loose capture and dies the instant its package (or its refused
original) has been renamed into ``captures/`` (``quarantine/``): a writer killed between
the move and whatever it does next.

Usage: python -m tests.kill_after_move_child SOURCE ARCHIVE captures|quarantine
"""

import os
import sys
from pathlib import Path

KILLED_EXIT = 9


def main(source: str, archive: str, where: str) -> None:
    real_rename = os.rename
    into = (Path(archive) / where).resolve()

    def rename_then_die(src, dst, *args, **kwargs):
        real_rename(src, dst, *args, **kwargs)
        if Path(dst).resolve().parent == into:
            os._exit(KILLED_EXIT)

    os.rename = rename_then_die
    from flows import work
    from flows.jobs import CaptureUnit

    work.archive_capture(CaptureUnit(path=source, session={"kind": "loose"}, role="loose"), archive)
    sys.exit(3)  # the move never happened


if __name__ == "__main__":
    main(*sys.argv[1:4])
