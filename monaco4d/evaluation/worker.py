"""Evaluation worker process: ``python -m monaco4d.evaluation.worker``.

Reads pickled ``(index, ViewPlan, kwargs)`` jobs from stdin, scores each view and writes pickled
``(index, (status, value))`` to stdout; ``None`` or end of input stops it. Workers are fresh
interpreters (not forked), so they never inherit a half-initialised OpenCV/torch thread pool and
do not re-run the caller's ``__main__`` (which multiprocessing's spawn would).
"""

from __future__ import annotations

import os
import pickle
import sys


def main() -> int:
    import cv2

    cv2.setNumThreads(1)  # one process per core already; nested threads only oversubscribe
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # stray prints must not corrupt the result stream
    from monaco4d.evaluation.runner import run_view_job

    stdin = sys.stdin.buffer
    while True:
        try:
            job = pickle.load(stdin)
        except EOFError:
            break
        if job is None:
            break
        index, plan, kwargs = job
        pickle.dump((index, run_view_job(plan, kwargs)), out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
