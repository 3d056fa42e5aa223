"""A stand-in reader process killed by SIGKILL, as the kernel's out-of-memory killer or
an operator would kill it: from outside, whatever the file holds."""

import os
import signal

if __name__ == "__main__":
    os.kill(os.getpid(), signal.SIGKILL)
