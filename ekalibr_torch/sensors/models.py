"""One registry of camera-model names: the canonical name of each model (Kalibr's CLI spelling), its aliases
(the simulator's ``pinhole_radtan`` / ``kb4``, ``kannala-brandt4``, OpenCV's ``fisheye``...), the library class
and the number of distortion coefficients.

Everything that turns a name into a model (CLI ``data.camera_models``, resume, result files, exports) goes
through :func:`canonical_name`, :func:`model_class` and :func:`model_name`, so a new model is added here once.
"""
from __future__ import annotations

from dataclasses import dataclass

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.sensors.camera import (CameraModel, KannalaBrandt4, PinholeRadtan, project_kb4, project_radtan,
                                          project_radtan_with_jacobian, undistort_kb4, undistort_radtan)


@dataclass(frozen=True)
class ModelInfo:
    """name: canonical (Kalibr CLI) spelling; cls: library class; num_dist: distortion coefficients and their
    order; aliases: other accepted spellings (case-insensitive); project / undistort: the functional cores
    ``f(x, intrinsics, dist)`` of ``sensors.camera``; project_with_jacobian: the same as ``project`` with the
    analytic d uv / d x (..., 2, 3) as a third output, None where the model has none (the costs use AD)."""

    name: str
    cls: type
    num_dist: int
    dist_order: str
    aliases: tuple[str, ...]
    project: object = None
    undistort: object = None
    project_with_jacobian: object = None


MODELS: dict[str, ModelInfo] = {
    "pinhole-radtan": ModelInfo("pinhole-radtan", PinholeRadtan, 5, "k1, k2, p1, p2, k3 (OpenCV)",
                                ("pinhole_radtan", "radtan", "pinhole", "plumb_bob", "brown", "pinhole_brown_t2"),
                                project_radtan, undistort_radtan, project_radtan_with_jacobian),
    "pinhole-equi": ModelInfo("pinhole-equi", KannalaBrandt4, 4, "k1, k2, k3, k4 (OpenCV fisheye)",
                              ("kb4", "kannala-brandt4", "kannala_brandt4", "kannala-brandt", "kannala_brandt",
                               "equidistant", "pinhole-equidistant", "fisheye", "pinhole_fisheye"),
                              project_kb4, undistort_kb4),
}
_ALIASES = {a.lower(): m.name for m in MODELS.values() for a in (m.name,) + m.aliases}


def canonical_name(name: str, where: str = "camera model") -> str:
    """'kb4' -> 'pinhole-equi'; an unknown name raises ConfigError listing the known ones."""
    key = str(name).strip().lower()
    if key not in _ALIASES:
        raise ConfigError(f"{where}: unknown camera model {name!r}; known: {sorted(MODELS)} "
                          f"(aliases {sorted(a for a in _ALIASES if a not in MODELS)})")
    return _ALIASES[key]


def model_class(name: str, where: str = "camera model") -> type:
    return MODELS[canonical_name(name, where)].cls


def model_name(camera: CameraModel) -> str:
    """The canonical name of a camera model instance."""
    for m in MODELS.values():
        if type(camera) is m.cls:
            return m.name
    raise ConfigError(f"camera model {type(camera).__name__} is not in the registry {sorted(MODELS)}")


class FixedProjector:
    """A detached functional projection p_c (M, 3) -> (uv (M, 2), valid (M,)) with a camera's fixed intrinsics,
    on the device and dtype of its input; ``with_jacobian(p_c)`` -> (uv, valid, d uv / d p_c (M, 2, 3)) where
    the model has an analytic Jacobian (else None, and the costs use forward-mode AD)."""

    def __init__(self, info: ModelInfo, intrinsics, distortion):
        self.fn, self.jac_fn = info.project, info.project_with_jacobian
        self.intr, self.dist = intrinsics.detach(), distortion.detach()
        if self.jac_fn is None:
            self.with_jacobian = None

    def _params(self, x):
        return self.intr.to(device=x.device, dtype=x.dtype), self.dist.to(device=x.device, dtype=x.dtype)

    def __call__(self, x):
        return self.fn(x, *self._params(x))

    def with_jacobian(self, x):
        return self.jac_fn(x, *self._params(x))


def projector(camera: CameraModel) -> FixedProjector:
    """A :class:`FixedProjector` of the camera (for costs that hold the intrinsics constant)."""
    return FixedProjector(MODELS[model_name(camera)], camera.intrinsics, camera.distortion)


def make_camera(name: str, width: int, height: int, intrinsics, distortion, where: str = "camera model"):
    """A library camera model from its registry name, [fx, fy, cx, cy] and its distortion coefficients."""
    info = MODELS[canonical_name(name, where)]
    d = [float(x) for x in distortion]
    if len(d) != info.num_dist:
        raise ConfigError(f"{where}: {info.name} needs {info.num_dist} distortion coefficients ({info.dist_order}), "
                          f"got {len(d)}")
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    return info.cls(int(width), int(height), fx, fy, cx, cy, dist=tuple(d))


def from_calibration(c) -> CameraModel:
    """A library camera model from a ``data.result.CameraCalibration``."""
    return make_camera(c.model, c.width, c.height, c.intrinsics, c.distortion)


def models_per_camera(setting, cameras, where: str = "data.camera_models") -> dict[str, str]:
    """Canonical model per camera from a setting: None (every camera pinhole-radtan), one name for every camera,
    or a mapping {camera: name} (cameras left out are pinhole-radtan; an unknown camera name is refused)."""
    cameras = list(cameras)
    if setting is None:
        return {c: "pinhole-radtan" for c in cameras}
    if isinstance(setting, str):
        m = canonical_name(setting, where)
        return {c: m for c in cameras}
    if not hasattr(setting, "items"):
        raise ConfigError(f"{where}: expected a model name or {{camera: model}}, got {setting!r}")
    d = {str(k): v for k, v in setting.items()}
    unknown = sorted(set(d) - set(cameras))
    if unknown:
        raise ConfigError(f"{where}: camera(s) {unknown} are not in the recording (cameras: {cameras})")
    return {c: canonical_name(d[c], f"{where}.{c}") if c in d else "pinhole-radtan" for c in cameras}
