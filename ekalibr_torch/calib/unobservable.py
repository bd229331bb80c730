"""Observability verdicts: which calibrated parameters the recording could not determine, and what would fix it.

After the batch, a parameter is UNOBSERVABLE when its reported (1-sigma) std dev exceeds a physical bound
(:class:`ObservabilityBounds`: lever arm 10 cm, rotation 1 deg, time offset 5 ms, gravity direction 1 deg) or
when its largest canonical correlation with another parameter block exceeds 0.99 (the data determine only a
combination of the two). Such a parameter is flagged in the log, the report and the parameter file, and the
exporters write its prior in its place (:func:`ekalibr_torch.data.result.exportable`), with a comment
naming the reason: a number with a 1.3 m std dev is not a lever arm.

Priors (what an exporter writes instead): the user's spatiotemporal prior when one was given; otherwise the
neutral value: zero lever arm, zero time offset, the initial (gyro hand-eye) rotation, the initial gravity.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ekalibr_torch.data.result import sensor_of
from ekalibr_torch.errors import ConfigError


@dataclass
class ObservabilityBounds:
    """1-sigma limits beyond which a parameter is UNOBSERVABLE (``stages.batch.observability``).

    lever_arm_m: largest per-axis std of a translation [m]. rotation_deg: of a rotation tangent [deg].
    time_offset_ms: of a time offset [ms]. gravity_deg: of the gravity direction [deg]. correlation: largest
    canonical correlation with a block of another kind; it makes a verdict only when the parameter's std is also
    above ``correlation_min_fraction`` of its bound (the marginal std already includes what the correlation
    costs: on EuRoC imu_april the camera lever arm is 0.991 correlated with the gyro scale map at a 1 mm
    std, which is a determined lever arm). imu_map: largest std of an IMU scale/misalignment coefficient
    (dimensionless); beyond it, or past ``correlation`` with a rotation or gravity, the map is frozen at its
    prior (identity) instead of absorbing rotation.
    """

    lever_arm_m: float = 0.10
    rotation_deg: float = 1.0
    time_offset_ms: float = 5.0
    gravity_deg: float = 1.0
    correlation: float = 0.99
    correlation_min_fraction: float = 0.1
    imu_map: float = 0.02

    def __post_init__(self) -> None:
        for k in ("lever_arm_m", "rotation_deg", "time_offset_ms", "gravity_deg", "imu_map", "correlation_min_fraction"):
            v = float(getattr(self, k))
            if not (v > 0 and np.isfinite(v)):
                raise ConfigError(f"stages.batch.observability.{k}: expected a bound > 0, got {getattr(self, k)!r}")
            setattr(self, k, v)
        if not (0 < float(self.correlation) <= 1):
            raise ConfigError(f"stages.batch.observability.correlation: expected (0, 1], got {self.correlation!r}")

    @classmethod
    def from_mapping(cls, mapping) -> "ObservabilityBounds":
        mapping = dict(mapping or {})
        unknown = set(mapping) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"stages.batch.observability: unknown keys {sorted(unknown)}; expected "
                              f"{sorted(cls.__dataclass_fields__)}")
        return cls(**{k: float(v) for k, v in mapping.items()})


# block name prefix -> (kind, unit, factor from tangent units)
_KINDS = (("R_g_a", "imu_rotation", "deg", 180.0 / np.pi), ("R_", "rotation", "deg", 180.0 / np.pi),
          ("p_", "lever_arm", "m", 1.0), ("dt_", "time_offset", "ms", 1e3), ("gravity", "gravity", "deg", 180.0 / np.pi))

_FIX = {
    "lever_arm": "rotate the rig faster and about all three axes (a lever arm is seen only through the angular "
                 "velocity and acceleration it multiplies), or give it as a prior (stages.batch.priors_path, "
                 "e.g. measured from the CAD model)",
    "rotation": "rotate the rig about at least two non-parallel axes, or give the rotation as a prior",
    "time_offset": "move with a changing angular velocity (start and stop, reverse direction) rather than at a "
                   "constant rate, or give the offset as a prior (hardware-synchronised sensors: 0)",
    "gravity": "tilt the rig through tens of degrees while recording, so that gravity separates from the "
               "accelerometer biases, or keep the biases from an IMU calibration",
}


def _kind(name: str):
    for prefix, kind, unit, scale in _KINDS:
        if name.startswith(prefix):
            return kind, unit, scale
    return None


@dataclass
class Verdict:
    """One UNOBSERVABLE parameter: block name ("p_br_bi imu1", "gravity", ...), kind ("lever_arm", "rotation",
    "time_offset", "gravity"), its std (per axis, ``unit``), the bound, the most correlated other block and the
    canonical correlation, the reason and what would fix it."""

    parameter: str
    kind: str
    unit: str
    std: list
    bound: float
    correlated_with: str | None
    correlation: float
    reason: str
    fix: str

    def message(self) -> str:
        return f"UNOBSERVABLE {self.parameter}: {self.reason}; to determine it: {self.fix}"

    def as_dict(self) -> dict:
        return {"parameter": self.parameter, "kind": self.kind, "unit": self.unit,
                "std": [round(float(x), 6) for x in self.std], "bound": self.bound,
                "correlated_with": self.correlated_with, "correlation": round(float(self.correlation), 4),
                "reason": self.reason, "fix": self.fix}


def canonical_correlation(S: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Largest canonical correlation in [0, 1] between the blocks ``a`` and ``b`` (index arrays) of covariance S."""
    S_aa, S_bb, S_ab = S[np.ix_(a, a)], S[np.ix_(b, b)], S[np.ix_(a, b)]

    def inv_sqrt(M):
        w, V = np.linalg.eigh(0.5 * (M + M.T))
        keep = w > w.max() * 1e-12 if w.size and w.max() > 0 else np.zeros_like(w, dtype=bool)
        return V[:, keep] / np.sqrt(w[keep])

    X = inv_sqrt(S_aa).T @ S_ab @ inv_sqrt(S_bb)
    if X.size == 0:
        return 0.0
    return float(np.clip(np.linalg.svd(X, compute_uv=False).max(), 0.0, 1.0))


def _family(name: str) -> str:
    """The parameter kind of a block name without its sensor ("R_br_cj cam0" -> "R_br_cj")."""
    return name.split(" ", 1)[0]


def _bound(kind: str, b: ObservabilityBounds) -> float:
    return {"lever_arm": b.lever_arm_m, "rotation": b.rotation_deg, "time_offset": b.time_offset_ms,
            "gravity": b.gravity_deg, "imu_rotation": b.rotation_deg}[kind]


def observability_verdicts(matrix, blocks: dict, bounds: ObservabilityBounds | None = None) -> list[Verdict]:
    """The UNOBSERVABLE calibration parameters (rotations, lever arms, time offsets, gravity) of a covariance.

    Args:
        matrix: (n, n) covariance of the free border variables (tangent units: rad, m, s).
        blocks: {name: (offset, dof)} of every variable in ``matrix`` (``observability.covariance_blocks``).
        bounds: the limits (default :class:`ObservabilityBounds`).
    Returns:
        One :class:`Verdict` per parameter past a bound, in the order of ``blocks``.
    """
    bounds = bounds or ObservabilityBounds()
    S = np.asarray(matrix.detach().cpu().numpy() if hasattr(matrix, "detach") else matrix, dtype=np.float64)
    idx = {k: np.arange(o, o + d) for k, (o, d) in blocks.items()}
    out = []
    for name, a in idx.items():
        k = _kind(name)
        if k is None or k[0] == "imu_rotation":
            continue
        kind, unit, scale = k
        std = np.sqrt(np.clip(np.diag(S)[a], 0.0, None)) * scale
        bound = _bound(kind, bounds)
        best, rho = None, 0.0
        for other, b in idx.items():
            # the same kind of parameter of another sensor shares the reference: two cameras' poses co-vary
            # through the IMU while their difference is determined; that is not a degeneracy of either
            if other != name and _family(other) != _family(name):
                r = canonical_correlation(S, a, b)
                if r > rho:
                    best, rho = other, r
        reasons = []
        if float(std.max()) > bound:
            reasons.append(f"1-sigma {float(std.max()):.3g} {unit} exceeds the bound {bound:g} {unit}")
        if rho > bounds.correlation and float(std.max()) > bounds.correlation_min_fraction * bound:
            reasons.append(f"{rho:.4f} correlated with {best} (> {bounds.correlation:g}): the data determine only "
                           "a combination of the two")
        if reasons:
            out.append(Verdict(name, kind, unit, std.tolist(), bound, best, rho, "; ".join(reasons), _FIX[kind]))
    return out


def weak_imu_maps(matrix, blocks: dict, bounds: ObservabilityBounds | None = None) -> dict:
    """{map block name: reason} of the IMU scale/misalignment maps ("gyro_map <imu>", "accel_map <imu>") the
    data do not determine: a coefficient std above ``bounds.imu_map``, or a canonical correlation above
    ``bounds.correlation`` with a rotation (extrinsic or R_g_a) or the gravity direction."""
    bounds = bounds or ObservabilityBounds()
    S = np.asarray(matrix.detach().cpu().numpy() if hasattr(matrix, "detach") else matrix, dtype=np.float64)
    idx = {k: np.arange(o, o + d) for k, (o, d) in blocks.items()}
    out = {}
    for name, a in idx.items():
        if not (name.startswith("gyro_map") or name.startswith("accel_map")):
            continue
        std = float(np.sqrt(np.clip(np.diag(S)[a], 0.0, None)).max())
        if std > bounds.imu_map:
            out[name] = f"coefficient 1-sigma {std:.3g} > {bounds.imu_map:g}"
            continue
        for other, b in idx.items():
            if other.startswith("R_") or other == "gravity":
                r = canonical_correlation(S, a, b)
                if r > bounds.correlation:
                    out[name] = f"{r:.4f} correlated with {other}"
                    break
    return out


def neutral_prior(kind: str, sensor: str | None, initial) -> object:
    """The value an exporter writes for an UNOBSERVABLE parameter: zero lever arm / time offset, the initial
    (hand-eye) rotation, the initial gravity (``initial``: the CalibrationResult the batch started from)."""
    if kind == "lever_arm":
        return [0.0, 0.0, 0.0]
    if kind == "time_offset":
        return 0.0
    if kind == "rotation" and initial is not None and sensor in initial.extrinsics:
        return np.asarray(initial.extrinsics[sensor].R_br_sensor).tolist()
    if kind == "gravity" and initial is not None and initial.gravity_w is not None:
        return np.asarray(initial.gravity_w).tolist()
    return None


def batch_verdicts(cov, initial=None, bounds: ObservabilityBounds | None = None) -> list[dict]:
    """Verdicts (with "prior") of a batch :class:`ekalibr_torch.optim.Covariance` for the result's diagnostics."""
    from ekalibr_torch.calib.observability import covariance_blocks

    out = []
    for v in observability_verdicts(cov.matrix, covariance_blocks(cov), bounds):
        d = v.as_dict()
        d["prior"] = neutral_prior(v.kind, sensor_of(v.parameter), initial)
        out.append(d)
    return out


def format_verdicts(verdicts: list[dict]) -> list[str]:
    """Report / log lines of stored verdicts (empty when every parameter is determined)."""
    return [f"UNOBSERVABLE {v['parameter']}: {v['reason']}; exported as its prior. To determine it: {v['fix']}"
            for v in verdicts]
