"""`muscleik retarget CLIP_OR_DIR -o OUTDIR`: motion capture to model postures (and the `mocap:` input)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

# The `mocap:CLIP` input of `muscleik run`: registered here because every command module is
# imported when the parser is built (muscleik.inputs has no hook for optional sources).
import muscleik.retarget.source  # noqa: F401


def register(sub) -> None:
    p = sub.add_parser("retarget", help="retarget BVH / C3D / TRC clips to the model's leg postures")
    p.add_argument("clip", help="a .bvh, .trc or .c3d file, or a folder of them (batch)")
    p.add_argument("-o", "--out", required=True, metavar="OUTDIR", help="output folder (one sub-folder per clip)")
    p.add_argument("--map", default=None, help="map name (plug_in_gait, bvh_common) or YAML path; default by clip kind")
    p.add_argument("--criterion", choices=("muscle", "min_norm"), default="muscle")
    p.add_argument("--model", default=None, metavar="NAME|PATH",
                   help="musculoskeletal model: myolegs (default), myolegs_abdomen, or a MuJoCo XML path")
    p.add_argument("--scale", type=float, default=None, help="clip length unit in metres (BVH default 0.01)")
    p.add_argument("--no-fit", action="store_true", help="do not scale the clip to the model's segment lengths")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--workers", type=int, default=1, help="parallel processes for a folder")
    p.add_argument("--scheduler", default=None, metavar="ADDR", help="Dask scheduler address for a folder")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_retarget)


def _options(args):
    from muscleik.retarget.core import RetargetOptions

    return RetargetOptions(map=args.map, criterion=args.criterion, scale=args.scale, fit=not args.no_fit,
                           plot=not args.no_plot, model=args.model)


def cmd_retarget(args) -> int:
    from muscleik.retarget.readers import MocapError

    src = Path(args.clip)
    opts = _options(args)
    if src.is_dir():
        from muscleik.retarget.batch import run_batch

        def show(r):
            if not args.json:
                state = "ok" if r["ok"] else f"FAILED: {r['error']}"
                print(f"{Path(r['clip']).name}: {state}", file=sys.stderr)

        report = run_batch(src, args.out, opts, workers=args.workers, scheduler=args.scheduler, progress=show)
        if args.json:
            print(json.dumps(report, indent=2, default=str))
        else:
            print(f"{len(report['done'])} retargeted, {len(report['skipped'])} already done, "
                  f"{len(report['failed'])} failed")
            for r in report["failed"]:
                print(f"  {Path(r['clip']).name}: {r['error']}")
        return 1 if report["failed"] else 0
    from muscleik.retarget.batch import output_dir
    from muscleik.retarget.core import retarget, write_outputs

    try:
        result = retarget(src, opts=opts, progress=not args.json)
    except (MocapError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    outdir = output_dir(args.out, src)
    summary = write_outputs(result, outdir, plot=opts.plot)
    summary["outputs"] = str(outdir)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['frames']} frames in {summary['solve_s']:.2f} s ({summary['frames_per_s']:.1f} frames/s, "
              f"{summary['criterion']})")
        print(f"pelvis RMSE {1000 * summary['pelvis_rmse_m']:.2f} mm, foot RMSE {1000 * summary['foot_rmse_m']:.2f} mm, "
              f"{summary['frames_flagged']} frames flagged, {summary['frames_not_ok']} frames not ok")
        print(f"outputs in {outdir}")
    return 0
