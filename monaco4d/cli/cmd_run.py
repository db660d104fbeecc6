"""``monaco4d run METHOD --data ROOT --sequence ID --out SUBMISSION``: stream a method over a sequence."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("method", help="registered method name (see `monaco4d methods`)")
    p.add_argument("--data", metavar="ROOT", help="dataset root (default: $MONACO4D_ROOT)")
    p.add_argument("--sequence", metavar="ID", help="sequence id (default: the root's only sequence)")
    p.add_argument("--out", metavar="SUBMISSION", required=True,
                   help="submission directory to write (must be absent or empty; the run's log, checkpoints "
                        "and PLY go to SUBMISSION.run beside it)")
    p.add_argument("--iters", type=int, metavar="N", help="optimisation iterations per frame t > 0 (config 'iters')")
    p.add_argument("--device", default="cpu", metavar="cpu|cuda", help="cpu (default), cuda or cuda:N")
    p.add_argument("--config", metavar="FILE", help="method settings, JSON or TOML (the flags above override it)")
    p.add_argument("--init-cache", metavar="DIR", help="directory of the cached t=0 model (config 'init_cache')")
    p.add_argument("--seed", type=int, metavar="S", help="random seed (config 'seed')")
    p.add_argument("--export-ply", metavar="DIR",
                   help="per-frame PLY exports go to DIR/<frame:06d>/<layer>.ply (default SUBMISSION.run/ply)")
    p.add_argument("--no-ply", action="store_true", help="do not export per-frame PLY")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in SUBMISSION.run after its latest checkpoint (a new run if there is none)")
    p.add_argument("--frames", metavar="A:B",
                   help="run frames A..B-1 only (a new run starts at 0; a run stopped early is continued "
                        "with --resume, and the submission is written once the last frame is done)")
    p.add_argument("--keep-checkpoints", action="store_true", help="keep every frame's checkpoint, not only the latest")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("FastFlowGS ablations (config keys levels, agreement, kalman, uncertainty_densify, "
                             "single_view, tracker; docs/fastflowgs.md)")
    g.add_argument("--levels", metavar="L1,L2", help="correspondence levels, e.g. sparse,medium,dense[,raft]")
    g.add_argument("--no-agreement", dest="agreement", action="store_false", default=None,
                   help="no cross-level agreement (C_l = Voronoi confidence)")
    g.add_argument("--no-kalman", dest="kalman", action="store_false", default=None,
                   help="no Kalman fusion / temporal prior (mean of the levels)")
    g.add_argument("--no-uncertainty-densify", dest="uncertainty_densify", action="store_false", default=None,
                   help="no clone/split of high-uncertainty Gaussians before the finetune")
    g.add_argument("--no-single-view", dest="single_view", action="store_false", default=None,
                   help="no one-view fallback (Gaussians no level triangulated stay or follow their car)")
    g.add_argument("--tracker", metavar="NAME", help="'oracle': GT optical flow as the only level (flagged)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from monaco4d.dataset import Dataset, default_root
    from monaco4d.errors import Monaco4DError
    from monaco4d.methods.harness import check_destination, open_sequence, run_method
    from monaco4d.methods.registry import create_method, read_config_file

    if args.export_ply and args.no_ply:
        raise Monaco4DError("--export-ply and --no-ply contradict each other")
    config = read_config_file(args.config) if args.config else {}
    if args.iters is not None:
        if args.iters < 0:
            raise Monaco4DError(f"--iters must be >= 0, got {args.iters}")
        config["iters"] = args.iters
    if args.seed is not None:
        config["seed"] = args.seed
    if args.init_cache is not None:
        config["init_cache"] = str(Path(args.init_cache).absolute())
    root = Path(args.data) if args.data else default_root()
    sequence = args.sequence
    if sequence is None:
        ids = Dataset(root).sequence_ids
        if len(ids) != 1:
            raise Monaco4DError(f"{root}: holds {len(ids)} sequences ({', '.join(ids)}); name one with --sequence")
        sequence = ids[0]
    open_sequence(root, sequence)  # the cheap checks first: nothing is built for a run that cannot start
    check_destination(Path(args.out), args.resume)
    ablation = {k: getattr(args, k) for k in ("levels", "agreement", "kalman", "uncertainty_densify", "single_view",
                                              "tracker")
                if getattr(args, k) is not None}
    config.update(ablation)
    method = create_method(args.method, config, args.device)
    defaults = method.default_config() if hasattr(method, "default_config") else {}
    unknown = [k for k in ablation if k not in defaults]
    if unknown:
        flags = ", ".join(("--" if k in ("levels", "tracker") else "--no-") + k.replace("_", "-") for k in unknown)
        raise Monaco4DError(f"{flags}: not a setting of method {args.method!r} (FastFlowGS ablations)")
    export = False if args.no_ply else (Path(args.export_ply) if args.export_ply else None)
    result = run_method(method, root, sequence, Path(args.out), frames=args.frames, resume=args.resume,
                        export_ply=export, progress=not args.quiet)
    init = f"{result.init_seconds:.3g} s" if result.init_seconds is not None else "n/a"
    if result.status == "complete":
        iters = "" if result.iterations_per_frame is None else f", {result.iterations_per_frame} iterations/frame"
        print(f"{args.method} on {sequence}: {result.num_frames} frames, t=0 {init}, "
              f"time_per_frame_s {result.time_per_frame_s:.4g} s{iters}")
        print(f"submission written to {result.submission_dir}")
    else:
        print(f"{args.method} on {sequence}: stopped after frame {result.completed_frame} of "
              f"{result.num_frames - 1}; continue with --resume (no submission yet)")
    print(f"run log: {result.log_csv}" + (f"; PLY: {result.ply_dir}" if result.ply_dir else ""))
    return 0
