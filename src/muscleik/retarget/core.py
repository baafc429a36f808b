"""Retarget one clip: scale it to the model, derive per-frame IK goals, track them, write outputs.

Steps: (1) clip axes -> model axes (x forward, y left, z up); (2) one uniform scale from the map's
segment lengths (clip median vs the model's landmarks at its reference posture); (3) heading and
place aligned to the model's reference: the first frame's pelvis faces +x over the model's
pelvis, the clip's floor (5th percentile of the lowest foot point) at the model's; (4) per frame:
pelvis position and orientation, toes pose per foot (hard IK equalities), soft segment targets
(`Goal.segments`), foot contact phases from height and speed; (5) `IK.track`.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from muscleik.model import SIDES, Model
from muscleik.retarget.mapping import (Mapping, MapError, build_frames, default_mapping_for, load_mapping,
                                       model_landmarks)
from muscleik.retarget.readers import Clip, MocapError, read_clip

FLOOR_PERCENTILE = 5.0
STANCE_BAND_M = 0.01  # frames whose lowest foot point is this close to the lowest: stance, for the floor
OFF_TARGET_M = 1e-3  # a frame whose pelvis or toes miss their target by more is "off target"
SEGMENT_TOLERANCE = 0.3  # a segment's length off the common scale by more than this: mislabelled


@dataclass(frozen=True)
class RetargetOptions:
    """map: map name or path (None: by clip kind); criterion: IK criterion; scale: file length
    unit -> m (None: from the file; BVH 0.01); fit: scale the clip to the model's size;
    soft: use the map's soft targets; contact_height (m above the standing foot) and
    contact_speed (m/s) detect stance; plot: write the PNG."""

    map: str | None = None
    criterion: str = "muscle"
    scale: float | None = None
    fit: bool = True
    soft: bool = True
    contact_height: float = 0.03
    contact_speed: float = 0.35
    max_iter_first: int = 200
    plot: bool = True
    model: str | None = None  # built-in model name or XML path (None: the default); see `retarget`


@dataclass
class Prepared:
    """Per-frame targets of a clip in the model's world (m, rad); T frames."""

    clip: Clip
    mapping: Mapping
    times: np.ndarray
    pelvis_pos: np.ndarray  # (T, 3)
    pelvis_mat: np.ndarray  # (T, 3, 3)
    toes: dict  # side -> (pos (T, 3), mat (T, 3, 3))
    soft: dict  # body -> (T, 3)
    points: dict  # aligned clip points, name -> (T, 3)
    contact: dict  # side -> (T,) bool
    flagged: np.ndarray  # (T,) bool
    filled: np.ndarray  # (T,) bool
    unit_scale: str
    size_scale: float
    segment_ratios: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.times)

    def goals(self, soft: bool = True):
        from muscleik.ik import Goal

        out = []
        for k in range(self.n_frames):
            feet = {s: (self.toes[s][0][k], self.toes[s][1][k]) for s in SIDES}
            seg = {b: (v[k], None) for b, v in self.soft.items()} if soft and self.soft else None
            out.append(Goal(self.pelvis_pos[k], self.pelvis_mat[k], feet, seg))
        return out


def _rotz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _frame_of(name: str, mapping: Mapping):
    if name == "pelvis":
        return mapping.pelvis
    if name in ("foot_r", "foot_l"):
        return mapping.feet[name[-1]].frame
    return None


def prepare(clip: Clip, mapping: Mapping, model: Model, q_ref: np.ndarray | None = None,
            opts: RetargetOptions = RetargetOptions()) -> Prepared:
    """IK targets for every frame of `clip` (see module docstring). Raises MocapError naming
    missing, empty or (by geometry) mislabelled markers."""
    mapping.check_clip(clip)
    q_ref = model.standing_posture() if q_ref is None else q_ref
    A = mapping.axes_matrix()
    need = mapping.required()
    pts = {n: clip.points[n] @ A.T for n in need}
    rots = {j: A @ R @ A.T for j, R in clip.rotations.items()}
    held = np.any([clip.held.get(n, np.zeros(clip.n_frames, bool)) for n in need], axis=0)
    filled = np.any([clip.filled.get(n, np.zeros(clip.n_frames, bool)) for n in need], axis=0)
    L = model_landmarks(model, q_ref, mapping)
    st = model.evaluate(q_ref, bodies=("pelvis", "toes_r", "toes_l") + tuple(s.body for s in mapping.soft))
    up = np.array([0.0, 0.0, 1.0])

    # --- labels: the pelvis must point up; left markers must be on the left of the heading
    O0, R0 = build_frames(mapping.pelvis, pts, rots, up)
    if np.median(R0[:, 2, 2]) < 0:
        raise MocapError(f"{clip.source}: the pelvis frame from {', '.join(sorted(mapping.pelvis.names()))} "
                         f"points down: check the left/right pelvis labels or the map's axes.up")
    fwd = R0[:, :, 0].copy()
    fwd[:, 2] = 0.0
    left = np.cross(up, fwd)
    for a, b in mapping.pairs:
        frac = float(np.mean(np.sum((pts[a] - pts[b]) * left, axis=1) > 0))
        if frac < 0.5:
            raise MocapError(f"{clip.source}: {a}/{b} look swapped or mislabelled: the left one is right of "
                             f"the heading in {100 * (1 - frac):.0f}% of frames")

    # --- size: one uniform scale from segment lengths
    good = ~held
    ratios = {}
    lc, lm = [], []
    for a, b in mapping.segments:
        c = float(np.median(np.linalg.norm(pts[a][good] - pts[b][good], axis=1))) if good.any() else float("nan")
        m_ = float(np.linalg.norm(L[a] - L[b]))
        lc.append(c)
        lm.append(m_)
    lc, lm = np.array(lc), np.array(lm)
    s = float(lm.sum() / lc.sum()) if opts.fit and lc.size else 1.0
    for (a, b), c, m_ in zip(mapping.segments, lc, lm):
        ratios[f"{a}-{b}"] = float(m_ / (s * c)) if c > 0 else float("inf")
    bad = [k for k, r in ratios.items() if not abs(r - 1.0) <= SEGMENT_TOLERANCE]
    if bad and opts.fit:
        raise MocapError(f"{clip.source}: segment lengths {', '.join(bad)} disagree with the others by more "
                         f"than {SEGMENT_TOLERANCE:.0%} (model/clip after scaling: "
                         f"{', '.join(f'{ratios[k]:.2f}' for k in bad)}): mislabelled markers?")

    # --- place: heading and floor
    x0 = fwd[0] / max(np.linalg.norm(fwd[0]), 1e-12)
    H = _rotz(-math.atan2(x0[1], x0[0]))
    foot_names = sorted({n for f in mapping.feet.values() for n in (f.heel, f.toe)})
    low_c = np.min([pts[n][:, 2] for n in foot_names], axis=0)
    lows = low_c[good] if good.any() else low_c
    floor_c = float(np.percentile(lows, FLOOR_PERCENTILE))
    stance = lows[lows < floor_c + STANCE_BAND_M]
    floor_c = float(np.median(stance))  # the lowest point's typical height in stance, not its outliers
    floor_m = float(min(L[n][2] for n in foot_names))
    Om, Rm = build_frames(mapping.pelvis, L, {j: np.eye(3) for j in rots}, up)
    c_from = np.array([O0[0, 0], O0[0, 1], floor_c])
    c_to = np.array([Om[0], Om[1], floor_m])
    P = {n: s * (p - c_from) @ H.T + c_to for n, p in pts.items()}
    Rw = {j: H @ R for j, R in rots.items()}

    def transfer(spec, body):
        """Clip frame per frame composed with the model's constant frame->body transform."""
        Oc, Rc = build_frames(spec, P, Rw, up)
        Om_, Rm_ = build_frames(spec, L, {j: np.eye(3) for j in rots}, up)
        t = Rm_.T @ (st.body_pos[body] - Om_)
        U = Rm_.T @ st.body_mat[body]
        return Oc + Rc @ t, Rc @ U, Rc

    pelvis_pos, pelvis_mat, _ = transfer(mapping.pelvis, "pelvis")
    toes, frames_c = {}, {"pelvis": None}
    for side in SIDES:
        pos, mat, Rc = transfer(mapping.feet[side].frame, f"toes_{side}")
        # the IK keeps every foot point above the floor and the toes pose exact: a toes target
        # that would put a toes contact point below z = 0 is raised, or the step is infeasible
        tid = model.m.body(f"toes_{side}").id
        local = np.array([c.local for c in model.contacts if c.body == tid])
        if len(local):
            low = np.min(np.einsum("tij,kj->tki", mat, local)[:, :, 2], axis=1) + pos[:, 2]
            pos[:, 2] += np.maximum(0.0, -low)
        toes[side] = (pos, mat)
        frames_c[f"foot_{side}"] = Rc
    soft = {}
    if opts.soft:
        for sp in mapping.soft:
            spec = _frame_of(sp.frame, mapping)
            if spec is None:
                Rc, Rm_ = np.broadcast_to(np.eye(3), (clip.n_frames, 3, 3)), np.eye(3)
            else:
                _, Rc = build_frames(spec, P, Rw, up)
                _, Rm_ = build_frames(spec, L, {j: np.eye(3) for j in rots}, up)
            off = Rm_.T @ (st.body_pos[sp.body] - L[sp.point])
            soft[sp.body] = P[sp.point] + Rc @ off

    contact = {}
    dt = 1.0 / clip.rate
    for side in SIDES:
        f = mapping.feet[side]
        h = np.minimum(P[f.heel][:, 2], P[f.toe][:, 2]) - min(L[f.heel][2], L[f.toe][2])
        mid = 0.5 * (P[f.heel] + P[f.toe])
        v = np.gradient(mid[:, :2], dt, axis=0) if clip.n_frames > 1 else np.zeros((1, 2))
        contact[side] = (h < opts.contact_height) & (np.linalg.norm(v, axis=1) < opts.contact_speed)
    return Prepared(clip, mapping, clip.times, pelvis_pos, pelvis_mat, toes, soft, P, contact, held, filled,
                    clip.units, s, ratios)


# =========================================================================== progress
class Progress:
    """A one-line progress bar on stderr (frames done, frames/s); quiet when `enabled` is False."""

    def __init__(self, total: int, label: str = "", enabled: bool = True, stream=None):
        self.total, self.label, self.enabled = total, label, enabled
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self._last = -1.0
        self.tty = getattr(self.stream, "isatty", lambda: False)()

    def __call__(self, k: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        done = k + 1
        if done < self.total and now - self._last < (0.2 if self.tty else 5.0):
            return
        self._last = now
        frac = done / max(self.total, 1)
        bar = "#" * int(30 * frac)
        fps = done / max(now - self.t0, 1e-9)
        end = "\r" if self.tty and done < self.total else "\n"
        self.stream.write(f"{self.label} [{bar:<30}] {done}/{self.total} frames {fps:.1f} f/s{end}")
        self.stream.flush()


# =========================================================================== run
@dataclass
class RetargetResult:
    prepared: Prepared
    q: np.ndarray  # (T, nq) independent coordinates (root quaternion form)
    status: list
    forces: np.ndarray  # (T, m) N
    feasible: np.ndarray  # (T,) statics feasible
    errors: dict  # name -> (T,) tracking errors
    solve_s: float
    criterion: str
    model: Model
    q_ref: np.ndarray

    def summary(self) -> dict:
        p = self.prepared
        rms = lambda a: float(np.sqrt(np.mean(np.square(a)))) if len(a) else float("nan")  # noqa: E731
        e = self.errors
        feet = np.concatenate([e["toes_r_m"], e["toes_l_m"]])
        out = {
            "clip": p.clip.source, "map": p.mapping.name, "criterion": self.criterion,
            "frames": p.n_frames, "rate_hz": p.clip.rate, "duration_s": p.n_frames / p.clip.rate,
            "frames_per_s": p.n_frames / max(self.solve_s, 1e-9), "solve_s": self.solve_s,
            "pelvis_rmse_m": rms(e["pelvis_m"]), "pelvis_rot_rmse_rad": rms(e["pelvis_rad"]),
            "foot_rmse_m": rms(feet), "frames_flagged": int(p.flagged.sum()),
            "frames_filled": int(p.filled.sum()),
            "frames_not_ok": int(sum(s != "ok" for s in self.status)),  # IK status, even if on target
            "frames_off_target": int(np.sum((e["pelvis_m"] > OFF_TARGET_M)
                                            | (np.maximum(e["toes_r_m"], e["toes_l_m"]) > OFF_TARGET_M))),
            "statics_infeasible": int((~self.feasible).sum()),
            "unit_scale": p.unit_scale, "size_scale": p.size_scale,
            "stance_fraction": {s: float(p.contact[s].mean()) for s in SIDES},
        }
        for k in ("knee", "ankle"):
            if f"{k}_r_m" in e:
                out[f"{k}_rmse_m"] = rms(np.concatenate([e[f"{k}_r_m"], e[f"{k}_l_m"]]))
        return out


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(math.acos(max(-1.0, min(1.0, c))))


def retarget(clip: Clip | str | Path, model: Model | None = None, opts: RetargetOptions = RetargetOptions(),
             progress: bool = False) -> RetargetResult:
    """Retarget a clip (object or path) onto the model; `progress` draws a bar on stderr."""
    from muscleik.ik import IK, IKConfig

    if not isinstance(clip, Clip):
        clip = read_clip(clip, scale=opts.scale)
    mapping = load_mapping(opts.map or default_mapping_for(clip))
    model = model or Model(opts.model)
    q_ref = model.standing_posture()
    prep = prepare(clip, mapping, model, q_ref, opts)
    goals = prep.goals(opts.soft)
    ik = IK(model, IKConfig(criterion=opts.criterion), q0=q_ref)
    bar = Progress(len(goals), clip.name, progress)
    t0 = time.perf_counter()
    ik.solve(goals[0], max_iter=opts.max_iter_first)  # from the reference posture to frame 0
    states = ik.track(goals, progress=bar)
    solve_s = time.perf_counter() - t0

    T = len(states)
    q = np.array([s.q for s in states])
    forces = np.array([s.statics.forces if s.statics is not None else np.full(len(model.muscle_names), np.nan)
                       for s in states])
    feasible = np.array([bool(s.statics is not None and s.statics.feasible) for s in states])
    err = {k: np.zeros(T) for k in ("pelvis_m", "pelvis_rad", "toes_r_m", "toes_l_m", "soft_m")}
    sided = {k: prep.mapping.knees if k == "knee" else prep.mapping.ankles for k in ("knee", "ankle")}
    for k in ("knee", "ankle"):
        if set(sided[k]) == set(SIDES):
            for s in SIDES:
                err[f"{k}_{s}_m"] = np.zeros(T)
    bodies = ("pelvis", "toes_r", "toes_l") + tuple(prep.soft)
    for k, s in enumerate(states):
        st = model.evaluate(s.q, bodies=bodies)
        err["pelvis_m"][k] = np.linalg.norm(st.body_pos["pelvis"] - prep.pelvis_pos[k])
        err["pelvis_rad"][k] = _rot_angle(st.body_mat["pelvis"], prep.pelvis_mat[k])
        for side in SIDES:
            err[f"toes_{side}_m"][k] = np.linalg.norm(st.body_pos[f"toes_{side}"] - prep.toes[side][0][k])
        if prep.soft:
            err["soft_m"][k] = max(np.linalg.norm(st.body_pos[b] - v[k]) for b, v in prep.soft.items())
        if "knee_r_m" in err or "ankle_r_m" in err:
            Lk = model_landmarks(model, s.q, prep.mapping)
            for kind in ("knee", "ankle"):
                if f"{kind}_r_m" in err:
                    for side in SIDES:
                        n = sided[kind][side]
                        err[f"{kind}_{side}_m"][k] = np.linalg.norm(Lk[n] - prep.points[n][k])
    return RetargetResult(prep, q, [s.status for s in states], forces, feasible, err, solve_s,
                          opts.criterion, model, q_ref)


# =========================================================================== outputs
def _opensim_pelvis(q: np.ndarray, model: Model, neutral: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenSim pelvis coordinates: tilt, list, rotation (body-fixed Z-X-Y, rad) and tx, ty, tz
    (m) in OpenSim's ground (x forward, y up, z right), relative to the model facing +x."""
    from scipy.spatial.transform import Rotation

    C = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # ours (x fwd, y left, z up) -> OpenSim
    st = model.evaluate(q, bodies=("pelvis",))
    R = C @ st.body_mat["pelvis"] @ neutral.T @ C.T
    ang = Rotation.from_matrix(R).as_euler("ZXY")
    return ang, C @ st.body_pos["pelvis"]


def write_mot(path: Path, result: RetargetResult) -> None:
    """OpenSim motion file: time, pelvis coordinates, every independent joint angle in degrees."""
    model = result.model
    p = result.prepared
    # zero pelvis angles: the reference posture's root orientation (upright, facing +x)
    neutral = model.evaluate(result.q_ref, bodies=("pelvis",)).body_mat["pelvis"]
    cols = ["time", "pelvis_tilt", "pelvis_list", "pelvis_rotation", "pelvis_tx", "pelvis_ty", "pelvis_tz"]
    cols += list(model.joint_names)
    rows = []
    for k, q in enumerate(result.q):
        ang, tr = _opensim_pelvis(q, model, neutral)
        joints = np.degrees(q[model.nq_root:])
        rows.append([p.times[k], *np.degrees(ang), *tr, *joints])
    head = [path.name, "version=1", f"nRows={len(rows)}", f"nColumns={len(cols)}", "inDegrees=yes", "endheader"]
    with open(path, "w") as f:
        f.write("\n".join(head) + "\n")
        f.write("\t".join(cols) + "\n")
        for r in rows:
            f.write("\t".join(f"{v:.6f}" for v in r) + "\n")


def read_mot(path: str | Path) -> tuple[dict, list[str], np.ndarray]:
    """Header fields, column names and data of a .mot file (for checks and round trips)."""
    lines = Path(path).read_text().splitlines()
    end = next(i for i, ln in enumerate(lines) if ln.strip().lower() == "endheader")
    header = dict(ln.split("=", 1) for ln in lines[1:end] if "=" in ln)
    cols = lines[end + 1].split("\t")
    data = np.array([[float(x) for x in ln.split("\t")] for ln in lines[end + 2:] if ln.strip()])
    return header, cols, data


def write_outputs(result: RetargetResult, outdir: str | Path, plot: bool = True) -> dict:
    """coordinates.csv, angles.mot, muscle_forces.csv, tracking.csv, retarget.png, summary.json."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    model, p = result.model, result.prepared
    qnames = ["root_x", "root_y", "root_z", "root_qw", "root_qx", "root_qy", "root_qz"][: model.nq_root]
    qnames += list(model.joint_names)
    with open(out / "coordinates.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s"] + qnames + ["contact_r", "contact_l", "flagged", "status"])
        for k, q in enumerate(result.q):
            w.writerow([f"{p.times[k]:.6f}"] + [f"{v:.9g}" for v in q]
                       + [int(p.contact["r"][k]), int(p.contact["l"][k]), int(p.flagged[k]), result.status[k]])
    with open(out / "muscle_forces.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "statics_feasible"] + [f"{n}_N" for n in model.muscle_names])
        for k, fr in enumerate(result.forces):
            w.writerow([f"{p.times[k]:.6f}", int(result.feasible[k])] + [f"{v:.6g}" for v in fr])
    ekeys = list(result.errors)
    with open(out / "tracking.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s"] + ekeys + ["flagged"])
        for k in range(p.n_frames):
            w.writerow([f"{p.times[k]:.6f}"] + [f"{result.errors[e][k]:.6g}" for e in ekeys] + [int(p.flagged[k])])
    write_mot(out / "angles.mot", result)
    summary = result.summary()
    if plot:
        plot_result(result, out / "retarget.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def plot_result(result: RetargetResult, path: Path) -> None:
    """Joint angles, tracking errors and stance phases over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model, p = result.model, result.prepared
    t = p.times
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for name in ("hip_flexion", "knee_angle", "ankle_angle"):
        for s, ls in (("r", "-"), ("l", "--")):
            col = model.nq_root + model.index[f"{name}_{s}"] - model.n_root
            ax[0].plot(t, np.degrees(result.q[:, col]), ls, label=f"{name}_{s}")
    ax[0].set_ylabel("angle (deg)")
    ax[0].legend(ncol=3, fontsize=7)
    for k in ("pelvis_m", "toes_r_m", "toes_l_m", "soft_m"):
        ax[1].plot(t, 1000 * result.errors[k], label=k.replace("_m", ""))
    ax[1].set_ylabel("tracking error (mm)")
    ax[1].legend(fontsize=7)
    ax[2].fill_between(t, 0, p.contact["r"].astype(float), step="mid", alpha=0.4, label="stance r")
    ax[2].fill_between(t, 1.1, 1.1 + p.contact["l"].astype(float), step="mid", alpha=0.4, label="stance l")
    if p.flagged.any():
        ax[2].fill_between(t, 0, 2.1 * p.flagged, step="mid", color="red", alpha=0.2, label="flagged")
    ax[2].set_yticks([])
    ax[2].set_xlabel("time (s)")
    ax[2].legend(fontsize=7)
    fig.suptitle(f"{p.clip.name}: {result.criterion}, {p.n_frames} frames")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


__all__ = ["RetargetOptions", "Prepared", "prepare", "retarget", "RetargetResult", "write_outputs", "read_mot",
           "write_mot", "Progress", "MocapError", "MapError"]
