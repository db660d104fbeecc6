"""The scoring subprocess: ``python -m leaderboard.workers.score_child``.

Runs ``monaco4d.evaluation.evaluate`` (the same code as ``monaco4d eval``) under the CPU-time and
address-space limits its parent set, and writes one JSON outcome file atomically:
``{"status": "ok", "summary", "details", "metric_version"}`` (exit 0),
``{"status": "invalid", "problems": [...]}`` (exit 3) or ``{"status": "limit", "error"}`` (exit 4).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

EXIT_OK, EXIT_INVALID, EXIT_LIMIT = 0, 3, 4


def _write(path: Path, obj: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".outcome.", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(obj, fh)
    os.replace(tmp, path)


def _public(problem: str, a: argparse.Namespace) -> str:
    """Problems name files relative to the submission; server paths are never shown to teams."""
    return problem.replace(str(a.submission) + os.sep, "").replace(str(a.submission), "submission").replace(
        str(a.gt), "<ground truth>")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--submission", required=True, type=Path)
    p.add_argument("--gt", required=True, type=Path)
    p.add_argument("--out", required=True, type=Path)  # outcome JSON
    p.add_argument("--vmaf", type=int, default=1)
    p.add_argument("--sequences", default="")
    p.add_argument("--delay", type=float, default=0.0)
    a = p.parse_args(argv)
    if a.delay > 0:
        time.sleep(a.delay)
    try:
        from leaderboard.services.results import json_safe
        from monaco4d.errors import FormatError
        from monaco4d.evaluation import InvalidSubmission, evaluate
        from monaco4d.metrics import METRIC_VERSION

        sequences = [s for s in a.sequences.split(",") if s] or None
        try:
            summary, details = evaluate(a.submission, a.gt, out_dir=None, sequences=sequences, vmaf=bool(a.vmaf),
                                        workers=1, progress=False, return_details=True)
        except InvalidSubmission as err:
            problems = [_public(str(x), a) for x in (err.problems or [str(err)])]
            _write(a.out, {"status": "invalid", "problems": problems})
            return EXIT_INVALID
        except FormatError as err:
            # a file that passed the header checks but is broken inside: the team's fault when it is
            # one of their files; a broken GT file is ours (exit non-zero -> platform retry)
            if Path(err.path).resolve().is_relative_to(a.submission.resolve()):
                _write(a.out, {"status": "invalid", "problems": [_public(str(err), a)]})
                return EXIT_INVALID
            raise
        _write(a.out, {"status": "ok", "summary": json_safe(summary), "details": json_safe(details),
                       "metric_version": str(summary.get("metric_version", METRIC_VERSION))})
        return EXIT_OK
    except MemoryError:
        _write(a.out, {"status": "limit", "error": "scoring exceeded the memory limit"})
        return EXIT_LIMIT


if __name__ == "__main__":
    sys.exit(main())
