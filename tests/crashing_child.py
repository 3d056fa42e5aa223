"""A stand-in reader process that dies by SIGSEGV, as a crashing C3D reader would."""

import os
import signal

if __name__ == "__main__":
    os.kill(os.getpid(), signal.SIGSEGV)
