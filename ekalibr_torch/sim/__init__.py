"""Ground-truth simulator: rigs of IMUs, frame cameras and event cameras watching a calibration board.

    from ekalibr_torch.sim import default_scenario, simulate
    res = simulate(default_scenario(duration_s=5.0), seed=1)
    res.rig          # RigData: imus, events, frames, detections (true ellipse centres + noise)
    res.truth        # GroundTruth: splines R_w_br / p_w_br, extrinsics, offsets, intrinsics, biases, gravity

See docs/simulator.md for the models and conventions, configs/sim/ for YAML scenarios.

Two lighter generators for tests and benchmarks live here too: :func:`make_synthetic_rig` (IMU samples and
pinhole detections straight from B-spline poses, no rendering; the alignment tests) and
:func:`generate_sequence` (events of a circle grid under a closed-form homography, exact disc centres; the
event front-end tests).
"""
from ekalibr_torch.sim._analytic_events import SyntheticMotion as SyntheticMotion
from ekalibr_torch.sim._analytic_events import SyntheticSequence as SyntheticSequence
from ekalibr_torch.sim._analytic_events import generate_sequence as generate_sequence
from ekalibr_torch.sim._config import CameraSpec as CameraSpec
from ekalibr_torch.sim._config import EventSpec as EventSpec
from ekalibr_torch.sim._config import FrameSpec as FrameSpec
from ekalibr_torch.sim._config import ImuSpec as ImuSpec
from ekalibr_torch.sim._config import Scenario as Scenario
from ekalibr_torch.sim._config import TextureSpec as TextureSpec
from ekalibr_torch.sim._config import TrajectorySpec as TrajectorySpec
from ekalibr_torch.sim._config import default_scenario as default_scenario
from ekalibr_torch.sim._config import load_scenario as load_scenario
from ekalibr_torch.sim._config import scenario_from_dict as scenario_from_dict
from ekalibr_torch.sim._config import scenario_to_dict as scenario_to_dict
from ekalibr_torch.sim._config import validate_scenario as validate_scenario
from ekalibr_torch.sim._events import EventGenerator as EventGenerator
from ekalibr_torch.sim._imu import ImuTruth as ImuTruth
from ekalibr_torch.sim._imu import synthesize_imu as synthesize_imu
from ekalibr_torch.sim._pose_rig import SyntheticRig as SyntheticRig
from ekalibr_torch.sim._pose_rig import make_synthetic_rig as make_synthetic_rig
from ekalibr_torch.sim._simulate import CameraTruth as CameraTruth
from ekalibr_torch.sim._simulate import GroundTruth as GroundTruth
from ekalibr_torch.sim._simulate import SimResult as SimResult
from ekalibr_torch.sim._simulate import prepare as prepare
from ekalibr_torch.sim._simulate import simulate as simulate
from ekalibr_torch.sim._texture import texture_scenario as texture_scenario
from ekalibr_torch.sim._writers import read_truth_splines as read_truth_splines
from ekalibr_torch.sim._writers import truth_to_dict as truth_to_dict
from ekalibr_torch.sim._writers import write_result as write_result
from ekalibr_torch.sim._writers import write_truth as write_truth

__all__ = [
    "CameraSpec", "CameraTruth", "EventGenerator", "EventSpec", "FrameSpec", "GroundTruth", "ImuSpec", "ImuTruth",
    "Scenario", "SimResult", "SyntheticMotion", "SyntheticRig", "SyntheticSequence", "TextureSpec", "TrajectorySpec",
    "default_scenario", "generate_sequence", "load_scenario", "make_synthetic_rig", "prepare", "read_truth_splines",
    "scenario_from_dict", "scenario_to_dict", "simulate", "synthesize_imu", "texture_scenario", "truth_to_dict",
    "validate_scenario", "write_result", "write_truth",
]
