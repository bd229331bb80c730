"""Event-camera front end: raw events -> circle-grid observations (eKalibr, pipeline.md §2).

Public entry point: ``extract_grids(events, board, config) -> (GridDetections, FrontEndDiagnostics)``.
The stage functions are exported too, for tests, visualisation and experiments. A small analytic event
generator with exact disc centres lives in ``ekalibr_torch.events._synthetic`` (tests and benchmarks).
"""
from ekalibr_torch.events._accumulate import AccumulateConfig as AccumulateConfig
from ekalibr_torch.events._accumulate import AccumulateDiagnostics as AccumulateDiagnostics
from ekalibr_torch.events._accumulate import extract_accumulated as extract_accumulated
from ekalibr_torch.events._blinking import BlinkingConfig as BlinkingConfig
from ekalibr_torch.events._blinking import BlinkingDiagnostics as BlinkingDiagnostics
from ekalibr_torch.events._blinking import extract_blinking_views as extract_blinking_views
from ekalibr_torch.events._clusters import CHASE as CHASE
from ekalibr_torch.events._clusters import OTHER as OTHER
from ekalibr_torch.events._clusters import RUN as RUN
from ekalibr_torch.events._clusters import Clusters as Clusters
from ekalibr_torch.events._clusters import cluster_flows as cluster_flows
from ekalibr_torch.events._clusters import gather_pair_events as gather_pair_events
from ekalibr_torch.events._clusters import match_clusters as match_clusters
from ekalibr_torch.events._config import FrontEndConfig as FrontEndConfig
from ekalibr_torch.events._config import FrontEndDiagnostics as FrontEndDiagnostics
from ekalibr_torch.events._config import WindowImages as WindowImages
from ekalibr_torch.events._config import WindowStatus as WindowStatus
from ekalibr_torch.events._fit import fit_circles as fit_circles
from ekalibr_torch.events._fit import fit_ellipses as fit_ellipses
from ekalibr_torch.events._frontend import extract_grids as extract_grids
from ekalibr_torch.events._grid import find_grid_in_points as find_grid_in_points
from ekalibr_torch.events._grid import match_to_prediction as match_to_prediction
from ekalibr_torch.events._normal_flow import NormalFlows as NormalFlows
from ekalibr_torch.events._normal_flow import estimate_normal_flows as estimate_normal_flows
from ekalibr_torch.events._sae import SurfaceOfActiveEvents as SurfaceOfActiveEvents
from ekalibr_torch.events._sae import decayed_surface as decayed_surface
from ekalibr_torch.events._sae import refractory_mask as refractory_mask
from ekalibr_torch.events._sae import trigger_indices as trigger_indices
from ekalibr_torch.events._tracking import track_incomplete as track_incomplete

__all__ = [
    "AccumulateConfig",
    "AccumulateDiagnostics",
    "extract_accumulated",
    "BlinkingConfig",
    "BlinkingDiagnostics",
    "extract_blinking_views",
    "CHASE",
    "OTHER",
    "RUN",
    "Clusters",
    "FrontEndConfig",
    "FrontEndDiagnostics",
    "NormalFlows",
    "SurfaceOfActiveEvents",
    "WindowImages",
    "WindowStatus",
    "cluster_flows",
    "decayed_surface",
    "estimate_normal_flows",
    "extract_grids",
    "find_grid_in_points",
    "fit_circles",
    "fit_ellipses",
    "gather_pair_events",
    "match_clusters",
    "match_to_prediction",
    "refractory_mask",
    "track_incomplete",
    "trigger_indices",
]
