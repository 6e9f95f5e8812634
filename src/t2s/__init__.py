"""t2s: Tokenized Skill Scaling for lifelong robot imitation learning on LIBERO."""

from t2s.numerics import pin_kernels

__version__ = "0.1.0"
pin_kernels()  # before numpy is first imported: the simulator's arithmetic, one path on every CPU


class T2SError(Exception):
    """A user-facing error: the message says what is wrong, where, and how to fix it.

    The CLI prints these without a traceback; everything else is a bug.
    """
