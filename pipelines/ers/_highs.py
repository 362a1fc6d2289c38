"""HiGHS instances that cannot write to stdout.

The first `highspy.Highs()` in a process prints its banner to fd 1 before any option can be
set (API-FACTS.md). Pipes carrying Parquet on stdout must stay clean and `--quiet` quiet, so
the first instance is built with fd 1 pointed at /dev/null.
"""

from __future__ import annotations

import os
import sys
import threading

import highspy

_lock = threading.Lock()
_banner_done = False


def new_highs(*, time_limit: float | None = None, mip_rel_gap: float | None = None,
              threads: int | None = None, seed: int = 0) -> highspy.Highs:
    """A silent `Highs` with the given limits."""
    global _banner_done
    with _lock:
        if not _banner_done:
            sys.stdout.flush()
            saved = os.dup(1)
            sink = os.open(os.devnull, os.O_WRONLY)
            try:
                os.dup2(sink, 1)
                h = highspy.Highs()
            finally:
                os.dup2(saved, 1)
                os.close(saved)
                os.close(sink)
            _banner_done = True
        else:
            h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("random_seed", int(seed))
    if time_limit is not None:
        h.setOptionValue("time_limit", float(max(time_limit, 1e-3)))
    if mip_rel_gap is not None:
        h.setOptionValue("mip_rel_gap", float(mip_rel_gap))
    if threads is not None:
        h.setOptionValue("threads", int(threads))
    return h
