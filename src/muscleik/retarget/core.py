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
from dataclasses import dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np

from muscleik.model import SIDES, Model
from muscleik.retarget.mapping import (Mapping, MapError, build_frames, default_mapping_for, load_mapping,
                                       model_landmarks)
from muscleik.retarget.readers import Clip, MocapError, read_clip

FLOOR_PERCENTILE = 5.0
STANCE_BAND_M = 0.01  # frames whose lowest foot point is this close to the lowest: stance, for the floor
OFF_TARGET_M = 1e-3  # a frame whose pelvis or toes miss their target by more is "off target"
SEGMENT_TOLERANCE = 0.3  # a segment's length off the common scale by more than this: mislabelled
DRIVES = ("predictive", "stepwise")
FLOOR_CLEARANCE_M = 5e-4  # lowest foot point of a target; within the statics' contact tolerance (1 mm)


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
    contact_speed: float = 0.7  # m/s relative to the ground (belt): 0.35 lost a runner's stance (9 % vs 37 %)
    max_iter_first: int = 200
    plot: bool = True
    model: str | None = None  # built-in model name or XML path (None: the default); see `retarget`
    treadmill_speed: float | None = None  # m/s; None: estimate the belt from the feet; 0: overground
    grf: str | None = None  # force-plate file (.mot/.sto/.c3d): stance from the plates
    grf_threshold: float = 20.0  # N, vertical force of a loaded plate
    # the plates' forces as known loads on the feet (else: stance only, contact forces solved for);
    # default on: see `dynamic_statics` and the docs (the solved contact forces disagree with the
    # plates by about the plates' own horizontal forces)
    grf_loads: bool = True
    subject_mass: float | None = None  # kg, for scaling the plates' forces (None: from the plates)
    reserves: bool = True  # reserve actuators on the joints in frames the muscles cannot hold
    trunk_markers: bool = True  # a lumbar spine moves as the shoulder markers say (dynamics); see retarget.trunk
    cutoff_hz: float = 6.0  # low-pass of the postures before the inverse dynamics
    dynamics: bool = True  # muscle forces from the clip's inverse dynamics (timed input)
    residual_force: float = 1.0  # N and N·m: root residuals priced like OpenSim's 1 N actuators
    reference: str | None = None  # OpenSim IK .mot of the same clip: joint-angle comparison
    knee_clusters: bool = True  # the map's thigh and shank clusters set the knee near extension
    foot_level: bool = True  # the foot frames' tilt measured where the foot stands flat (see `leg_foot_level`)
    video: bool = True
    # "predictive": each frame starts from a predicted posture (see `track_goals`); "stepwise":
    # every frame reached from the last by small intermediate goals (slower; the reference path)
    drive: str = "predictive"
    # IK passes split in this many processes (1 or 2; see `track_parallel`): offline work on both cores
    processes: int = 1

    def __post_init__(self):
        if self.drive not in DRIVES:
            raise ValueError(f"retarget option drive={self.drive!r}: choose one of {', '.join(DRIVES)}")
        if self.processes not in (1, 2):
            raise ValueError(f"retarget option processes={self.processes!r}: 1 or 2")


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
    stance_source: str = "kinematic"
    belt_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s, model world
    plates: object = None  # ForcePlates at the clip's frames in the model world (overground frame)
    knee: dict = field(default_factory=dict)  # knee targets from the clusters (see `leg_knee_targets`)
    pelvis_shift: np.ndarray | None = None  # (T, 3) m: the pelvis targets minus the markers' (knee targets)
    foot_level_deg: dict = field(default_factory=dict)  # side -> tilt correction of the foot frame (see `leg_foot_level`)

    @property
    def flight(self) -> np.ndarray:
        """(T,) frames with neither foot in contact."""
        return ~(self.contact["r"] | self.contact["l"])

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
    pts = {n: clip.points[n] @ A.T for n in need + mapping.optional() if n in clip.points}
    rots = {j: A @ R @ A.T for j, R in clip.rotations.items()}
    held = np.any([clip.held.get(n, np.zeros(clip.n_frames, bool)) for n in need], axis=0)
    filled = np.any([clip.filled.get(n, np.zeros(clip.n_frames, bool)) for n in need], axis=0)
    L = model_landmarks(model, q_ref, mapping)
    st = model.evaluate(q_ref, bodies=("pelvis", "toes_r", "toes_l", "calcn_r", "calcn_l")
                        + tuple(s.body for s in mapping.soft if not s.body.startswith("calcn_")))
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
    s_segments = s
    fix = np.eye(3)  # constant correction of the clip's pelvis frame (see `leg_symmetry`)
    if opts.fit and mapping.legs and good.any():
        fix = leg_symmetry(model, q_ref, mapping, pts, good, s)
        s = leg_scale(model, q_ref, mapping, pts, good, fix)
    for (a, b), c, m_ in zip(mapping.segments, lc, lm):
        ratios[f"{a}-{b}"] = float(m_ / (s * c)) if c > 0 else float("inf")
    if s != s_segments:  # the leg scale decides; the segments still catch mislabelled markers
        ratios = {k: r * s_segments / s for k, r in ratios.items()}
        ratios["legs"] = s / s_segments
    bad = [k for k, r in ratios.items() if k != "legs" and not abs(r * (s / s_segments) - 1.0) <= SEGMENT_TOLERANCE]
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

    # --- stance (before the treadmill shift: speeds relative to the belt), then a treadmill clip
    # is carried into the ground's frame (positions − belt velocity × t): the stance foot stands
    # still, the body progresses; accelerations, and so the dynamics, are unchanged.
    stance, plates = _stance(clip, mapping, P, L, opts, A, s, c_from, H, c_to)
    if np.any(stance.belt_velocity):
        shift = np.outer(clip.times, stance.belt_velocity)
        P = {n: p - shift for n, p in P.items()}
        if plates is not None:
            from muscleik.retarget.grf import ForcePlates, Plate

            plates = ForcePlates(plates.source, plates.times, tuple(
                Plate(pl.name, pl.force, pl.point - shift, pl.torque) for pl in plates.plates))

    # the foot frames' tilt: the markers' place on the foot (how high the midfoot markers sit
    # above the heel marker) tilts the frame; it is measured where the foot stands flat and
    # corrected as the pelvis frame is (see `leg_foot_level`)
    foot_fix = {side: np.eye(3) for side in SIDES}
    if opts.fit and opts.foot_level:
        for side in SIDES:
            foot_fix[side] = leg_foot_level(mapping, side, P, Rw, L, stance.contact[side], up)

    def fixed(spec, Rc):
        if spec is mapping.pelvis:
            return Rc @ fix
        for side in SIDES:
            if spec is mapping.feet[side].frame:
                return Rc @ foot_fix[side]
        return Rc

    def transfer(spec, body):
        """Clip frame per frame composed with the model's constant frame->body transform."""
        Oc, Rc = build_frames(spec, P, Rw, up)
        Rc = fixed(spec, Rc)
        Om_, Rm_ = build_frames(spec, L, {j: np.eye(3) for j in rots}, up)
        t = Rm_.T @ (st.body_pos[body] - Om_)
        U = Rm_.T @ st.body_mat[body]
        return Oc + Rc @ t, Rc @ U, Rc

    pelvis_pos, pelvis_mat, _ = transfer(mapping.pelvis, "pelvis")
    pelvis_markers = pelvis_pos.copy()
    shift = {side: np.zeros((clip.n_frames, 3)) for side in SIDES}
    knee = {}
    with_clusters = mapping.clusters_in(clip) if opts.fit and opts.knee_clusters else {}
    if (opts.fit and opts.knee_clusters and mapping.kind == "markers" and mapping.legs
            and set(mapping.knees) == set(SIDES) and set(mapping.ankles) == set(SIDES)):
        # knee and ankle markers: the knee angle they imply (hip centre, knee and ankle markers)
        with_clusters = {side: with_clusters.get(side, "markers") for side in SIDES}
    if with_clusters:
        pelvis_pos, shift, knee = leg_knee_targets(model, q_ref, mapping, P, pelvis_pos, pelvis_mat, stance.contact,
                                                   clip.rate, with_clusters)
    toes, frames_c = {}, {"pelvis": None}
    for side in SIDES:
        pos, mat, Rc = transfer(mapping.feet[side].frame, f"toes_{side}")
        pos = pos + shift[side]
        mat = toes_on_floor(model, side, pos, mat, q_ref)
        # the IK keeps every foot point above the floor and the toes pose exact: a foot target
        # that would put a contact point of the toes or of the heel bone (carried on the same
        # foot frame) below z = 0 is raised, or the step is infeasible
        low = np.full(len(pos), np.inf)
        cp, cm, _ = transfer(mapping.feet[side].frame, f"calcn_{side}")
        for body, (bp, bm) in ((f"toes_{side}", (pos, mat)), (f"calcn_{side}", (cp + shift[side], cm))):
            bid = model.m.body(body).id
            local = np.array([c.local for c in model.contacts if c.body == bid])
            if len(local):
                low = np.minimum(low, np.min(np.einsum("tij,kj->tki", bm, local)[:, :, 2], axis=1) + bp[:, 2])
        # raised to FLOOR_CLEARANCE_M, not to 0: the IK's floor rows are linear, and a target
        # point exactly on the floor is then out of reach of a turning foot by second-order terms
        pos[:, 2] += np.maximum(0.0, FLOOR_CLEARANCE_M - np.where(np.isfinite(low), low, FLOOR_CLEARANCE_M))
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
                Rc = fixed(spec, Rc)
                _, Rm_ = build_frames(spec, L, {j: np.eye(3) for j in rots}, up)
            off = Rm_.T @ (st.body_pos[sp.body] - L[sp.point])
            soft[sp.body] = P[sp.point] + Rc @ off + (shift[sp.frame[-1]] if sp.frame.startswith("foot_") else 0.0)

    return Prepared(clip, mapping, clip.times, pelvis_pos, pelvis_mat, toes, soft, P, stance.contact, held, filled,
                    clip.units, s, ratios, stance.source, stance.belt_velocity, plates, knee, pelvis_pos - pelvis_markers,
                    {side: float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))) for side, R in foot_fix.items()})


FOOT_FLAT_M = 0.02  # m: a stance foot stands flat where its heel and toe markers are both this close to their lows
FOOT_LOW_PERCENTILE = 10  # a marker's low: this percentile of its stance heights (the heel's lowest is at
# heel strike, the toe's at push-off: the two minima are not in one frame)
FOOT_FLAT_FRAMES = 5  # fewer flat frames than this: the foot frame is left as the markers build it
FOOT_LEVEL_MAX_DEG = 20.0  # a larger tilt is not a marker placement: left uncorrected
# a smaller tilt is left uncorrected: on the two walks (tilts 2-4°) correcting it made the knee and
# ankle worse (walk knee 4.7 -> 5.6°, ankle 4.3 -> 5.1°); on the run (8-10°) it took the ankle
# from 5.5 to 3.5°. A threshold resting on these three clips.
FOOT_LEVEL_MIN_DEG = 6.0


def leg_foot_level(mapping: Mapping, side: str, P: dict, Rw: dict, L: dict, contact: np.ndarray,
                   up: np.ndarray) -> np.ndarray:
    """Constant rotation `fix` (3, 3) of one foot's clip frame (frame -> frame·fix) that makes it
    stand as the model's foot stands where the subject's foot is flat on the floor: stance frames
    whose heel and toe markers are both within FOOT_FLAT_M of their lows (FOOT_LOW_PERCENTILE). Only
    the tilt is corrected (the smallest rotation taking the model's up direction, in the frame,
    to the clip's median one): the foot's heading is the subject's. The frame's axis from the heel
    to the midfoot markers tilts as the markers sit on the foot; on Hamner's runner it points 6-8°
    down in flat stance where the model's landmarks point 2° up, which left the ankle 8-10° too
    dorsiflexed in mid-stance. Identity when the clip has too few flat frames or the tilt is below
    FOOT_LEVEL_MIN_DEG or above FOOT_LEVEL_MAX_DEG (then it is not a placement)."""
    f = mapping.feet[side]
    if f.frame.rotation or f.heel not in P or f.toe not in P or contact.sum() < FOOT_FLAT_FRAMES:
        return np.eye(3)
    hz, tz = P[f.heel][:, 2], P[f.toe][:, 2]
    low = lambda z: np.percentile(z[contact], FOOT_LOW_PERCENTILE) + FOOT_FLAT_M  # noqa: E731
    flat = contact & (hz < low(hz)) & (tz < low(tz))
    if flat.sum() < FOOT_FLAT_FRAMES:
        return np.eye(3)
    _, Rc = build_frames(f.frame, {n: p[flat] for n, p in P.items()}, {j: R[flat] for j, R in Rw.items()}, up)
    _, Rm = build_frames(f.frame, L, None, up)
    uc = np.median(np.einsum("tji,j->ti", Rc, up), axis=0)
    uc /= np.linalg.norm(uc)
    um = Rm.T @ up
    axis = np.cross(um, uc)
    sn, cs = float(np.linalg.norm(axis)), float(um @ uc)
    angle = math.atan2(sn, cs)
    if sn < 1e-12 or not FOOT_LEVEL_MIN_DEG <= math.degrees(angle) <= FOOT_LEVEL_MAX_DEG:
        return np.eye(3)
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis / sn * angle).as_matrix()


# The clip's most extended leg (heel strike in walking, knee nearly straight) is made this
# fraction of the model's straight leg: the feet are hard IK targets, a frame out of the model's
# reach stops the tracking. 0.999 ≈ the reach lost to 5° of knee flexion.
LEG_REACH = 0.999


def _leg_terms(model, q_ref, mapping, pts, good, fix):
    """Per side (d, r, straight length): clip leg vector s·d + r (see `leg_scale`)."""
    up = np.array([0.0, 0.0, 1.0])
    Op, Rp = build_frames(mapping.pelvis, pts, None, up)
    Rp = Rp @ fix
    L0 = model_landmarks(model, q_ref, mapping)
    Opm, Rpm = build_frames(mapping.pelvis, L0, None, up)
    straight = model.posture_from_angles({n: 0.0 for n in model.joint_names}, root=q_ref[: model.nq_root])
    bodies = tuple(f"{b}_{s}" for s in mapping.legs for b in ("femur", "talus"))
    st = model.evaluate(straight, bodies=bodies)
    st0 = model.evaluate(q_ref, bodies=bodies)
    out = {}
    for side in mapping.legs:
        Of, Rf = build_frames(mapping.feet[side].frame, pts, None, up)
        Ofm, Rfm = build_frames(mapping.feet[side].frame, L0, None, up)
        th = Rpm.T @ (st0.body_pos[f"femur_{side}"] - Opm)  # hip centre in the pelvis frame (m)
        ta = Rfm.T @ (st0.body_pos[f"talus_{side}"] - Ofm)  # ankle centre in the foot frame (m)
        out[side] = (Op[good] - Of[good], np.einsum("tij,j->ti", Rp[good], th) - np.einsum("tij,j->ti", Rf[good], ta),
                     float(np.linalg.norm(st.body_pos[f"femur_{side}"] - st.body_pos[f"talus_{side}"])))
    return out


LIST_FIX_MAX = np.radians(5.0)


def leg_symmetry(model: Model, q_ref: np.ndarray, mapping: Mapping, pts: dict, good: np.ndarray,
                 s: float) -> np.ndarray:
    """A constant turn of the clip's pelvis frame about its forward axis (pelvis list, within
    ±5°) that gives both legs the same longest hip-to-ankle length over the clip. The pelvis
    frame comes from markers on the skin at generic places; a frame listed by a degree lowers
    one hip centre and that leg, too long for its foot, bends its knee throughout (a constant
    left–right knee offset). Legs of equal length are the model's assumption anyway."""
    from scipy.optimize import brentq

    sides = list(mapping.legs)
    if len(sides) != 2:
        return np.eye(3)

    def fix(a: float) -> np.ndarray:
        c, sn = math.cos(a), math.sin(a)
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -sn], [0.0, sn, c]])

    def asym(a: float) -> float:
        t = _leg_terms(model, q_ref, mapping, pts, good, fix(a))
        (d0, r0, l0), (d1, r1, l1) = t[sides[0]], t[sides[1]]
        return float(np.linalg.norm(s * d0 + r0, axis=1).max() / l0 - np.linalg.norm(s * d1 + r1, axis=1).max() / l1)

    lo, hi = asym(-LIST_FIX_MAX), asym(LIST_FIX_MAX)
    if lo * hi > 0:
        return np.eye(3)  # no turn within ±5° evens them: leave the markers' frame
    return fix(brentq(asym, -LIST_FIX_MAX, LIST_FIX_MAX, xtol=1e-5))


def leg_scale(model: Model, q_ref: np.ndarray, mapping: Mapping, pts: dict, good: np.ndarray,
              fix: np.ndarray = np.eye(3)) -> float:
    """Clip → model scale from leg length: hip centre to ankle centre, its maximum over the clip
    `LEG_REACH` × the model's with the knee straight.

    Neither centre is a marker: the hip centre is the model's carried on the clip's pelvis frame,
    the ankle centre (talus origin) the model's carried on the clip's foot frame (offsets in the
    model's size, not scaled), so the clip length at scale s is |s (O_p − O_f) + R_p t_h − R_f t_a|
    and s is found by root bracketing. Measuring to the ankle centre keeps the ankle angle out of
    it. Pelvis width and foot length (the segments) say little about leg length, and a leg scaled
    too long must bend its knee to fit: a crouched stance.
    """
    from scipy.optimize import brentq

    legs = _leg_terms(model, q_ref, mapping, pts, good, fix)
    terms = [(d, r) for d, r, _ in legs.values()]
    target = float(np.mean([l for _, _, l in legs.values()]))

    def excess(s: float) -> float:
        return max(float(np.linalg.norm(s * d + r, axis=1).max()) for d, r in terms) - LEG_REACH * target

    try:
        return float(brentq(excess, 0.2, 5.0, xtol=1e-6))
    except ValueError:
        raise MocapError(f"{mapping.source}: legs: no scale in 0.2–5 makes the clip's legs the model's length "
                         "(check the foot and pelvis markers and the clip's units)") from None


KNEE_CALIBRATE_DEG = (30.0, 180.0)  # frames whose hip-to-ankle distance says this much knee flexion calibrate the clusters
KNEE_NEAR_EXTENSION_DEG = 30.0  # clusters used for a leg whose stance knee (median, by the distance) is below this
# (measured with the plates' stance: the gait2392 walk 22° and 25°, Hamner's run 41° and 41°)
KNEE_STANCE_ONLY = True
KNEE_STANCE_SMOOTH_S = 0.1
KNEE_BLEND_DEG = (20.0, 40.0)  # the clusters' knee below the first, the distance's above the second, blended between
KNEE_CLUSTER_FIT_DEG = 5.0  # the clusters' knee is used only if it fits those frames this well (RMS)
KNEE_MIN_DEG = 2.0  # knee target floor: MyoLeg's knee stops at 0°, a hard foot target needs a margin


def _cluster_frames(pts: dict, names) -> np.ndarray:
    """(T, 3, 3) rotations of a marker cluster: x first→second marker, z normal to the first three."""
    a, b, c = (pts[n] for n in names[:3])
    x = b - a
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    z = np.cross(x, c - a)
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], axis=2)


def leg_cluster_knee(pts: dict, thigh, shank) -> np.ndarray:
    """(T,) knee rotation (deg, up to a gain and offset) from thigh and shank clusters: the
    shank-in-thigh rotation, relative to its mean, about its principal axis (the knee's flexion
    axis: walking moves the knee about it far more than about the others)."""
    from scipy.spatial.transform import Rotation

    rel = Rotation.from_matrix(np.einsum("tji,tjk->tik", _cluster_frames(pts, thigh), _cluster_frames(pts, shank)))
    rv = (rel.mean().inv() * rel).as_rotvec()
    axis = np.linalg.svd(rv - rv.mean(axis=0), full_matrices=False)[2][0]
    return np.degrees(rv @ axis)


def leg_knee_table(model: Model, q_ref: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Knee angles (rad, 0–120°) and the model's hip-centre-to-ankle-centre distance at each
    (m; the knee's coupled translations included, every other joint at zero)."""
    th = np.radians(np.linspace(0.0, 120.0, 481))
    d = np.empty(len(th))
    zero = {n: 0.0 for n in model.joint_names}
    for k, t in enumerate(th):
        q = model.posture_from_angles({**zero, f"knee_angle_{side}": float(t)}, root=q_ref[: model.nq_root])
        st = model.evaluate(q, bodies=(f"femur_{side}", f"talus_{side}"))
        d[k] = np.linalg.norm(st.body_pos[f"femur_{side}"] - st.body_pos[f"talus_{side}"])
    return th, d


def leg_knee_targets(model: Model, q_ref: np.ndarray, mapping: Mapping, P: dict, pelvis_pos: np.ndarray,
                     pelvis_mat: np.ndarray, contact: dict, rate: float, clusters: dict):
    """Knee targets near extension from the thigh and shank clusters (`clusters[side]` their
    names), or from the knee angle the knee and ankle markers imply with the hip centre
    (`clusters[side] == "markers"`, a map with those markers and no clusters).

    With the pelvis and foot poses fixed the knee angle follows from the hip-to-ankle distance,
    and near extension that distance hardly changes with the angle: 5 mm of it is about 8° of
    knee there (measured on the gait2392 walk: OpenSim's own hip and ankle centres move 3–6 mm
    within the pelvis and foot marker frames, so no constant hip or ankle centre fixes it). The
    clusters see the knee's rotation directly. Per side, the shank-in-thigh rotation about its
    principal axis (`leg_cluster_knee`) is calibrated (gain and offset) on the frames whose
    distance says the knee is well flexed (> 30°, where the distance is a good measure), and
    used in stance where the knee is near extension (below 20°; the distance's angle above 40°
    and in swing, blended in between and over 0.1 s at contact changes). A leg whose stance knee
    is flexed 30° or more (running) keeps the distance: the clusters, moving on the soft tissue
    at impact, made the run's knee worse. Clusters that do not follow the knee (gain outside
    0.7–1.4 or a fit worse than 5°, e.g. markers in a line) are not used. The targets then get
    that knee: the pelvis is raised (vertically, by the mean over the feet in stance, low-pass
    filtered at 1 Hz, at most 3 cm: at 6 Hz the walk's vertical root residual with the plates'
    forces as loads rose from 20 to 52 N) and each foot moved along its leg by what
    remains. Returns (pelvis positions, per-side foot shifts (T, 3), report)."""
    from scipy.signal import butter, filtfilt

    up = np.array([0.0, 0.0, 1.0])
    L0 = model_landmarks(model, q_ref, mapping)
    st = model.evaluate(q_ref, bodies=("pelvis", "femur_r", "femur_l", "talus_r", "talus_l"))
    T = len(pelvis_pos)
    hip, ank, dcur, dstar, report = {}, {}, {}, {}, {}
    for s in SIDES:
        h = st.body_mat["pelvis"].T @ (st.body_pos[f"femur_{s}"] - st.body_pos["pelvis"])
        hip[s] = pelvis_pos + np.einsum("tij,j->ti", pelvis_mat, h)
        spec = mapping.feet[s].frame
        Ofm, Rfm = build_frames(spec, L0, None, up)
        Of, Rf = build_frames(spec, P, None, up)
        ank[s] = Of + np.einsum("tij,j->ti", Rf, Rfm.T @ (st.body_pos[f"talus_{s}"] - Ofm))
        dcur[s] = np.linalg.norm(hip[s] - ank[s], axis=1)
        th, d = leg_knee_table(model, q_ref, s)
        theta_d = np.degrees(np.interp(-dcur[s], -d, th))  # d falls with the angle
        dstar[s] = dcur[s]
        if s not in clusters:
            continue
        if clusters[s] == "markers":
            u, v = hip[s] - P[mapping.knees[s]], P[mapping.ankles[s]] - P[mapping.knees[s]]
            cos = np.sum(u * v, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
            c = 180.0 - np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        else:
            c = leg_cluster_knee(P, *clusters[s])
        w = (theta_d > KNEE_CALIBRATE_DEG[0]) & (theta_d < KNEE_CALIBRATE_DEG[1])
        med = float(np.median(theta_d[contact[s]])) if contact[s].any() else float("nan")
        rep = {"source": "distance", "calibration_frames": int(w.sum()), "stance_knee_median_deg": med}
        report[s] = rep
        if w.sum() < 10 or not med < KNEE_NEAR_EXTENSION_DEG:
            continue  # a stance knee flexed well past extension (running): the distance measures it well
        g = np.polyfit(c[w], theta_d[w], 1)
        fit = float(np.sqrt(np.mean((np.polyval(g, c[w]) - theta_d[w]) ** 2)))
        rep.update(gain=float(g[0]), fit_rms_deg=fit)
        if not (0.7 < abs(g[0]) < 1.4 and fit < KNEE_CLUSTER_FIT_DEG):
            continue  # clusters that do not follow the knee (e.g. markers in a line): keep the distance
        b0, b1 = KNEE_BLEND_DEG
        blend = np.clip((theta_d - b0) / (b1 - b0), 0.0, 1.0)
        if KNEE_STANCE_ONLY:
            n = max(1, int(round(KNEE_STANCE_SMOOTH_S * rate)))
            on = np.convolve(np.pad(contact[s].astype(float), n // 2, mode="edge"), np.ones(n) / n, mode="valid")[:T]
            blend = np.maximum(blend, 1.0 - on)
        target = np.maximum(blend * theta_d + (1.0 - blend) * np.polyval(g, c), KNEE_MIN_DEG)
        dstar[s] = np.interp(np.radians(target), th, d)
        rep["source"] = "markers" if clusters[s] == "markers" else "clusters"
        rep["knee_change_rms_deg"] = float(np.sqrt(np.mean((target - theta_d) ** 2)))
    # the pelvis rises by what the feet in stance ask (first order: along the leg's vertical part)
    ask = np.full((T, 2), np.nan)
    for j, s in enumerate(SIDES):
        uz = (hip[s] - ank[s])[:, 2] / np.maximum(dcur[s], 1e-9)
        ask[contact[s], j] = ((dstar[s] - dcur[s]) / np.maximum(uz, 0.5))[contact[s]]
    has = np.isfinite(ask).any(axis=1)
    dz = np.zeros(T)
    if has.any():
        dz = np.interp(np.arange(T), np.flatnonzero(has), np.nanmean(ask[has], axis=1))
        if KNEE_PELVIS_CUTOFF_HZ <= 0.0:
            dz = np.full(T, float(np.mean(dz)))
        elif T > 12:
            b, a = butter(2, min(KNEE_PELVIS_CUTOFF_HZ / (0.5 * rate), 0.99))
            dz = filtfilt(b, a, dz)
        dz = np.clip(dz, -KNEE_PELVIS_SHIFT_MAX_M, KNEE_PELVIS_SHIFT_MAX_M)
    pelvis_new = pelvis_pos + np.outer(dz, up)
    shift = {}
    for s in SIDES:
        hn = hip[s] + np.outer(dz, up)
        v = ank[s] - hn
        shift[s] = hn + v * (dstar[s] / np.linalg.norm(v, axis=1))[:, None] - ank[s]
        if s in report:
            report[s]["foot_shift_rms_m"] = float(np.sqrt(np.mean(np.sum(shift[s] ** 2, axis=1))))
    if report:
        report["pelvis_shift_rms_m"] = float(np.sqrt(np.mean(dz**2)))
        report["pelvis_shift_max_m"] = float(np.abs(dz).max())
    return pelvis_new, shift, report


KNEE_PELVIS_SHIFT_MAX_M = 0.03
KNEE_PELVIS_CUTOFF_HZ = 1.0  # faster pelvis changes are vertical accelerations the plates do not show


def _stance(clip, mapping, P, L, opts, A, s, c_from, H, c_to):
    """Stance per foot (`stance.Stance`) and, with `opts.grf`, the plates in the model world."""
    from muscleik.retarget.stance import Stance, kinematic_stance, lowest_point

    low, heights = {}, {}
    for side in SIDES:
        f = mapping.feet[side]
        low[side] = lowest_point(P[f.heel], P[f.toe])
        heights[side] = low[side][:, 2] - min(L[f.heel][2], L[f.toe][2])
    kin = kinematic_stance(low, heights, clip.rate, contact_height=opts.contact_height,
                           contact_speed=opts.contact_speed, treadmill_speed=opts.treadmill_speed)
    if not opts.grf:
        return kin, None
    from muscleik.retarget.grf import read_grf, stance_from_plates

    raw = read_grf(opts.grf)
    times = clip.t0 + clip.times
    try:
        at = raw.resample(times)
    except MocapError as e:
        raise MocapError(f"{e} [clip {clip.source}]") from None
    M = H @ A  # lab axes -> model world axes
    plates = at.transformed(M, s, c_to - s * (c_from @ H.T))
    feet = {side: 0.5 * (P[mapping.feet[side].heel] + P[mapping.feet[side].toe]) for side in SIDES}
    contact = stance_from_plates(plates, feet, np.array([0.0, 0.0, 1.0]), opts.grf_threshold)
    added = plates_miss_steps(contact, kin.contact, clip.rate)
    return Stance(contact, "grf+kinematic" if added else "grf", kin.belt_velocity), plates


STEP_MIN_S = 0.1  # a kinematic stance shorter than this is not a step
STEP_PLATE_TOL_S = 0.05  # a plate's stance within this of a kinematic step's ends belongs to it


def plates_miss_steps(contact: dict, kin: dict, rate: float) -> int:
    """Overground plates are under some steps only: a kinematic stance (a step of at least
    0.1 s) that no plate sees for that foot, even in part, is a step off the plates and is kept
    as stance (in place in `contact`). Steps a plate sees keep the plate's frames. Returns the
    number of frames added. (On a treadmill or a run every step is on the plates: nothing is
    added.)"""
    added = 0
    tol = int(round(STEP_PLATE_TOL_S * rate))
    for s, k in kin.items():
        c = contact[s]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], k.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            if (b - a) / rate < STEP_MIN_S or c[max(0, a - tol):b + tol].any():
                continue
            added += int((~c[a:b]).sum())
            c[a:b] = True
    return added


MTP_GRID = np.linspace(-0.5, 0.5, 41)  # rad: toes angles tried to keep a lifted heel's toes flat
TOES_FLAT_BELOW_M = (0.03, 0.06)  # toes kept flat when their lowest point is below the first height,
# not at all above the second (swing), blended in between


def toes_on_floor(model: Model, side: str, pos: np.ndarray, mat: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Toes orientations (T, 3, 3) for toes targets `pos`, `mat` that carry the whole foot as one
    rigid frame (heel and toe markers): where that frame tips the toes nose-down (heel off,
    push-off), the toes turn about the mtp axis, by the smallest angle from the reference
    posture's, until their tips are no lower than the ball of the foot, as the subject's toes
    stay flat on the floor while the heel rises. (The OpenSim tutorial marker sets put every foot
    marker on the heel bone: they cannot see the toes.)"""
    from scipy.spatial.transform import Rotation

    m = model.m
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"mtp_angle_{side}")
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"toes_{side}")
    if jid < 0 or bid < 0 or np.any(m.jnt_pos[jid] != 0):
        return mat
    tips = np.array([c.local for c in model.contacts if c.body == bid and c.kind == "toe"])
    ball = np.array([c.local for c in model.contacts if c.body == bid and c.kind == "mth"])
    if not len(tips) or not len(ball):
        return mat
    q0 = model.joint_angles(q_ref).get(f"mtp_angle_{side}", 0.0)
    lo, hi = m.jnt_range[jid] if m.jnt_limited[jid] else (-np.inf, np.inf)
    grid = MTP_GRID[(MTP_GRID + q0 >= lo) & (MTP_GRID + q0 <= hi)]
    Rg = Rotation.from_rotvec(np.outer(grid, m.jnt_axis[jid])).as_matrix()  # (G, 3, 3) toes-local turn
    zt = np.einsum("tj,gjl,kl->tgk", mat[:, 2, :], Rg, tips).min(axis=2)  # (T, G) relative to the toes origin
    zb = np.einsum("tj,gjl,kl->tgk", mat[:, 2, :], Rg, ball).min(axis=2)
    ok = zt >= zb - 1e-4
    zero = int(np.argmin(np.abs(grid)))
    low = pos[:, 2] + np.minimum(zt[:, zero], zb[:, zero])  # lowest toes point of the rigid foot (m)
    a, b = TOES_FLAT_BELOW_M
    weight = np.clip((b - low) / (b - a), 0.0, 1.0)
    out = mat.copy()
    axis = m.jnt_axis[jid]
    for t in np.flatnonzero(~ok[:, zero] & (weight > 0)):
        cand = np.flatnonzero(ok[t])
        g = cand[np.argmin(np.abs(grid[cand]))] if len(cand) else int(np.argmax(zt[t] - zb[t]))
        out[t] = mat[t] @ Rotation.from_rotvec(axis * grid[g] * weight[t]).as_matrix()
    return out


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
    dynamics: "DynamicsResult | None" = None
    reference: dict | None = None  # joint -> {"rmse_deg", "offset_deg", "raw_rmse_deg", "frames"}
    ik_steps: dict = field(default_factory=dict)  # IK steps per pass ("first_pass" only with a demand pass)
    timings: dict = field(default_factory=dict)  # seconds per stage (prepare, passes, demand, errors, dynamics)
    seams: dict = field(default_factory=dict)  # per pass run in two processes: see `track_parallel`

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
            "ik_steps": dict(self.ik_steps), "timings_s": dict(self.timings),
        }
        if self.seams:
            out["processes"] = 2
            out["seams"] = {k: dict(v) for k, v in self.seams.items()}
        for k in ("knee", "ankle"):
            if f"{k}_r_m" in e:
                out[f"{k}_rmse_m"] = rms(np.concatenate([e[f"{k}_r_m"], e[f"{k}_l_m"]]))
        out["stance_source"] = p.stance_source
        out["treadmill_speed_m_s"] = float(np.linalg.norm(p.belt_velocity))
        out["flight_frames"] = int(p.flight.sum())
        d = self.dynamics
        if d is not None:
            ok = np.isfinite(d.residual_force).all(axis=1)  # solved frames (the others: statics_infeasible)
            rf, rm = d.residual_force[ok], d.residual_moment[ok]
            out["residual_force_rms_n"] = rms(np.linalg.norm(rf, axis=1))
            out["residual_moment_rms_nm"] = rms(np.linalg.norm(rm, axis=1))
            out["residual_force_rms_xyz_n"] = [rms(rf[:, i]) for i in range(3)]
            out["residual_moment_rms_xyz_nm"] = [rms(rm[:, i]) for i in range(3)]
            out["residual_force_peak_n"] = float(np.linalg.norm(rf, axis=1).max()) if len(rf) else float("nan")
            out["body_weight_n"] = float(self.model.body_mass * 9.81)
            out["cutoff_hz"] = d.cutoff_hz
            out["grf_as_loads"] = bool(d.grf_loads)
            out["trunk_source"] = d.trunk_source
            if d.grf_loads:
                out["subject_mass_kg"] = d.subject_mass_kg
                out["grf_scale"] = d.grf_scale
            if d.reserve is not None:
                used = np.any(d.reserve != 0, axis=1)
                peak = np.abs(d.reserve).max(axis=0)
                joints = self.model.coord_names[self.model.n_root:]
                out["reserve_frames"] = int(used.sum())
                out["reserve_rms_nm"] = rms(np.linalg.norm(d.reserve, axis=1))
                out["reserve_peak_nm"] = {j: float(v) for j, v in zip(joints, peak) if v > 0}
            if d.residual_retried is not None:
                out["residual_retried_frames"] = int(d.residual_retried.sum())
        if p.knee:
            out["knee_targets"] = p.knee
        if p.foot_level_deg:
            out["foot_level_deg"] = dict(p.foot_level_deg)  # per side, the foot frame's tilt taken out
        implied = knee_vs_markers(self.model, p, self.q, self.q_ref)
        if implied:
            out.update(implied)
        if self.reference:
            for joint, r in self.reference.items():
                out[f"{joint}_rmse_deg"] = r["rmse_deg"]
                out[f"{joint}_offset_deg"] = r["offset_deg"]
                out[f"{joint}_raw_rmse_deg"] = r["raw_rmse_deg"]
            out["reference_frames"] = max(r["frames"] for r in self.reference.values())
        return out


@dataclass
class DynamicsResult:
    """Per-frame inverse dynamics of the retargeted motion and the muscle statics it needs."""

    demand: np.ndarray  # (T, n) M q̈ + c, N / N·m
    forces: np.ndarray  # (T, m) muscle forces, N
    feasible: np.ndarray  # (T,)
    residual_force: np.ndarray  # (T, 3) N, world
    residual_moment: np.ndarray  # (T, 3) N·m, world, about the pelvis origin
    contact_force: np.ndarray  # (T, 2, 3) N: summed ground force per foot (r, l)
    cutoff_hz: float | None
    reserve: np.ndarray | None = None  # (T, n − n_root) N·m reserve torques per joint (0: the muscles sufficed)
    first_failed: np.ndarray | None = None  # (T,) the first solve failed (then retried, see `_rescue`)
    residual_retried: np.ndarray | None = None  # (T,) solved with RETRY_RESIDUAL_FACTOR × cheaper residuals
    grf_loads: bool = False  # the plates' forces were known loads (else contact unknowns)
    trunk_source: str = "rigid"  # "rigid" torso, trunk joints as the "ik" left them, or from the shoulder "markers"
    q: np.ndarray | None = None  # (T, nq) the postures the dynamics used (the IK's, trunk joints from the markers)
    grf_scale: float | None = None  # model mass / subject mass applied to the plates' forces
    subject_mass_kg: float | None = None


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(math.acos(max(-1.0, min(1.0, c))))


def retarget(clip: Clip | str | Path, model: Model | None = None, opts: RetargetOptions = RetargetOptions(),
             progress: bool = False) -> RetargetResult:
    """Retarget a clip (object or path) onto the model; `progress` draws a bar on stderr.

    A clip is timed input: balance is dynamic (no COM-over-polygon rule; see `make_ik`), and with
    `opts.dynamics` the muscle forces come from the clip's own inverse dynamics afterwards
    (`dynamic_statics`), with root residuals reported.
    """
    clock = time.perf_counter
    timings, steps, seams = {}, {}, {}
    t = clock()
    if not isinstance(clip, Clip):
        clip = read_clip(clip, scale=opts.scale)
    mapping = load_mapping(opts.map or default_mapping_for(clip))
    model = model or Model(opts.model)
    q_ref = model.standing_posture()
    prep = prepare(clip, mapping, model, q_ref, opts)
    goals = prep.goals(opts.soft)
    bar = Progress(len(goals), clip.name, progress)
    t0 = clock()
    timings["prepare"] = t0 - t
    demand_pass = opts.dynamics and opts.criterion == "muscle" and _goal_takes_demand() and len(goals) >= 3
    if demand_pass:
        # The muscle criterion's statics needs each frame's demand M q̈ + c, which needs the
        # motion: a minimum-norm pass gives it (the targets fix the posture up to the toes).
        from muscleik import dynamics as dyn

        first, log = track_pass(model, "min_norm", q_ref, goals, opts, statics=False)  # postures only
        steps["first_pass"] = log["steps"]
        seams["first_pass"] = log.get("seam")
        t = clock()
        timings["first_pass"] = t - t0
        q_first = np.array([st.q for st in first])
        _, D = dyn.demand(model, q_first, clip.rate, opts.cutoff_hz)
        timings["demand"] = clock() - t
        goals = [replace(g, demand=D[k]) for k, g in enumerate(goals)]
        # predictive: the muscle pass starts each frame from its last posture moved as the first
        # pass moved between the two frames (most frames then take one step)
        guide = q_first if opts.drive == "predictive" else None
    else:
        guide = None
    t = clock()
    states, log = track_pass(model, opts.criterion, q_ref, goals, opts, bar, guide)  # a clip is timed input
    steps["final_pass"] = log["steps"]
    seams["final_pass"] = log.get("seam")
    timings["final_pass"] = clock() - t
    solve_s = clock() - t0
    t = clock()

    T = len(states)
    q = np.array([s.q for s in states])
    forces = np.array([s.forces if s.forces is not None else np.full(len(model.muscle_names), np.nan)
                       for s in states])
    feasible = np.array([s.feasible for s in states])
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
    timings["errors"] = clock() - t
    dynres = None
    if opts.dynamics and T >= 3:
        t = clock()
        dynres = dynamic_statics(model, prep, q, cutoff_hz=opts.cutoff_hz, residual_force=opts.residual_force,
                                 grf_loads=opts.grf_loads and prep.plates is not None, subject_mass=opts.subject_mass,
                                 grf_threshold=opts.grf_threshold, reserves=opts.reserves,
                                 trunk_markers=opts.trunk_markers)
        forces, feasible = dynres.forces, dynres.feasible
        timings["dynamics"] = clock() - t
    reference = compare_reference(model, prep, q, opts.reference) if opts.reference else None
    return RetargetResult(prep, q, [s.status for s in states], forces, feasible, err, solve_s,
                          opts.criterion, model, q_ref, dynres, reference, steps, timings,
                          {k: v for k, v in seams.items() if v is not None})


# =========================================================================== IK driving
def _goal_takes_demand() -> bool:
    from muscleik.ik import Goal

    return "demand" in getattr(Goal, "__dataclass_fields__", {})


@dataclass(frozen=True)
class Tracked:
    """What retargeting keeps of one frame's IK solve (light enough to come from another process)."""

    q: np.ndarray
    status: str
    forces: np.ndarray | None  # (m,) N: the IK's own statics at the posture (None: not solved)
    feasible: bool

    @classmethod
    def of(cls, st) -> "Tracked":
        res = st.statics
        return cls(np.asarray(st.q), st.status, None if res is None else np.asarray(res.forces),
                   bool(res is not None and res.feasible))


PARALLEL_MIN_FRAMES = 40  # shorter clips: one process (a second one would cost more than it saves)
PARALLEL_OVERLAP = 8  # frames a later chunk without a guide starts before its seam (its approach forgotten)
PARALLEL_APPROACH_FRAMES = 12  # that chunk's approach from standing costs about as many frames' steps
SEAM_TOL_RAD = 2e-3  # rad: twice the IK's stopping step (CONVERGED_STEP); a seam further apart falls back


def track_pass(model: Model, criterion: str, q_ref: np.ndarray, goals: list, opts: RetargetOptions, bar=None,
               guide: np.ndarray | None = None, statics: bool = True) -> tuple[list, dict]:
    """One IK pass over `goals` with a fresh IK of `criterion` (see `track_goals`), in one or two
    processes (`opts.processes`, `track_parallel`). `statics`: see `make_ik`. Returns ([Tracked]
    per frame, log: "steps", and "seam" when split)."""
    import multiprocessing as mp

    # a daemonic process (a worker pool's) may not start one, and without fork the child would load
    # the model again: there the pass runs here
    if (opts.processes > 1 and len(goals) >= PARALLEL_MIN_FRAMES and not mp.current_process().daemon
            and "fork" in mp.get_all_start_methods()):
        return track_parallel(model, criterion, q_ref, goals, opts, bar, guide, statics)
    log = {}
    states = track_goals(model, make_ik(model, criterion, q_ref, dynamic=True, drive=opts.drive, statics=statics), q_ref, goals, opts,
                         bar, guide=guide, log=log)
    return [Tracked.of(st) for st in states], log


def track_parallel(model: Model, criterion: str, q_ref: np.ndarray, goals: list, opts: RetargetOptions, bar=None,
                   guide: np.ndarray | None = None, statics: bool = True) -> tuple[list, dict]:
    """The pass split at frame m (the middle, moved by half the child's extra work) into two processes (a
    forked child: the model is not loaded again). This process tracks frames 0…m, the child
    m…T−1: started at the guide's
    posture of frame m (as the first frame is) or, without a guide, `PARALLEL_OVERLAP` frames
    before m from standing (the approach). Frame m is solved by both: if their joint angles
    differ by more than `SEAM_TOL_RAD` the whole pass is run again in this process, so the
    result is never a stitch the sequential run would not give. log["seam"]: frame, the
    difference there (rad), whether it fell back, steps and CPU seconds of both chunks (this
    process's first; overlap included)."""
    import multiprocessing as mp
    import traceback

    T = len(goals)
    # the child's approach and overlap are extra work: the seam moves by half of it (equal chunks)
    m = T // 2 if guide is not None else min(T - 2, (T + PARALLEL_OVERLAP + PARALLEL_APPROACH_FRAMES) // 2)
    start = m if guide is not None else max(1, m - PARALLEL_OVERLAP)
    sub = (lambda a, b: None) if guide is None else (lambda a, b: guide[a:b])
    ctx = mp.get_context("fork")  # the child inherits the loaded model and the goals
    recv, send = ctx.Pipe(duplex=False)

    def child():
        try:
            log = {}
            c0 = time.process_time()
            ik = make_ik(model, criterion, q_ref, dynamic=True, drive=opts.drive, statics=statics)
            states = track_goals(model, ik, q_ref, goals[start:], opts, guide=sub(start, T), log=log)
            send.send(("ok", [Tracked.of(st) for st in states[m - start:]], (log["steps"], time.process_time() - c0)))
        except BaseException:  # noqa: BLE001  (reported to the parent, which raises)
            send.send(("error", traceback.format_exc(), (0, 0.0)))
        finally:
            send.close()

    proc = ctx.Process(target=child, daemon=True)
    proc.start()
    send.close()
    try:
        log = {}
        c0 = time.process_time()
        head = track_goals(model, make_ik(model, criterion, q_ref, dynamic=True, drive=opts.drive, statics=statics), q_ref,
                           goals[:m + 1], opts, bar, guide=sub(0, m + 1), log=log)
        cpu = time.process_time() - c0
        kind, tail, (tail_steps, tail_cpu) = recv.recv()
    finally:
        proc.join(timeout=60)
        recv.close()
    if kind != "ok":
        raise RuntimeError(f"retargeting frames {start}–{T - 1} in a second process failed:\n{tail}")
    j = slice(model.nq_root, None)
    gap = float(np.abs(head[m].q[j] - tail[0].q[j]).max())
    seam = {"frame": m, "joint_gap_rad": gap, "fell_back": gap > SEAM_TOL_RAD,
            "steps": [log["steps"], tail_steps], "cpu_s": [cpu, tail_cpu], "overlap": m - start}
    if seam["fell_back"]:
        log = {}
        states = track_goals(model, make_ik(model, criterion, q_ref, dynamic=True, drive=opts.drive, statics=statics), q_ref, goals,
                             opts, guide=guide, log=log)
        return [Tracked.of(st) for st in states], {"steps": log["steps"] + sum(seam["steps"]), "seam": seam}
    if bar:
        for k in range(m + 1, T):
            bar(k)
    out = [Tracked.of(st) for st in head[:m]] + tail
    return out, {"steps": log["steps"] + tail_steps, "seam": seam}


def track_goals(model: Model, ik, q_ref: np.ndarray, goals: list, opts: RetargetOptions, bar=None,
                guide: np.ndarray | None = None, log: dict | None = None) -> list:
    """Follow `goals` with `ik`: approach the first from the reference posture, intermediate
    goals where targets jump, a lost frame approached again from where the IK is.

    `opts.drive == "predictive"`: each frame starts from a predicted posture, the last one moved
    by the motion of `guide` (T, nq: postures of an earlier pass over the same goals) between the
    two frames, or without a guide by the last frame's velocity (constant-velocity prediction);
    the IK's steps take what the prediction missed, with no intermediate goals (`PREDICT_*`).
    With a guide the first frame starts at the guide's first posture (no approach from standing).
    "stepwise": every frame reached from the last through intermediate goals at most
    `BETWEEN_MOVE_M` apart, each solved to convergence (the reference path; 4–10× the steps).
    `log`, when given, receives "steps": the IK steps taken (approach included)."""
    predictive = opts.drive == "predictive"
    taken = [0]

    def solve(goal, **kw):
        st = ik.solve(goal, **kw)
        taken[0] += st.iterations
        return st

    if guide is not None and not predictive:
        raise ValueError("a guide pass is only used by the predictive drive")
    if guide is not None and len(guide) != len(goals):
        raise ValueError(f"guide has {len(guide)} postures for {len(goals)} goals")
    if guide is not None:
        ik.update(guide[0])
    else:
        n, it = (PREDICT_APPROACH_STEPS, PREDICT_APPROACH_ITER) if predictive else (APPROACH_STEPS, APPROACH_ITER)
        for g in approach_goals(model, q_ref, goals[0], n):  # from the reference posture to frame 0
            solve(g, max_iter=it)
    solve(goals[0], max_iter=opts.max_iter_first)
    states = []
    for k, g in enumerate(goals):
        if k and predictive:
            moved = _predicted(model, ik, states, guide, k)
            if moved is not None:
                ik.update(moved)
        elif k:
            for h in between_goals(goals[k - 1], g):
                solve(h, max_iter=BETWEEN_ITER)
        st = solve(g)
        if st.pelvis_error > RECOVER_M or st.toe_drift > RECOVER_M:
            # lost (a target out of reach): approach the goal again from where the IK is
            n = int(min(APPROACH_STEPS, math.ceil(max(st.pelvis_error, st.toe_drift) / BETWEEN_MOVE_M)))
            for h in approach_goals(model, ik.q, g, n):
                solve(h, max_iter=BETWEEN_ITER)
            st = solve(g)
        states.append(st)
        if bar:
            bar(k)
    if log is not None:
        log["steps"] = taken[0]
    return states


def _predicted(model: Model, ik, states: list, guide: np.ndarray | None, k: int) -> np.ndarray | None:
    """Posture to start frame k from (see `track_goals`), joints clipped to the IK's ranges;
    None when there is nothing to predict from (frame 1 without a guide)."""
    q = ik.q
    if guide is not None:
        d = model.difference(guide[k], guide[k - 1])
    elif len(states) >= 2:
        d = model.difference(states[-1].q, states[-2].q)
    else:
        return None
    out = model.integrate(q, d)
    j = slice(model.nq_root, None)
    out[j] = np.clip(out[j], ik.lower[model.n_root:], ik.upper[model.n_root:])
    return out if np.isfinite(out).all() else None


APPROACH_STEPS = 40  # goals from the reference posture to the first frame
APPROACH_ITER = 20
APPROACH_LIFT_M = 0.05  # feet lifted mid-way so they do not scrape the floor
BETWEEN_MOVE_M = 0.02  # a target moving (m) or turning (rad, BETWEEN_TURN_RAD) more between frames
BETWEEN_TURN_RAD = 0.05  # gets intermediate goals
BETWEEN_ITER = 10
IK_JOINT_LIMITS = True  # the model's joint ranges stay on (without them the running clip tracks, with absurd ankles)
RECOVER_M = 0.02  # a frame left this far off its targets is approached again from the current posture
# Predictive drive (`track_goals`): the prediction leaves a few mm per frame at 60 Hz (a swing
# foot's acceleration × dt²) and more where a foot lands or leaves; the IK takes that in steps of
# up to PREDICT_STEP_M per position target (its trust region; the nonlinear check still halves a
# step that breaks the hard levels), without intermediate goals. The first frame is approached
# from standing in PREDICT_APPROACH_STEPS goals of PREDICT_APPROACH_ITER steps (waypoints, not
# postures to converge on), then solved to convergence.
PREDICT_STEP_M = 0.05
PREDICT_APPROACH_STEPS = 10
PREDICT_APPROACH_ITER = 3


def make_ik(model: Model, criterion: str, q_ref: np.ndarray, dynamic: bool, drive: str = "predictive",
            statics: bool = True):
    """The IK for a clip. `dynamic`: timed input, balance by the dynamics (`balance="dynamic"`),
    not by the COM over the support polygon (single support and flight have no static balance).
    `drive` (see `track_goals`): "predictive" allows position steps of `PREDICT_STEP_M`.
    `statics` False: solves do not report the statics where the criterion does not need it (a
    pass that only gives postures)."""
    from muscleik.ik import IK, IKConfig

    if drive not in DRIVES:
        raise ValueError(f"drive={drive!r}: choose one of {', '.join(DRIVES)}")
    step = {"max_pelvis_step": PREDICT_STEP_M} if drive == "predictive" else {}
    step["solve_statics"] = statics
    if not dynamic:
        return IK(model, IKConfig(criterion=criterion, **step), q0=q_ref)
    # Loaded heels may lift within a step: in gait the static contact forces the IK computes are
    # not the ones the motion has (those come from the dynamics afterwards).
    return IK(model, IKConfig(criterion=criterion, joint_limits=IK_JOINT_LIMITS, contact_complementarity=False,
                              balance="dynamic", **step), q0=q_ref)


def _lerp_pose(p0, R0, p1, R1, u: float):
    from scipy.spatial.transform import Rotation, Slerp

    return p0 + u * (p1 - p0), Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R0, R1])))([u]).as_matrix()[0]


def approach_goals(model: Model, q_ref: np.ndarray, goal, n: int = APPROACH_STEPS) -> list:
    """Goals from the reference posture to `goal`: the IK's steps are small (trust region, hard
    toes tasks reached within each step), so a first frame far from standing is approached."""
    from muscleik.ik import Goal

    st = model.evaluate(q_ref, bodies=("pelvis", "toes_r", "toes_l"))
    out = []
    for k in range(1, n + 1):
        u = k / n
        pp, pR = _lerp_pose(st.body_pos["pelvis"], st.body_mat["pelvis"], goal.pelvis, goal.pelvis_mat, u)
        feet = {}
        for s in SIDES:
            fp, fR = _lerp_pose(st.body_pos[f"toes_{s}"], st.body_mat[f"toes_{s}"], *goal.feet[s], u)
            feet[s] = (fp + np.array([0.0, 0.0, APPROACH_LIFT_M * math.sin(math.pi * u)]), fR)
        out.append(Goal(pp, pR, feet, None))
    return out


def between_goals(a, b, max_move: float = BETWEEN_MOVE_M) -> list:
    """Intermediate goals from `a` to `b` (both excluded) so that no target moves more than
    `max_move` per goal: a swing foot moves up to 7 cm per frame at 60 Hz."""
    from muscleik.ik import Goal

    d = max([float(np.linalg.norm(a.pelvis - b.pelvis))] + [float(np.linalg.norm(a.feet[s][0] - b.feet[s][0]))
                                                            for s in SIDES])
    turn = max([_rot_angle(a.pelvis_mat, b.pelvis_mat)] + [_rot_angle(a.feet[s][1], b.feet[s][1]) for s in SIDES])
    n = int(math.ceil(max(d / max_move, turn / BETWEEN_TURN_RAD)))
    out = []
    for k in range(1, n):
        u = k / n
        pp, pR = _lerp_pose(a.pelvis, a.pelvis_mat, b.pelvis, b.pelvis_mat, u)
        feet = {s: _lerp_pose(*a.feet[s], *b.feet[s], u) for s in SIDES}
        seg = {n_: (a.segments[n_][0] + u * (b.segments[n_][0] - a.segments[n_][0]), None)
               for n_ in (a.segments or {})} or None
        out.append(Goal(pp, pR, feet, seg))
    return out


# =========================================================================== dynamics
STANCE_CONTACT_Z = 0.01
# A frame the statics cannot solve is tried again, in this order (each reported per frame):
# (1) with the root residuals RETRY_RESIDUAL_FACTOR × cheaper. At the default price (1 N against
# activations) the QP's Hessian spans 1e-4 (contact edges) to 3e7 (residuals), and daqp stops at
# its iteration limit on some frames that are feasible (a second solver, and a linear program,
# solve them): frames whose only contact is a toe tip, at toe-off. Ten times cheaper changes the
# residual of the frames that solve both ways by < 1 %.
# (2) reserve actuators: joint torques r on the rows the muscles fall short on, the smallest such
# (least squares, from the statics' own relaxation), × (1 + margin) so the frame solves strictly
# inside the muscles' reach; the margins are tried in turn.
RETRY_RESIDUAL_FACTOR = 10.0
RESERVE_MARGINS = (1e-3, 1e-2, 0.1, 0.5)
RESERVE_FLOOR_NM = 1e-3  # N·m added to each reserve's size with the margin (shortfalls at round-off level)


def _rescue(model: Model, statics, st, mask, demand, rw, failed, reserves: bool):
    """(result, reserve (n − n_root,) N·m, retried) for a frame whose statics failed: see above.
    With reserves, B f + J_cᵀλ + r_root + r_joint = M q̈ + c − τ_g."""
    none = np.zeros(model.n - model.n_root)
    cheap = (rw[0] * RETRY_RESIDUAL_FACTOR, rw[1] * RETRY_RESIDUAL_FACTOR)
    res = statics.solve(st, mask, demand=demand, residual_weight=cheap, warm=False)
    if res.feasible:
        return res, none, True
    if not reserves:
        return failed, none, False
    s = np.zeros(model.n)
    for name, v in res.infeasible_dofs:
        s[model.index[name]] = v
    s[: model.n_root] = 0.0  # the root has its residuals already
    if not np.any(s):
        return failed, none, False
    for eps in RESERVE_MARGINS:
        r = s * (1.0 + eps) + np.sign(s) * RESERVE_FLOOR_NM
        res = statics.solve(st, mask, demand=demand - r, residual_weight=rw, warm=False)
        if res.feasible:
            return res, r[model.n_root:], False
    return failed, none, False


def dynamic_statics(model: Model, prep: Prepared, q: np.ndarray, *, cutoff_hz: float | None = 6.0,
                    residual_force: float = 1.0, grf_loads: bool = False, subject_mass: float | None = None,
                    grf_threshold: float = 20.0, reserves: bool = True, trunk_markers: bool = True) -> DynamicsResult:
    """Muscle forces frame by frame from the motion's inverse dynamics: B f + J_cᵀλ + r =
    M q̈ + c − τ_g, contacts only at the feet in stance (none in flight), root residuals r priced
    like OpenSim's residual actuators of optimal force `residual_force` (N, N·m) against the
    muscles' activations (our muscle cost is (f/A)² with A = f0/max f0).

    `grf_loads` (needs `prep.plates`): the plates' measured forces, centres of pressure and free
    moments are known loads on the feet they touch (as OpenSim's static optimisation takes its
    external loads), entering the demand as Jᵀ F at the centre of pressure; a foot so loaded has no
    contact unknowns, and the root residual is then what kinematics and plates disagree on. The
    forces are × model mass / subject mass (`subject_mass` kg, None: from the plates, see
    `grf.subject_mass`): the model is not scaled to the subject.

    `trunk_markers`: a model with a lumbar spine moves its trunk as the clip's shoulder markers
    say (`retarget.trunk`) for the dynamics and the statics; the IK left the trunk joints free."""
    from muscleik import dynamics as dyn
    from muscleik.statics import Statics

    trunk_source = "rigid" if not getattr(model, "trunk_joints", None) else "ik"
    if trunk_markers and trunk_source == "ik":
        from muscleik.retarget.trunk import clip_trunk_motion, with_trunk

        motion = clip_trunk_motion(prep) if hasattr(prep, "mapping") else None
        if motion is not None:
            q = with_trunk(model, q, motion)
            trunk_source = "markers"
    mo, D = dyn.demand(model, q, prep.clip.rate, cutoff_hz)
    T = len(q)
    loads = None
    if grf_loads:
        from muscleik.retarget.grf import plate_loads
        from muscleik.retarget.grf import subject_mass as plates_mass

        if prep.plates is None:
            raise MocapError(f"{prep.clip.source}: the plates' forces as known loads need a force file (--grf)")
        plates = prep.plates if cutoff_hz is None else prep.plates.filtered(prep.clip.rate, cutoff_hz)
        mass = plates_mass(plates, D[:, 2] / model.body_mass) if subject_mass is None else float(subject_mass)
        if not (np.isfinite(mass) and mass > 0):
            raise MocapError(f"subject mass must be a positive number of kg, got {subject_mass}")
        loads = plate_loads(model, mo.q, plates, grf_threshold, model.body_mass / mass, stance=prep.contact)
        ext = dyn.external_generalised(model, mo, loads.body, loads.point, loads.force, loads.torque)
        D = D - ext
    statics = Statics(model, "contact")
    w = residual_force / float(model.muscle.f0.max())
    nm = len(model.muscle_names)
    forces = np.full((T, nm), np.nan)
    feasible = np.zeros(T, bool)
    short = np.zeros(T, bool)  # the first solve failed
    retried = np.zeros(T, bool)  # solved with cheaper root residuals
    reserve = np.zeros((T, model.n - model.n_root))
    rf, rm = np.zeros((T, 3)), np.zeros((T, 3))
    cf = np.zeros((T, 2, 3))
    side_of = np.array([c.side for c in model.contacts])
    for k in range(T):
        st = model.evaluate(mo.q[k])
        # a stance foot bears on its lowest points (within STANCE_CONTACT_Z of its lowest one),
        # wherever the tracking left it: the floor height comes from markers, not from the plates
        mask = np.zeros(len(side_of), bool)
        for s in SIDES:
            if prep.contact[s][k] and not (loads is not None and loads.on(s)[k]):
                z = np.where(side_of == s, st.contact_pos[:, 2], np.inf)
                mask |= z <= z.min() + STANCE_CONTACT_Z
        res = statics.solve(st, mask, demand=D[k], residual_weight=(w, w))
        short[k] = not res.feasible
        if not res.feasible:
            res, reserve[k], retried[k] = _rescue(model, statics, st, mask, D[k], (w, w), res, reserves)
        feasible[k] = res.feasible
        forces[k] = res.forces
        # an unsolved frame has no residuals (NaN, left out of the figures and counted apart)
        rf[k], rm[k] = (res.residual_force, res.residual_moment) if res.feasible else (np.nan, np.nan)
        for j, s in enumerate(SIDES):
            cf[k, j] = res.contact_forces[side_of == s].sum(axis=0)
    if loads is not None:
        for j, s in enumerate(SIDES):
            cf[:, j] += loads.foot_force(s)
    return DynamicsResult(D, forces, feasible, rf, rm, cf, cutoff_hz, reserve=reserve, first_failed=short,
                          residual_retried=retried,
                          grf_loads=loads is not None, trunk_source=trunk_source, q=q,
                          grf_scale=None if loads is None else loads.scale,
                          subject_mass_kg=None if loads is None else mass)


# =========================================================================== reference
REFERENCE_JOINTS = ("hip_flexion", "knee_angle", "ankle_angle")


def compare_reference(model: Model, prep: Prepared, q: np.ndarray, path: str | Path) -> dict:
    """Joint angles against a reference .mot of the same clip (OpenSim IK, degrees or radians as
    its header says), on the clip's own time base. Per joint (both sides pooled): RMS difference
    after removing the constant offset (the mean difference, reported: marker placement and the
    models' different zero postures), and the raw RMS. Knee flexion is negative in some OpenSim
    models (gait2392, gait10dof): a reference knee mostly below zero is sign-flipped."""
    from muscleik.retarget.storage import read_storage

    ref = read_storage(path)
    if not ref.has("time"):
        raise MocapError(f"{path}: reference has no 'time' column")
    t = prep.clip.t0 + prep.times
    inside = (t >= ref.time[0] - 1e-6) & (t <= ref.time[-1] + 1e-6)
    if inside.sum() < 3:
        raise MocapError(f"{path}: reference covers {ref.time[0]:.3f}–{ref.time[-1]:.3f} s, the clip "
                         f"{t[0]:.3f}–{t[-1]:.3f} s: no common frames")
    degrees = ref.in_degrees
    if "indegrees" not in ref.header:
        # a SIMM-style header (no inDegrees line, e.g. gait2392's subject01_walk1_ik.mot) holds
        # degrees in practice: taken as degrees when a leg angle leaves ±2π (radians cannot)
        cols = [c for c in ref.columns if c.startswith(REFERENCE_JOINTS)]
        degrees = bool(cols) and max(float(np.nanmax(np.abs(ref.column(c)))) for c in cols) > 2 * math.pi
    k = 1.0 if degrees else math.degrees(1.0)
    out = {}
    for joint in REFERENCE_JOINTS:
        diffs = []
        for s in SIDES:
            name = f"{joint}_{s}"
            if not ref.has(name) or name not in model.index:
                continue
            r = np.interp(t[inside], ref.time, ref.column(name)) * k
            if joint == "knee_angle" and np.median(r) < 0:
                r = -r
            col = model.nq_root + model.index[name] - model.n_root
            diffs.append(np.degrees(q[inside, col]) - r)
        if not diffs:
            continue
        dd = np.concatenate(diffs)
        off = float(dd.mean())
        out[joint.replace("_angle", "")] = {"rmse_deg": float(np.sqrt(np.mean((dd - off) ** 2))), "offset_deg": off,
                                            "raw_rmse_deg": float(np.sqrt(np.mean(dd**2))), "frames": int(inside.sum())}
    if not out:
        raise MocapError(f"{path}: reference has none of the columns {', '.join(j + '_r' for j in REFERENCE_JOINTS)}")
    return out


def implied_knee_angles(model: Model, prep: Prepared, q_ref: np.ndarray) -> dict:
    """Knee flexion the markers imply, per side (T,) in degrees: 180° minus the angle at the knee
    marker between the hip centre (the model's, carried on the clip's pelvis frame) and the ankle
    marker. Empty for a map without knee and ankle markers on both sides."""
    mp = prep.mapping
    if set(mp.knees) != set(SIDES) or set(mp.ankles) != set(SIDES):
        return {}
    st = model.evaluate(q_ref, bodies=("pelvis", "femur_r", "femur_l"))
    out = {}
    for s in SIDES:
        h = st.body_mat["pelvis"].T @ (st.body_pos[f"femur_{s}"] - st.body_pos["pelvis"])
        pelvis = prep.pelvis_pos if prep.pelvis_shift is None else prep.pelvis_pos - prep.pelvis_shift  # the markers'
        hip = pelvis + np.einsum("tij,j->ti", prep.pelvis_mat, h)
        knee, ankle = prep.points[mp.knees[s]], prep.points[mp.ankles[s]]
        u, v = hip - knee, ankle - knee
        c = np.sum(u * v, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
        out[s] = 180.0 - np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return out


def knee_vs_markers(model: Model, prep: Prepared, q: np.ndarray, q_ref: np.ndarray) -> dict:
    """The tracked knee against the knee the markers imply (`implied_knee_angles`) in the frames
    of stance (a crouched stance shows as a large positive mean): summary keys
    `stance_knee_vs_markers_deg` (mean of ours − markers', both sides' stance frames),
    `stance_knee_vs_markers_rms_deg`, and per side. Empty without knee and ankle markers."""
    implied = implied_knee_angles(model, prep, q_ref)
    if not implied:
        return {}
    d, per = [], {}
    for s in SIDES:
        col = model.nq_root + model.index[f"knee_angle_{s}"] - model.n_root
        c = prep.contact[s]
        if c.any():
            x = np.degrees(q[c, col]) - implied[s][c]
            d.append(x)
            per[s] = float(x.mean())
    if not d:
        return {}
    dd = np.concatenate(d)
    return {"stance_knee_vs_markers_deg": float(dd.mean()), "stance_knee_vs_markers_rms_deg": float(np.sqrt(np.mean(dd**2))),
            "stance_knee_vs_markers_side_deg": per}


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


def write_outputs(result: RetargetResult, outdir: str | Path, plot: bool = True, video: bool = False) -> dict:
    """coordinates.csv, angles.mot, muscle_forces.csv, tracking.csv, residuals.csv (with the
    dynamics), retarget.png, retarget.gif (`video`), summary.json."""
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
    d = result.dynamics
    if d is not None:
        with open(out / "residuals.csv", "w", newline="") as f:
            w = csv.writer(f)
            joints = model.coord_names[model.n_root:]
            reserve = d.reserve if d.reserve is not None else np.zeros((p.n_frames, len(joints)))
            w.writerow(["time_s", "residual_fx_N", "residual_fy_N", "residual_fz_N", "residual_mx_Nm", "residual_my_Nm",
                        "residual_mz_Nm", "ground_r_fx_N", "ground_r_fy_N", "ground_r_fz_N", "ground_l_fx_N",
                        "ground_l_fy_N", "ground_l_fz_N", "stance_r", "stance_l"]
                       + [f"reserve_{j}_Nm" for j in joints] + ["residual_retried"])
            retried = d.residual_retried if d.residual_retried is not None else np.zeros(p.n_frames, bool)
            for k in range(p.n_frames):
                w.writerow([f"{p.times[k]:.6f}"] + [f"{v:.6g}" for v in (*d.residual_force[k], *d.residual_moment[k],
                                                                          *d.contact_force[k].ravel())]
                           + [int(p.contact["r"][k]), int(p.contact["l"][k])]
                           + [f"{v:.6g}" for v in reserve[k]] + [int(retried[k])])
    write_mot(out / "angles.mot", result)
    summary = result.summary()
    if plot:
        plot_result(result, out / "retarget.png")
    if video:
        from muscleik.retarget.video import VideoError, write_video

        try:
            summary["video"] = str(write_video(result, out / "retarget.gif"))
        except VideoError as e:
            summary["video_error"] = str(e)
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
