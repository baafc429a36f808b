"""Measured ground reaction forces: OpenSim external-loads files and C3D force platforms.

A `ForcePlates` holds, per plate, the force (N), its point of application (centre of pressure,
m) and the free torque (N·m), all in the lab axes of the file, on the file's own time base.
OpenSim files name each plate's columns with a common prefix: ``ground_force_vx`` /
``ground_force_px`` / ``ground_torque_x``, ``1_ground_force_vx`` / ``1_ground_force_px`` /
``1_ground_torque_x``, or ``ground_force_r_vx`` / ``ground_torque_r_x``; any number of plates.
C3D platforms come through ezc3d (``extract_forceplat_data``), which applies each platform's
calibration and corners and returns force, centre of pressure and free moment in the global
frame.

Stance from plates: a foot is in stance while a plate whose vertical force exceeds the threshold
(20 N by default, the usual gait-lab value) has its centre of pressure nearer to that foot than
to the other one.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from muscleik.retarget.readers import UNITS, MocapError

STANCE_THRESHOLD_N = 20.0
COVER_TOL_S = 1e-6  # a GRF time range may miss the clip's ends by this much (rounding in the files)
COP_FOOT_RADIUS_M = 0.35  # a loaded plate's COP farther than this from both feet is not assigned


@dataclass(frozen=True)
class Plate:
    name: str
    force: np.ndarray  # (N, 3) N
    point: np.ndarray  # (N, 3) m, centre of pressure
    torque: np.ndarray  # (N, 3) N·m, free torque


@dataclass(frozen=True)
class ForcePlates:
    source: str
    times: np.ndarray  # (N,) s, the file's time base
    plates: tuple[Plate, ...]

    @property
    def rate(self) -> float:
        return float((len(self.times) - 1) / (self.times[-1] - self.times[0])) if len(self.times) > 1 else 0.0

    def check_covers(self, t_start: float, t_end: float) -> None:
        """Raise unless the plates' time range covers [t_start, t_end] (s, the file's time base)."""
        a, b = float(self.times[0]), float(self.times[-1])
        if a > t_start + COVER_TOL_S or b < t_end - COVER_TOL_S:
            raise MocapError(f"{self.source}: the forces cover {a:.3f}–{b:.3f} s, the clip "
                             f"{t_start:.3f}–{t_end:.3f} s: give the force file recorded with this clip "
                             "(or trim the clip to the force file's time range)")

    def resample(self, times: np.ndarray, cutoff_hz: float | None = None) -> "ForcePlates":
        """Plates at `times` (s, file time base), optionally low-pass filtered first (zero-lag
        4th-order Butterworth, as the kinematics). Raises if the range does not cover `times`."""
        self.check_covers(float(times[0]), float(times[-1]))
        out = []
        for p in self.plates:
            arrs = []
            for a in (p.force, p.point, p.torque):
                if cutoff_hz:
                    from muscleik.dynamics import lowpass

                    a = lowpass(a, self.rate, cutoff_hz)
                arrs.append(np.stack([np.interp(times, self.times, a[:, i]) for i in range(3)], axis=1))
            out.append(Plate(p.name, *arrs))
        return ForcePlates(self.source, np.asarray(times, float), tuple(out))

    def transformed(self, A: np.ndarray, scale: float = 1.0, offset: np.ndarray | None = None) -> "ForcePlates":
        """Plates in other axes: force and torque rotated by A, points by A then × scale + offset."""
        off = np.zeros(3) if offset is None else offset
        return ForcePlates(self.source, self.times, tuple(
            Plate(p.name, p.force @ A.T, scale * (p.point @ A.T) + off, p.torque @ A.T) for p in self.plates))


def _check_finite(source: str, name: str, arr: np.ndarray, lines: np.ndarray | None, what: str) -> None:
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        where = f"{source}:{int(lines[i])}" if lines is not None else f"{source} (sample {i})"
        raise MocapError(f"{where}: plate {name!r} {what} is not a number (NaN/inf) in {int(bad.sum())} samples: "
                         "fill the gaps in the force file or cut the clip to where the forces are valid")


def read_grf(path: str | Path) -> ForcePlates:
    """Force plates from an OpenSim .mot/.sto external-loads file or a C3D file."""
    p = Path(path)
    if not p.is_file():
        raise MocapError(f"{p}: no such file")
    if p.suffix.lower() == ".c3d":
        return _read_c3d_plates(p)
    if p.suffix.lower() not in (".mot", ".sto"):
        raise MocapError(f"{p}: unknown force file format {p.suffix!r} (expected .mot, .sto or .c3d)")
    from muscleik.retarget.storage import read_storage

    st = read_storage(p)
    if not st.has("time"):
        raise MocapError(f"{p}: no 'time' column")
    t = st.time
    if not np.all(np.diff(t) > 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise MocapError(f"{p}:{int(st.lines[i])}: time does not increase ({t[i - 1]} then {t[i]})")
    plates = []
    for c in st.columns:
        m = re.fullmatch(r"(.*force.*_)vx", c)
        if not m:
            continue
        pre = m.group(1)  # e.g. "ground_force_", "1_ground_force_", "ground_force_r_"
        fcols = [pre + f"v{a}" for a in "xyz"]
        pcols = [pre + f"p{a}" for a in "xyz"]
        tpre = pre.replace("force", "torque", 1)
        tcols = [tpre + a for a in "xyz"]
        missing = [x for x in fcols + pcols if not st.has(x)]
        if missing:
            raise MocapError(f"{p}: plate {pre.rstrip('_')!r} lacks columns {', '.join(missing)}")
        F = np.stack([st.column(x) for x in fcols], axis=1)
        P = np.stack([st.column(x) for x in pcols], axis=1)
        T = np.stack([st.column(x) for x in tcols], axis=1) if all(st.has(x) for x in tcols) else np.zeros_like(F)
        name = pre.rstrip("_")
        _check_finite(str(p), name, F, st.lines, "force")
        # OpenSim writes the COP as 0 (or NaN) while a plate is unloaded: only loaded samples matter
        loaded = np.abs(F).sum(axis=1) > 0
        _check_finite(str(p), name, np.where(loaded[:, None], P, 0.0), st.lines, "centre of pressure")
        _check_finite(str(p), name, T, st.lines, "torque")
        plates.append(Plate(name, F, np.nan_to_num(P), T))
    if not plates:
        raise MocapError(f"{p}: no force-plate columns (expected *force*_vx/_vy/_vz with *_px/_py/_pz, "
                         "as OpenSim's ground_force_vx ... or 1_ground_force_vx ...)")
    return ForcePlates(str(p), t, tuple(plates))


def _read_c3d_plates(path: Path) -> ForcePlates:
    try:
        import ezc3d
    except ImportError:
        raise MocapError("reading C3D force platforms needs ezc3d: pip install ezc3d") from None
    try:
        c = ezc3d.c3d(str(path), extract_forceplat_data=True)
    except Exception as e:  # ezc3d raises RuntimeError with its own message
        raise MocapError(f"{path}: force platforms could not be read ({e})") from None
    plats = c["data"].get("platform", [])
    if not plats:
        raise MocapError(f"{path}: the C3D file has no FORCE_PLATFORM data")
    rate = float(c["header"]["analogs"]["frame_rate"])
    if not rate > 0:
        raise MocapError(f"{path}: analog rate must be > 0, got {rate}")
    n = np.asarray(plats[0]["force"]).shape[1]
    first = float(c["header"]["points"]["first_frame"]) / float(c["header"]["points"]["frame_rate"] or rate)
    times = first + np.arange(n) / rate
    out = []
    for i, pf in enumerate(plats):
        unit = str(pf.get("unit_position", "mm")).strip().lower()
        k = UNITS.get(unit, 1e-3)
        ku = UNITS.get(str(pf.get("unit_moment", "Nmm")).strip().lower().replace("n", "", 1), 1e-3)
        F = np.asarray(pf["force"], float).T
        P = np.asarray(pf["center_of_pressure"], float).T * k
        T = np.asarray(pf["Tz"], float).T * ku
        name = f"platform{i + 1}"
        _check_finite(str(path), name, F, None, "force")
        out.append(Plate(name, F, np.nan_to_num(P), np.nan_to_num(T)))
    return ForcePlates(str(path), times, tuple(out))


def stance_from_plates(plates: ForcePlates, feet: dict[str, np.ndarray], up: np.ndarray,
                       threshold: float = STANCE_THRESHOLD_N) -> dict[str, np.ndarray]:
    """(T,) stance per foot from plates already resampled to the clip's frames and in the same
    axes as `feet` (side -> (T, 3) foot reference points, m). A loaded plate (force along `up`
    above `threshold`) belongs to the foot nearest its centre of pressure (horizontal distance),
    if that foot is within `COP_FOOT_RADIUS_M`."""
    sides = list(feet)
    T = len(next(iter(feet.values())))
    out = {s: np.zeros(T, bool) for s in sides}
    up = np.asarray(up, float) / np.linalg.norm(up)
    for p in plates.plates:
        fz = p.force @ up
        loaded = fz > threshold
        d = []
        for s in sides:
            v = p.point - feet[s]
            v = v - np.outer(v @ up, up)
            d.append(np.linalg.norm(v, axis=1))
        d = np.array(d)
        near = np.argmin(d, axis=0)
        ok = loaded & (d.min(axis=0) < COP_FOOT_RADIUS_M)
        for j, s in enumerate(sides):
            out[s] |= ok & (near == j)
    return out


def vertical_force(plates: ForcePlates, up: np.ndarray) -> np.ndarray:
    """(N,) total force along `up` of all plates (N)."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    return np.sum([p.force @ up for p in plates.plates], axis=0)
