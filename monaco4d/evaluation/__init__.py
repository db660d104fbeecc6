"""Evaluation of submissions: :func:`evaluate` (validate, score, report) — the code behind
``monaco4d eval`` and the leaderboard's scoring workers."""

from __future__ import annotations

from monaco4d.evaluation.runner import SUMMARY_FORMAT_VERSION, InvalidSubmission, evaluate, score_view

__all__ = ["SUMMARY_FORMAT_VERSION", "InvalidSubmission", "evaluate", "score_view"]
