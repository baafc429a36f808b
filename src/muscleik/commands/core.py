"""`muscleik statics` and `muscleik bench`."""

from __future__ import annotations

import json
import sys
import time


def register(sub) -> None:
    p = sub.add_parser("statics", help="static optimisation at a posture: muscle and ground forces")
    p.add_argument("--pose", choices=("stand", "squat"), default="stand")
    p.add_argument("--depth", type=float, default=0.15, help="pelvis drop of the squat pose, m")
    p.add_argument("--load", action="append", default=[], metavar="SEGMENT=KG", help="added mass, e.g. chest=40")
    p.add_argument("--force", action="append", default=[], metavar="SEGMENT=FX,FY,FZ",
                   help="external force on a segment, N in the world frame (x forward, z up)")
    p.add_argument("--ground", choices=("contact", "prescribed"), default="contact")
    p.add_argument("--model", default=None, metavar="NAME|PATH",
                   help="musculoskeletal model: myolegs (default), myolegs_abdomen, or a MuJoCo XML with muscle actuators")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_statics)

    b = sub.add_parser("bench", help="speed figures of every part (the one source of them)")
    b.add_argument("--only", default=None, metavar="KEY,...", help="run only these keys")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench)


def statics_summary(pose: str = "stand", loads=(), ground: str = "contact", depth: float = 0.15, model_path=None) -> dict:
    from muscleik.model import Load, Model
    from muscleik.statics import Statics

    model = Model(model_path, loads=[Load.parse(x) if isinstance(x, str) else x for x in loads])
    q = model.standing_posture() if pose == "stand" else model.squat_posture(depth)
    st = model.evaluate(q)
    s = Statics(model, ground)
    s.solve(st)  # first solve: setup and cold start
    t0 = time.perf_counter()
    res = s.solve(st, warm=False)
    ms = (time.perf_counter() - t0) * 1e3
    out = {
        "feasible": res.feasible,
        "status": res.status,
        "residual": res.residual if res.feasible else None,
        "base_residual": float(abs(res.base_residual).max()) if res.base_residual.size else 0.0,
        "total_mass_kg": st.total_mass,
        "grf_vertical_n": res.grf_vertical(model),
        "top_muscles": res.top_muscles(model, 10),
        "solve_ms": ms,
        "pose": pose,
        "ground": ground,
        "loads": [f"{ld.segment}={ld.mass:g}" if ld.force is None else f"{ld.segment} force {ld.force} N"
                  for ld in model.loads],
    }
    if not res.feasible:
        out["infeasible_dofs"] = [{"dof": n, "shortfall": v} for n, v in res.infeasible_dofs]
    return out


def cmd_statics(args) -> int:
    from muscleik.model import Load, ModelError

    try:
        loads = [Load.parse(x) for x in args.load] + [Load.parse_force(x) for x in args.force]
        out = statics_summary(args.pose, loads, args.ground, args.depth, args.model)
    except ModelError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out, indent=2))
        return 0 if out["feasible"] else 1
    print(f"pose {out['pose']}, ground model {out['ground']}, total mass {out['total_mass_kg']:.1f} kg"
          + (f" (loads: {', '.join(out['loads'])})" if out["loads"] else ""))
    print(f"feasible: {out['feasible']}  ({out['status']})")
    if out["feasible"]:
        print(f"equilibrium residual: {out['residual']:.2e}   solve: {out['solve_ms']:.2f} ms")
    g = out["grf_vertical_n"]
    print(f"vertical ground force: left {g['left']:.1f} N, right {g['right']:.1f} N, "
          f"total {g['left'] + g['right']:.1f} N (weight {out['total_mass_kg'] * 9.81:.1f} N)")
    print("largest muscle forces:")
    for name, f in out["top_muscles"].items():
        print(f"  {name:<12} {f:8.1f} N")
    return 0 if out["feasible"] else 1


def cmd_bench(args) -> int:
    from muscleik import benchmarks

    keys = args.only.split(",") if args.only else None
    try:
        out = benchmarks.run(keys, progress=lambda k: print(f"bench: {k} ...", file=sys.stderr, flush=True))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            extra = {a: b for a, b in v.items() if a not in ("median", "p99", "n")}
            print(f"{k:<26} median {v['median']:9.3f}  p99 {v['p99']:9.3f}  n {v['n']:6d}  {extra if extra else ''}")
    return 0
