"""Run every micro-benchmark under benchmarks/ and print every figure (docs/benchmarks.md).

    python benchmarks/run_all.py                 # each bench_*.py with its own defaults
    python benchmarks/run_all.py --quick         # the light arguments below (minutes on a 2-core box)
    python benchmarks/run_all.py --only render synth --timeout 900
    python benchmarks/run_all.py --list

Each benchmark runs as its own process (so one that crashes or hangs does not take the others with it),
its output streamed as it comes; a summary table at the end gives each one's exit status and wall time.
Exit status 1 when any benchmark failed or timed out.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# --quick: arguments that keep each benchmark short (every flag here is one the script defines)
QUICK_ARGS: dict[str, list[str]] = {
    "bench_bench": ["--repeat", "1"],
    "bench_download": ["--mb", "16", "--workers", "1", "2", "--repeat", "1"],
    "bench_eval": ["--preset", "tiny", "--repeat", "1"],
    "bench_fastflowgs": ["--frames", "3", "--iters", "5", "--variants", "base,full"],
    "bench_losses": ["--reps", "5"],
    "bench_leaderboard": ["--seconds", "2", "--concurrency", "10", "--teams", "10"],
    "bench_methods": ["--repeat", "1"],
    "bench_motion": ["--gaussians", "5000", "--repeat", "1"],
    "bench_reconstruction": ["--frames", "2", "--iters", "5"],
    "bench_render": ["--quick", "--reps", "2", "--no-memory"],
    "bench_synth": ["--presets", "tiny"],
    "bench_tracks": ["--repeat", "1"],
    "bench_viewer": ["--splats", "20000"],
}


def discover() -> list[str]:
    return sorted(p.stem for p in HERE.glob("bench_*.py"))


def run_one(name: str, args: list[str], timeout: float | None) -> tuple[int | None, float]:
    """Run one benchmark, streaming its output; returns (exit status or None on timeout, seconds)."""
    cmd = [sys.executable, str(HERE / f"{name}.py"), *args]
    print(f"\n===== {name} {' '.join(args)}".rstrip(), flush=True)
    env = os.environ | {"PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    try:
        rc: int | None = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        rc = None
    return rc, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="light arguments per benchmark (QUICK_ARGS)")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="only these (bench_render or render)")
    ap.add_argument("--timeout", type=float, default=None, metavar="S", help="per-benchmark wall limit")
    ap.add_argument("--list", action="store_true", help="list the benchmarks and their --quick arguments")
    args = ap.parse_args(argv)
    names = discover()
    if args.only:
        wanted = [n if n.startswith("bench_") else f"bench_{n}" for n in args.only]
        unknown = [n for n in wanted if n not in names]
        if unknown:
            print(f"run_all: unknown benchmark {', '.join(unknown)} (have: {', '.join(names)})", file=sys.stderr)
            return 1
        names = wanted
    if args.list:
        for n in names:
            print(f"{n:24s} --quick: {' '.join(QUICK_ARGS.get(n, [])) or '(defaults)'}")
        return 0
    summary = []
    for n in names:
        rc, secs = run_one(n, QUICK_ARGS.get(n, []) if args.quick else [], args.timeout)
        summary.append((n, rc, secs))
    print("\n===== summary (machine: see each benchmark's own header; figures are only comparable within one run)")
    print(f"{'benchmark':24s} {'status':>10s} {'wall s':>9s}")
    for n, rc, secs in summary:
        status = "timeout" if rc is None else ("ok" if rc == 0 else f"exit {rc}")
        print(f"{n:24s} {status:>10s} {secs:9.1f}")
    return 0 if all(rc == 0 for _, rc, _ in summary) else 1


if __name__ == "__main__":
    sys.exit(main())
