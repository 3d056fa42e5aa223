"""A stand-in reader process that stops itself (SIGSTOP), as a reader stalled on a
hung network filesystem or starved on a loaded machine would: it never finishes."""

import os
import signal

if __name__ == "__main__":
    os.kill(os.getpid(), signal.SIGSTOP)
